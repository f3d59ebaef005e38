"""The paper's Table II protocol: randomized closed-loop runs of adapted and fixed CAV MPCs.

``ctx evaluate`` (``services/evaluate.py``) is a thin shell around this module; everything that
decides a number of the table lives here (no web, SQL or queue code).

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
  with the re-solve rule of :class:`MeanArgmax`;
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

**Resuming**: :func:`run_evaluation` appends one JSON line per run to ``runs.jsonl`` and flushes it;
on start it reads what is there (a torn last line is dropped), skips every stored
``(controller, index)`` and aggregates the rows in index order, so an interrupted evaluation
resumed gives the table an uninterrupted one gives.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ctxcore.models.surrogate_mean import MeanArgmax
from ctxcore.objectives.cav.params import CavParams
from ctxcore.objectives.cav.sim import Trajectory, initial_state, run_metrics, simulate
from ctxcore.policy import Policy
from ctxcore.seeding import derive

#: Table II of the paper (10,000 runs), by controller name.
PAPER_TABLE: dict[str, dict[str, float]] = {
    "adaptive1": {"safe": 9997, "travel_time": 11.6, "mean_accel": 0.130},
    "adaptive2": {"safe": 9970, "travel_time": 12.9, "mean_accel": 0.127},
    "fixed_safety": {"safe": 10000, "travel_time": 15.8, "mean_accel": 0.119},
    "fixed_time": {"safe": 9796, "travel_time": 11.7, "mean_accel": 0.134},
    "fixed_accel": {"safe": 9989, "travel_time": 17.5, "mean_accel": 0.098},
}
PAPER_RUNS = 10_000
#: The paper's timings (ms): GP policy query, IRL + MPC per step, PSO argmax (≥).
PAPER_TIMING_MS = {"policy": 2.4, "irl_plus_mpc": 17.8, "argmax_pso_min": 400.0}

RUNS_FILE = "runs.jsonl"
META_FILE = "meta.json"
TIMERS = ("policy", "irl", "mpc", "argmax", "argmax_solve")
_BINS_PER_DECADE = 40
#: Per-run fields written to the CSV (the histograms stay in the JSONL).
CSV_FIELDS = ("controller", "index", "seed", "p1", "v1", "p2", "v2", "theta1", "theta2",
              "value", "travel_time", "accel_integral", "mean_abs_accel", "min_distance",
              "g_coll", "safe", "exited", "fallbacks", "steps", "argmax_solves",
              "argmax_full", "seconds")


# -- scenarios ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """One randomized run: initial state ``[p1, v1, p2, v2(, p3, v3)]`` and true HDV ``θ``."""

    index: int
    seed: int
    state0: tuple[float, ...]
    theta: tuple[float, ...]


def scenario_at(index: int, seed: int, params: CavParams,
                theta_low: Sequence[float] = (-2.0, -2.0),
                theta_high: Sequence[float] = (2.0, 2.0)) -> Scenario:
    """Scenario ``index`` of the evaluation seeded ``seed`` (module docstring)."""
    sim_seed = derive(seed, "evaluate-scenario", index)
    x0 = initial_state(params.model_copy(update={"initial": "random"}), sim_seed)
    rng = np.random.default_rng(derive(seed, "evaluate-theta", index))
    theta = rng.uniform(np.asarray(theta_low, float), np.asarray(theta_high, float))
    return Scenario(int(index), int(sim_seed), tuple(map(float, x0)), tuple(map(float, theta)))


def make_scenarios(n: int, seed: int, params: CavParams,
                   theta_low: Sequence[float] = (-2.0, -2.0),
                   theta_high: Sequence[float] = (2.0, 2.0)) -> list[Scenario]:
    """The first ``n`` scenarios of the evaluation seeded ``seed``."""
    return [scenario_at(i, seed, params, theta_low, theta_high) for i in range(n)]


def scenario_hash(scenarios: Iterable[Scenario]) -> str:
    """First 12 hex digits of the SHA-256 of the scenario list's JSON (floats round-trip)."""
    text = json.dumps([asdict(s) for s in scenarios], separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


# -- controllers ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Controller:
    """A row of the table. ``kind``: ``policy`` | ``policy_true`` | ``argmax`` | ``fixed``."""

    name: str
    kind: str
    label: str
    z: tuple[float, ...] | None = None

    @property
    def online(self) -> bool:
        """The CAV estimates θ online (every row but the true-θ one)."""
        return self.kind != "policy_true"


def default_controllers(with_surrogate: bool = True) -> list[Controller]:
    """The paper's five rows plus adaptive #1 fed the true θ; adaptive #2 needs a surrogate."""
    rows = [Controller("adaptive1", "policy", "adaptive #1 (policy μ_s(θ̂))")]
    if with_surrogate:
        rows.append(Controller("adaptive2", "argmax", "adaptive #2 (argmax_z μ_o(z, θ̂))"))
    rows += [
        Controller("fixed_safety", "fixed", "fixed log10 ω1 = [−1.0, 0.0] (safety)", (-1.0, 0.0)),
        Controller("fixed_time", "fixed", "fixed log10 ω1 = [−1.0, 0.5] (time)", (-1.0, 0.5)),
        Controller("fixed_accel", "fixed", "fixed log10 ω1 = [0.25, −0.25] (acceleration)",
                   (0.25, -0.25)),
        Controller("adaptive1_true", "policy_true", "adaptive #1 fed the true θ (no estimator)"),
    ]
    return rows


# -- timing histograms ----------------------------------------------------------------------
def _bin(ms: float) -> int:
    return int(math.floor(_BINS_PER_DECADE * math.log10(max(ms, 1e-5))))


def histogram(values_ms: Iterable[float]) -> dict[int, int]:
    """Sparse log-spaced histogram ``{bin: count}`` of durations in milliseconds."""
    out: dict[int, int] = {}
    for v in values_ms:
        b = _bin(float(v))
        out[b] = out.get(b, 0) + 1
    return out


def histogram_quantiles(hist: Mapping[int, int], qs: Sequence[float]) -> list[float | None]:
    """Quantiles (ms, the geometric centre of the bin) of a histogram; ``None`` when empty."""
    total = sum(hist.values())
    if total == 0:
        return [None for _ in qs]
    keys = sorted(hist)
    cum = np.cumsum([hist[k] for k in keys])
    out: list[float | None] = []
    for q in qs:
        i = int(np.searchsorted(cum, q * total, side="left"))
        k = keys[min(i, len(keys) - 1)]
        out.append(float(10.0 ** ((k + 0.5) / _BINS_PER_DECADE)))
    return out


class _TimedPolicy:
    """``θ ↦ μ_s(θ)`` with the wall time of every query."""

    def __init__(self, policy: Policy, fixed_theta: np.ndarray | None = None) -> None:
        self.policy = policy
        self.fixed_theta = fixed_theta
        self.step_ms: list[float] = []

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        z = self.policy.predict(np.asarray(theta, float)).mean
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        return np.asarray(z, float)


# -- one run --------------------------------------------------------------------------------
@dataclass
class EvalSetup:
    """Everything a run needs: the scenario seed and box, the CAV params, the models."""

    seed: int
    params: dict[str, Any]
    policy: dict[str, Any]
    surrogate: dict[str, Any] | None = None
    argmax_tol: float = 1e-3
    key: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not self.key:
            text = json.dumps([self.seed, self.params, self.policy, self.surrogate,
                               self.argmax_tol], sort_keys=True)
            self.key = hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def cav_params(self) -> CavParams:
        return CavParams.model_validate(self.params)

    def theta_box(self) -> tuple[list[float], list[float]]:
        ctx = self.policy["contexts"]
        return [float(c["low"]) for c in ctx], [float(c["high"]) for c in ctx]

    def scenario(self, index: int) -> Scenario:
        lo, hi = self.theta_box()
        return scenario_at(index, self.seed, self.cav_params, lo, hi)


_MODELS: dict[str, tuple[Policy, MeanArgmax | None]] = {}


def _models(setup: EvalSetup) -> tuple[Policy, MeanArgmax | None]:
    """The numpy policy and the adaptive #2 solver, built once per process."""
    got = _MODELS.get(setup.key)
    if got is None:
        argmax = None
        if setup.surrogate is not None:
            from ctxcore.models.surrogate import Surrogate

            argmax = MeanArgmax(Surrogate.from_dict(setup.surrogate), tol=setup.argmax_tol,
                                seed=setup.seed)
        got = _MODELS[setup.key] = (Policy(setup.policy), argmax)
    return got


def _one_blas_thread() -> Any:
    """One BLAS thread for a run: its matrices are tiny, and OpenBLAS threads spinning on a busy
    machine made the adaptive #2 argmax 30× slower (``threadpoolctl`` when installed)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - an optional helper
        from contextlib import nullcontext

        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def run_one(setup: EvalSetup, controller: Controller, scenario: Scenario
            ) -> tuple[Trajectory, dict[str, Any]]:
    """One closed-loop run of ``controller`` on ``scenario``: its trajectory and its record."""
    policy, argmax = _models(setup)
    params = setup.cav_params.model_copy(update={"estimate_online": controller.online})
    theta = np.asarray(scenario.theta, float)
    z = np.zeros(policy.variables.dim)
    fn: Callable[[np.ndarray], np.ndarray] | None = None
    timed: _TimedPolicy | MeanArgmax | None = None
    if controller.kind in ("policy", "policy_true"):
        fn = timed = _TimedPolicy(policy)
    elif controller.kind == "argmax":
        if argmax is None:
            raise ValueError("adaptive #2 needs the study's surrogate")
        argmax.reset()
        fn = timed = argmax
    elif controller.kind == "fixed":
        assert controller.z is not None
        z = np.asarray(controller.z, float)
    else:
        raise ValueError(f"unknown controller kind {controller.kind!r}")
    with _one_blas_thread():
        t0 = time.perf_counter()
        traj = simulate(params, z, theta, scenario.seed, state0=np.asarray(scenario.state0),
                        policy=fn)
        seconds = time.perf_counter() - t0
    m = run_metrics(traj, params)
    x0 = scenario.state0
    rec: dict[str, Any] = {
        "controller": controller.name, "index": scenario.index, "seed": scenario.seed,
        "p1": x0[0], "v1": x0[1], "p2": x0[2], "v2": x0[3],
        "theta1": scenario.theta[0], "theta2": scenario.theta[1],
        **{k: m[k] for k in ("value", "travel_time", "accel_integral", "mean_abs_accel",
                             "min_distance", "g_coll", "safe", "exited", "fallbacks")},
        "steps": int(traj.a.shape[1]),
        "argmax_solves": argmax.solves if controller.kind == "argmax" and argmax else 0,
        "argmax_full": argmax.full_solves if controller.kind == "argmax" and argmax else 0,
        "seconds": seconds,
    }
    hist = {"mpc": histogram(traj.mpc_ms), "irl": histogram(traj.irl_ms)}
    if isinstance(timed, _TimedPolicy):
        hist["policy"] = histogram(timed.step_ms)
    elif isinstance(timed, MeanArgmax):
        hist["argmax"] = histogram(timed.step_ms)
        hist["argmax_solve"] = histogram(timed.solve_ms)
    rec["hist"] = hist
    return traj, rec


def _flatten(rec: dict[str, Any]) -> dict[str, float]:
    """A record as the flat ``{str: float}`` an executor carries (``value`` first)."""
    out: dict[str, float] = {"value": float(rec["value"])}
    for k, v in rec.items():
        if k == "hist":
            for name, h in v.items():
                for b, c in h.items():
                    out[f"h.{name}.{b}"] = float(c)
        elif k != "controller":
            out[k] = float(v)
    return out


_INT_FIELDS = ("index", "seed", "steps", "argmax_solves", "argmax_full")


def _unflatten(flat: Mapping[str, float], controller: str) -> dict[str, Any]:
    rec: dict[str, Any] = {"controller": controller}
    hist: dict[str, dict[int, int]] = {}
    for k, v in flat.items():
        if k.startswith("h."):
            _, name, b = k.split(".", 2)
            hist.setdefault(name, {})[int(b)] = int(v)
        else:
            rec[k] = int(v) if k in _INT_FIELDS else float(v)
    rec["hist"] = hist
    return rec


@dataclass(frozen=True)
class RunTask:
    """A picklable ``f(z, theta, index)`` for ctxcore's executors: one run of one controller.

    The executor's ``seed`` is the scenario index; ``z`` and ``theta`` are ignored (the scenario
    holds θ, the controller z). Returns the run's record flattened to floats.
    """

    setup: EvalSetup
    controller: Controller

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
        _, rec = run_one(self.setup, self.controller, self.setup.scenario(int(seed)))
        return _flatten(rec)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (a Celery task's arguments)."""
        return {"setup": asdict(self.setup), "controller": asdict(self.controller)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunTask:
        c = dict(d["controller"])
        if c.get("z") is not None:
            c["z"] = tuple(float(v) for v in c["z"])
        return cls(EvalSetup(**d["setup"]), Controller(**c))

    def run_many(self, indices: Sequence[int]) -> list[dict[str, float]]:
        """The flat records of scenarios ``indices``, in order (one worker task)."""
        return [self(np.zeros(0), np.zeros(0), int(i)) for i in indices]


# -- storage --------------------------------------------------------------------------------
def read_runs(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Stored records by ``(controller, index)``; a torn (unparsable) line is ignored."""
    out: dict[tuple[str, int], dict[str, Any]] = {}
    if not path.exists():
        return out
    with path.open() as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            rec["hist"] = {n: {int(b): int(c) for b, c in h.items()}
                           for n, h in rec.get("hist", {}).items()}
            out[(rec["controller"], int(rec["index"]))] = rec
    return out


def _append(fh: Any, rec: dict[str, Any]) -> None:
    fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


def write_csv(path: Path, records: Iterable[dict[str, Any]]) -> None:
    """The per-run CSV (no histograms), rows in controller then index order."""
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_FIELDS), extrasaction="ignore")
        w.writeheader()
        for rec in records:
            w.writerow(rec)


# -- aggregation ----------------------------------------------------------------------------
def aggregate(records: Mapping[tuple[str, int], dict[str, Any]],
              controllers: Sequence[Controller], n: int) -> dict[str, Any]:
    """Table II: per controller, over scenarios ``0..n-1`` stored so far (index order)."""
    rows = []
    for c in controllers:
        recs = [records[(c.name, i)] for i in range(n) if (c.name, i) in records]
        k = len(recs)

        def mean(key: str, recs: list[dict[str, Any]] = recs, k: int = k) -> float | None:
            return float(math.fsum(r[key] for r in recs) / k) if k else None

        paper = PAPER_TABLE.get(c.name)
        rows.append({
            "controller": c.name, "label": c.label, "runs": k, "complete": k == n,
            "safe": int(sum(int(r["safe"]) for r in recs)),
            "travel_time": mean("travel_time"), "mean_accel": mean("mean_abs_accel"),
            "value": mean("value"), "min_distance": mean("min_distance"),
            "not_exited": int(sum(1 for r in recs if not r["exited"])),
            "fallback_steps": int(sum(int(r["fallbacks"]) for r in recs)),
            "paper": None if paper is None else {**paper, "runs": PAPER_RUNS},
        })
    return {"runs": n, "controllers": rows}


def timing_summary(records: Iterable[dict[str, Any]], controllers: Sequence[Controller]
                   ) -> dict[str, Any]:
    """Per-step timers (median, p99 ms, steps) over every run, and seconds per run."""
    recs = list(records)
    hists: dict[str, dict[int, int]] = {t: {} for t in TIMERS}
    for r in recs:
        for name, h in r.get("hist", {}).items():
            acc = hists.setdefault(name, {})
            for b, c in h.items():
                acc[b] = acc.get(b, 0) + c
    steps = {}
    for name, h in hists.items():
        med, p99 = histogram_quantiles(h, (0.5, 0.99))
        steps[name] = {"median_ms": med, "p99_ms": p99, "count": int(sum(h.values()))}
    per_run = {}
    for c in controllers:
        sec = [r["seconds"] for r in recs if r["controller"] == c.name]
        a2 = [r for r in recs if r["controller"] == c.name and c.kind == "argmax"]
        per_run[c.name] = {
            "runs": len(sec),
            "median_s": float(np.median(sec)) if sec else None,
            "mean_s": float(np.mean(sec)) if sec else None,
        }
        if a2:
            solves = sum(r["argmax_solves"] for r in a2)
            st = sum(r["steps"] for r in a2)
            per_run[c.name]["argmax_solves_per_step"] = solves / st if st else None
            per_run[c.name]["argmax_full_solves"] = int(sum(r["argmax_full"] for r in a2))
    return {"per_step": steps, "per_run": per_run,
            "note": "histogram quantiles: geometric bin centres, bins 10^(1/40) (~6 %) wide",
            "paper_ms": PAPER_TIMING_MS}


def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def render_table(table: Mapping[str, Any], *, meta: Mapping[str, Any] | None = None,
                 timing: Mapping[str, Any] | None = None) -> str:
    """``table.md``: Table II with the paper's figure beside each of ours."""
    n = table["runs"]
    lines = [f"# Table II protocol: {n} randomized runs per controller", ""]
    if meta:
        lines += [f"- scenarios: seed {meta.get('seed')}, hash `{meta.get('scenario_hash')}` "
                  "(SHA-256 of the scenario list's JSON, first 12 hex), identical for every "
                  "controller", f"- policy: {meta.get('policy_source')}"]
        if meta.get("surrogate_source"):
            lines.append(f"- surrogate (adaptive #2): {meta['surrogate_source']}; argmax rule: "
                         f"{meta.get('argmax_rule')}")
        else:
            lines.append("- adaptive #2 skipped: no surrogate given")
        lines.append("")
    lines += ["| controller | runs | runs with safety (paper) | mean travel time s (paper) | "
              "mean acceleration m/s² (paper) | mean J̃ | runs not exited | fallback steps |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in table["controllers"]:
        p = r["paper"]
        safe = f"{r['safe']} / {r['runs']}" + (f" ({p['safe']:.0f} / {p['runs']})" if p else "")
        tt = _fmt(r["travel_time"], ".2f") + (f" ({p['travel_time']:.1f})" if p else "")
        acc = _fmt(r["mean_accel"], ".3f") + (f" ({p['mean_accel']:.3f})" if p else "")
        mark = "" if r["complete"] else " (incomplete)"
        lines.append(f"| {r['label']}{mark} | {r['runs']} | {safe} | {tt} | {acc} | "
                     f"{_fmt(r['value'], '.2f')} | {r['not_exited']} | {r['fallback_steps']} |")
    lines += ["", "Runs with safety: `g_coll ≤ 0` (the CAV–HDV distance never below r). Travel "
              "time: the CAV's exit time t_f (40 s for a run that never exits). Mean "
              "acceleration: ∫|a_1| dt / t_f. The MPC of every online row uses the moving-horizon "
              "IRL estimate θ̂ of the HDV's weights; the true-θ row gives the MPC and the policy "
              "the truth.", ""]
    if timing:
        lines += ["## Timing (ms per control step, over every step of every run)", "",
                  "| timer | median | p99 | steps |", "| --- | ---: | ---: | ---: |"]
        names = {"policy": "policy query μ_s(θ̂)", "irl": "IRL estimator step",
                 "mpc": "MPC step (the CAV MPC of cav/mpc.py)",
                 "argmax": "adaptive #2 argmax, per step (reuse included)",
                 "argmax_solve": "adaptive #2 argmax, per actual solve"}
        for key, label in names.items():
            s = timing["per_step"].get(key)
            if s and s["count"]:
                lines.append(f"| {label} | {_fmt(s['median_ms'], '.3g')} | "
                             f"{_fmt(s['p99_ms'], '.3g')} | {s['count']} |")
        lines += ["", "Paper: GP policy query 2.4 ms; IRL + MPC 17.8 ms per step; PSO argmax "
                  "≥ 400 ms (100-point surrogate).", "",
                  "| controller | runs | median s per run | mean s per run |",
                  "| --- | ---: | ---: | ---: |"]
        for name, s in timing["per_run"].items():
            extra = ""
            if s.get("argmax_solves_per_step") is not None:
                extra = f" (argmax solves per step {s['argmax_solves_per_step']:.3f})"
            lines.append(f"| {name}{extra} | {s['runs']} | {_fmt(s['median_s'], '.3f')} | "
                         f"{_fmt(s['mean_s'], '.3f')} |")
        lines.append("")
    return "\n".join(lines)


# -- the evaluation loop --------------------------------------------------------------------
class LostRuns(RuntimeError):
    """An executor lost a batch of runs through no fault of theirs (a worker died); the batch
    is submitted again (at most 3 attempts)."""


@dataclass
class Progress:
    """What :func:`run_evaluation` reports after each stored batch."""

    done: int
    total: int
    new: int
    skipped: int


def run_evaluation(setup: EvalSetup, controllers: Sequence[Controller], n: int, out: Path, *,
                   executor: Any = None, batch_size: int = 2, max_new_runs: int | None = None,
                   on_progress: Callable[[Progress], None] | None = None,
                   meta: Mapping[str, Any] | None = None,
                   should_stop: Callable[[], bool] | None = None,
                   ) -> dict[tuple[str, int], dict[str, Any]]:
    """Run every missing ``(controller, index < n)`` and append its record to ``runs.jsonl``.

    ``executor``: a ctxcore :class:`~ctxcore.executors.Executor` (default in-process). Work is
    ordered scenario-major (a block of ``batch_size`` scenarios for every controller, then the
    next block) so that a partial evaluation covers every controller evenly. Stops after
    ``max_new_runs`` new runs, or once ``should_stop()`` is true (checked between batches;
    the batches in flight are dropped, stored runs are kept). ``meta`` is stored in
    ``meta.json`` on the first call and must match on a resume (same scenarios and models),
    else ``ValueError``.
    """
    from ctxcore.executors import InProcessExecutor

    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / META_FILE
    if meta is not None:
        keyed = {k: meta[k] for k in ("seed", "setup_key") if k in meta}
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            stale = {k: (old.get(k), v) for k, v in keyed.items() if old.get(k) != v}
            if stale:
                raise ValueError(f"{out} holds another evaluation ({stale}); use another --out")
        meta_path.write_text(json.dumps(dict(meta), indent=2) + "\n")
    runs_path = out / RUNS_FILE
    records = read_runs(runs_path)
    if runs_path.exists():  # drop a torn last line so the next append starts a fresh line
        lines = runs_path.read_text().splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            runs_path.write_text("".join(lines[:-1]))
    todo: list[tuple[Controller, list[int]]] = []
    for start in range(0, n, batch_size):
        for c in controllers:
            idx = [i for i in range(start, min(n, start + batch_size))
                   if (c.name, i) not in records]
            if idx:
                todo.append((c, idx))
    if max_new_runs is not None:
        budget, capped = max_new_runs, []
        for c, idx in todo:
            if budget <= 0:
                break
            capped.append((c, idx[:budget]))
            budget -= len(capped[-1][1])
        todo = capped
    total = n * len(controllers)
    skipped = sum(1 for c in controllers for i in range(n) if (c.name, i) in records)
    new = 0
    ex = executor or InProcessExecutor()
    width = max(1, 2 * getattr(ex, "parallelism", 1))
    tasks = {c.name: RunTask(setup, c) for c in controllers}
    queue = list(reversed(todo))
    pending: dict[futures.Future[Any], tuple[Controller, list[int]]] = {}
    lost: dict[tuple[str, int], int] = {}

    def submit(c: Controller, idx: list[int]) -> None:
        z = list(c.z) if c.z is not None else [0.0, 0.0]
        pending[ex.submit(tasks[c.name], z, [0.0, 0.0], idx)] = (c, idx)

    if on_progress:
        on_progress(Progress(skipped, total, 0, skipped))
    with runs_path.open("a") as fh:
        try:
            while queue or pending:
                if should_stop is not None and should_stop():
                    break
                while queue and len(pending) < width:
                    submit(*queue.pop())
                done, _ = futures.wait(pending, return_when=futures.FIRST_COMPLETED)
                for fut in done:
                    c, idx = pending.pop(fut)
                    try:
                        results = fut.result()
                    except (BrokenProcessPool, LostRuns):  # a dead worker: run them again
                        lost[(c.name, idx[0])] = lost.get((c.name, idx[0]), 0) + 1
                        if lost[(c.name, idx[0])] >= 3:
                            raise
                        queue.append((c, idx))
                        continue
                    for i, flat in zip(idx, results, strict=True):
                        rec = _unflatten(flat, c.name)
                        records[(c.name, i)] = rec
                        _append(fh, rec)
                        new += 1
                    if on_progress:
                        on_progress(Progress(skipped + new, total, new, skipped))
        finally:
            for fut in pending:
                fut.cancel()
    return records


def write_report(out: Path, records: Mapping[tuple[str, int], dict[str, Any]],
                 controllers: Sequence[Controller], n: int,
                 meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``table.json``, ``table.md``, ``timing.json`` and ``runs.csv`` from the stored records.

    ``table.json`` holds only deterministic numbers (no timings), so a resumed evaluation
    writes the same file as an uninterrupted one.
    """
    table = aggregate(records, controllers, n)
    if meta:
        table["scenario_hash"] = meta.get("scenario_hash")
        table["seed"] = meta.get("seed")
    names = [c.name for c in controllers]
    in_scope = [records[(c, i)] for c in names for i in range(n) if (c, i) in records]
    timing = timing_summary(in_scope, controllers)
    (out / "table.json").write_text(json.dumps(table, indent=2) + "\n")
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    (out / "table.md").write_text(render_table(table, meta=meta, timing=timing))
    write_csv(out / "runs.csv", in_scope)
    return table


# -- figures --------------------------------------------------------------------------------
def refit_policy(policy: Policy, kernel: str, seed: int = 0) -> Policy:
    """A solution model with ``kernel`` refitted on the policy's own ``(θ_j, z*_j)`` pairs."""
    from ctxcore.models.solution import SolutionModel

    thetas, zs = policy.solutions
    sm = SolutionModel(policy.contexts, policy.variables, kernel=kernel)
    for t, z in zip(thetas, zs, strict=True):
        sm.add(t, z)
    sm.fit(derive(seed, "evaluate-refit", {"matern32": 0, "rbf": 1, "dkl": 2}.get(kernel, 3)))
    return Policy(sm.export(version=policy.version, study_id=policy.study_id))


def policy_heatmaps(policies: Sequence[tuple[str, Policy]], path: Path,
                    resolution: int = 60) -> Path:
    """Paper Fig. 2: one row per solution model, one heat map per output, sampled θ_j as red
    crosses (2-D context spaces)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    first = policies[0][1]
    ctx, var = first.contexts, first.variables
    axes = [np.linspace(ctx.low[i], ctx.high[i], resolution) for i in range(2)]
    mesh = np.meshgrid(*axes, indexing="xy")
    pts = np.tile((ctx.low + ctx.high) / 2.0, (mesh[0].size, 1))
    pts[:, 0], pts[:, 1] = mesh[0].ravel(), mesh[1].ravel()
    fig = Figure(figsize=(4.6 * var.dim, 3.8 * len(policies)), layout="constrained")
    FigureCanvasAgg(fig)
    for r, (title, pol) in enumerate(policies):
        mean = pol.predict(pts).mean
        thetas, _ = pol.solutions
        for i in range(var.dim):
            ax = fig.add_subplot(len(policies), var.dim, r * var.dim + i + 1)
            im = ax.pcolormesh(axes[0], axes[1], mean[:, i].reshape(resolution, resolution),
                               shading="auto", cmap="viridis", vmin=var.low[i],
                               vmax=var.high[i])
            fig.colorbar(im, ax=ax, label=var.names[i])
            if len(thetas):
                ax.scatter(thetas[:, 0], thetas[:, 1], color="red", marker="x", s=30, zorder=3)
            ax.set_xlabel(ctx.names[0])
            ax.set_ylabel(ctx.names[1])
            ax.set_title(f"{var.names[i]}: {title}", fontsize="small")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


#: Four HDV styles, θ = log10 [ω21 (input effort), ω22 (tracking v_ref)], by box corner.
STYLE_TARGETS = {"gentle (smooth inputs, speed no priority)": (1.5, -1.5),
                 "aggressive (hard inputs to hold v_ref)": (-1.5, 1.5),
                 "smooth and speed-keen": (1.5, 1.5),
                 "distance-driven (the log-distance term dominates)": (-1.5, -1.5)}


def pick_styles(scenarios: Sequence[Scenario]) -> list[tuple[str, Scenario]]:
    """Four scenarios whose θ is nearest to the four corners of the θ box (distinct ones)."""
    chosen: list[tuple[str, Scenario]] = []
    used: set[int] = set()
    for name, target in STYLE_TARGETS.items():
        cands = [s for s in scenarios if s.index not in used]
        if not cands:
            break
        s = min(cands, key=lambda s: float(np.sum((np.asarray(s.theta) - target) ** 2)))
        used.add(s.index)
        chosen.append((name, s))
    return chosen


def trajectory_figures(setup: EvalSetup, scenarios: Sequence[Scenario], out: Path,
                       controller: Controller | None = None) -> list[Path]:
    """Position/speed profiles (``cav/plot.py``) of four runs with different HDV styles."""
    from ctxcore.objectives.cav.plot import plot_trajectory

    controller = controller or default_controllers(False)[0]
    paths = []
    for k, (style, sc) in enumerate(pick_styles(scenarios)):
        traj, rec = run_one(setup, controller, sc)
        title = (f"{controller.name}, run {sc.index}: θ = [{sc.theta[0]:.2f}, {sc.theta[1]:.2f}]"
                 f" ({style.split(' (')[0]}); t_f = {traj.t_f:.2f} s, "
                 f"{'safe' if rec['safe'] else 'UNSAFE'}")
        paths.append(plot_trajectory(traj, out / f"trajectory_{k + 1}.png", title=title))
    return paths
