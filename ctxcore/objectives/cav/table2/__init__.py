"""The paper's Table II protocol: randomized closed-loop runs of adapted and fixed CAV MPCs.

``ctx evaluate`` (``services/evaluate.py``) is a thin shell around this package; everything that
decides a number of the table lives here (no web, SQL or queue code): :mod:`.scenarios` (the
scenario list), :mod:`.controllers` (the rows and one run), :mod:`.timing` (the histograms),
:mod:`.records` (a run's record, ``runs.jsonl`` and ``runs.csv``), :mod:`.report` (the table,
``table.md``), :mod:`.runner` (the resumable loop on an executor) and :mod:`.figures`.
Adaptive #2's closed-form surrogate mean and its argmax live beside the surrogate
(:mod:`ctxcore.models.surrogate_mean`).

**Scenarios** (:func:`make_scenarios`). Scenario ``i`` of an evaluation with seed ``S`` takes its
initial state from ``initial_state(params, derive(S, "evaluate-scenario", i))`` — positions
``U[p0_low, p0_high]`` and speeds ``U[v0_low, v0_high]`` i.i.d. per car, as in training (always
random, even when the study trained on a grid) — and the HDV's true weights ``θ ~ U[box]`` (the
policy's context box, ``[−2, 2]²`` in the paper) from ``derive(S, "evaluate-theta", i)``. Every
controller runs the *same* list (common random numbers); scenario ``i`` does not depend on the
number of runs, so 50 runs are the first 50 of 10,000. :func:`scenario_hash` is the first 12 hex
digits of the SHA-256 of the list's JSON.

**Controllers** (:func:`default_controllers`). In every row but the last the HDV drives with its
true weights and the CAV estimates them online with the moving-horizon IRL estimator (window
``G``); the MPC's model of the HDV uses that estimate ``θ̂``, and the adaptive rows re-pick
``ω1`` at every step:

* ``adaptive1``: ``z = μ_s(θ̂)``, the policy (the numpy artifact);
* ``adaptive2``: ``z = argmax_z μ_o(z, θ̂)`` on the study's final surrogate (Char et al., App. D),
  with the re-solve rule of
  :class:`~ctxcore.models.surrogate_mean.MeanArgmax`;
* ``fixed_safety``, ``fixed_time``, ``fixed_accel``: ``z = [−1, 0]``, ``[−1, 0.5]``,
  ``[0.25, −0.25]`` (the paper's non-adaptive MPCs #1–#3);
* ``adaptive1_true``: the policy fed the true ``θ`` and the MPC given the true weights (no
  estimator): the gap to ``adaptive1`` is what the estimation costs.

**Metrics of a run** are those of ``ctxcore.objectives.cav.run_metrics``; the table counts runs
with ``g_coll ≤ 0`` ("with safety"), and averages ``travel_time`` (``t_f``, 40 s for a run that
never exits) and ``mean_abs_accel`` (``∫|a_1| dt / t_f``, the paper's "average acceleration").

**Timings** are kept per run as sparse log-spaced histograms (40 bins a decade, ≈ 6 % wide), so
medians and 99th percentiles over every step of every run survive resuming and aggregate exactly
to bin resolution: the policy query, the IRL step, the MPC step, and the adaptive #2 argmax (per
step including reuses, and per actual solve).

**Resuming**: :func:`run_table2` appends one JSON line per run to ``runs.jsonl`` and flushes it;
on start it reads what is there (a torn last line is dropped), skips every stored
``(controller, index)`` and aggregates the rows in index order, so an interrupted evaluation
resumed gives the table an uninterrupted one gives.
"""

from ctxcore.objectives.cav.table2.controllers import (
    Controller,
    Table2Setup,
    default_controllers,
    run_one,
)
from ctxcore.objectives.cav.table2.figures import (
    STYLE_TARGETS,
    pick_styles,
    policy_heatmaps,
    refit_policy,
    trajectory_figures,
)
from ctxcore.objectives.cav.table2.records import (
    CSV_FIELDS,
    RUNS_FILE,
    csv_fields,
    read_runs,
    write_csv,
)
from ctxcore.objectives.cav.table2.report import (
    PAPER_RUNS,
    PAPER_TABLE,
    PAPER_TIMING_MS,
    render_table,
    summarize_table,
    timing_summary,
    write_report,
)
from ctxcore.objectives.cav.table2.runner import (
    META_FILE,
    OBJECTIVE,
    Table2Progress,
    Table2Run,
    run_table2,
)
from ctxcore.objectives.cav.table2.scenarios import (
    Scenario,
    make_scenarios,
    scenario_at,
    scenario_hash,
)
from ctxcore.objectives.cav.table2.timing import TIMERS, histogram, histogram_quantiles

__all__ = [
    "CSV_FIELDS", "META_FILE", "PAPER_RUNS", "PAPER_TABLE", "PAPER_TIMING_MS", "RUNS_FILE",
    "OBJECTIVE", "STYLE_TARGETS", "TIMERS", "Controller", "Table2Progress", "Table2Run",
    "Table2Setup",
    "Scenario", "csv_fields", "default_controllers", "histogram", "histogram_quantiles",
    "make_scenarios", "pick_styles", "policy_heatmaps", "read_runs", "refit_policy",
    "render_table", "run_table2", "run_one", "scenario_at", "scenario_hash",
    "summarize_table", "timing_summary", "trajectory_figures", "write_csv", "write_report",
]
