"""Policy quality on every synthetic objective: the paper's settings against the alternatives.

Each *task* is one study — (objective, budget, configuration, seed) — followed by the policy's
error and normalized regret on 1,000 test contexts (``ctxcore.metrics.policy_error``, contexts
drawn from a fixed seed independent of the study seed). Seeds are paired: every configuration
of one seed starts from the same Sobol points (they derive from ``spec.seed`` alone), so two
configurations are compared seed by seed with a paired Wilcoxon signed-rank test.

Results are appended, one JSON line per task, to ``bench/results/policy_quality.jsonl`` as
they finish; the same command skips the tasks already there, so an interrupted run resumes.
``report`` renders ``docs/policy-quality.md`` from that file.

Run (plain-text progress on stdout; resumable)::

    python bench/bench_policy_quality.py run --suite reference   # Example 2: each option
    # --shard 0/2 and --shard 1/2: two processes sharing the tasks
    python bench/bench_policy_quality.py run --suite sampling    # context-sampling rules
    python bench/bench_policy_quality.py run --suite default_sampling  # the default vs random
    python bench/bench_policy_quality.py run --suite objectives  # the other objectives
    python bench/bench_policy_quality.py run --suite ablation    # more single changes
    python bench/bench_policy_quality.py run --suite large       # the 20 x 10 budget
    python bench/bench_policy_quality.py run --suite refit       # surrogate.refit_every: 3
    python bench/bench_policy_quality.py run --suite refit_lag   # surrogate.refit_lag: 1
    python bench/bench_policy_quality.py run --suite lmc         # solution_model.outputs: lmc
    python bench/bench_policy_quality.py run --suite pseudo      # solution_model.pseudo_contexts
    python bench/bench_policy_quality.py run --suite pseudo_large  # the same at 20 x 10
    python bench/bench_policy_quality.py run --suite beta        # inner.beta_schedule: cgp_ucb
    # --objective synthetic.context4 (repeatable): only the tasks on those objectives
    python bench/bench_policy_quality.py report
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from ctxcore import StudySpec

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import RESULTS, machine_info, paired_wilcoxon  # noqa: E402

OBJECTIVES = ["synthetic.nonsmooth_reference", "synthetic.nonsmooth", "synthetic.smooth",
              "synthetic.discontinuous", "synthetic.context4", "synthetic.quadratic1d"]

#: (outer iterations, outer initial, inner iterations, inner initial)
BUDGETS = {"10x8": (10, 3, 8, 5), "20x10": (20, 5, 10, 5)}

#: Seeds 1..10: seed 0 was used for one exploratory run while the options were written, so
#: the reported comparison does not include it.
SEEDS = list(range(1, 11))

#: Test contexts of every policy: 1,000 drawn from this seed, the same for every task.
N_TEST, TEST_SEED = 1000, 12345

#: The paper's settings (Alg. 1-2 as written: UCB with beta = 100, z* = argmax of the
#: posterior mean, ICM solution model, log-det context sampling), and the alternatives.
CONFIGS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "new": {"inner": {"returns": "best_evaluated_mean"},
            "solution_model": {"outputs": "independent"}},
    # one change at a time from the paper's settings
    "best_evaluated_mean": {"inner": {"returns": "best_evaluated_mean"}},
    "independent": {"solution_model": {"outputs": "independent"}},
    "best_observed": {"inner": {"returns": "best_observed"}},
    "qlognei": {"inner": {"acquisition": "qlognei", "returns": "best_evaluated_mean"},
                "solution_model": {"outputs": "independent"}},
    "independent_spread": {"solution_model": {"outputs": "independent",
                                              "noise": "argmax_spread"}},
    "cgp_ucb": {"inner": {"beta_schedule": "cgp_ucb", "returns": "best_evaluated_mean"},
                "solution_model": {"outputs": "independent"}},
    # the paper's settings with random contexts: the default's log-det against random
    "random": {"outer": {"sampling": "random"}},
    # the paper's settings with GP_o's hyperparameters refitted at every third inner step
    # (and each context's last); conditioned on every value in between
    "refit3": {"surrogate": {"refit_every": 3}},
    # the paper's settings with each refit fitted on the data of one step earlier, on a
    # background thread while the step's evaluations run (the fit off the serial part)
    "lag1": {"surrogate": {"refit_lag": 1}},
    # the paper's settings again, run beside lag1 by the same code (the stored "paper" rows
    # predate a change of the kernel's rounding, so they are not lag1's paired baseline)
    "paper_rerun": {},
    # the LMC solution model (one coregionalized component per output), and "independent"
    # run again by the same code as its paired baseline (like paper_rerun)
    "lmc": {"solution_model": {"outputs": "lmc"}},
    "independent_rerun": {"solution_model": {"outputs": "independent"}},
    # the served GP_s also conditioned on 128 pseudo contexts besides the studied ones (the
    # surrogate's argmax_z μ_o there); the count fixed before any run, not tuned. The study
    # is the paper's bit for bit (tests/test_pseudo_contexts.py), so each such study also
    # scores the paper's policy of the same study: "pseudo_base", the paired baseline by the
    # same code
    "pseudo": {"solution_model": {"pseudo_contexts": 128}},
    "pseudo_base": {},
    # the CGP-UCB beta schedule (Krause & Ong 2011: beta_t = 2 log(t^(d/2+2) pi^2 / 3 delta),
    # 21-43 over a 10x8 study of Example 2, against the paper's constant 100) as the one
    # change from the paper's settings, and the paper's settings run beside it by the same
    # code as its paired baseline
    "paper_cgp_ucb": {"inner": {"beta_schedule": "cgp_ucb"}},
    "beta_base": {},
    # the paper's settings run beside the ablation suite by the same code, its paired baseline
    "ablation_base": {},
    # context sampling on top of "independent" (whose own rule is logdet): with one shared
    # data kernel (ICM) log-det and trace rank contexts identically
    **{f"independent_{rule}": {"solution_model": {"outputs": "independent"},
                               "outer": {"sampling": rule}}
       for rule in ("trace", "ipv", "regret", "random", "grid")},
}

SUITES: dict[str, list[tuple[str, str, str]]] = {
    # the reference's Example 2 first: every single change and the combinations
    "reference": [("synthetic.nonsmooth_reference", "10x8", c)
                  for c in ("paper", "new", "independent", "best_evaluated_mean", "qlognei",
                            "independent_spread")],
    "sampling": [("synthetic.nonsmooth_reference", "10x8", f"independent_{rule}")
                 for rule in ("random", "ipv", "regret", "trace", "grid")],
    # the default (paper) settings' log-det context sampling against random contexts
    "default_sampling": [(o, "10x8", c) for o in OBJECTIVES[:3] for c in ("paper", "random")],
    "objectives": [(o, "10x8", c) for o in OBJECTIVES[1:]
                   for c in ("paper", "independent", "qlognei", "independent_spread")],
    "ablation": [(o, "10x8", c) for o in OBJECTIVES
                 for c in ("best_evaluated_mean", "cgp_ucb", "best_observed", "new",
                           "ablation_base")],
    # the refit schedule at the larger budget, where the surrogate holds the most points
    "refit": [(o, "20x10", c) for o in ("synthetic.nonsmooth_reference",
                                       "synthetic.discontinuous")
              for c in ("paper", "refit3")],
    # refits one step behind the data (surrogate.refit_lag: 1) against the paper's
    "refit_lag": [(o, "10x8", c) for o in ("synthetic.nonsmooth_reference",
                                           "synthetic.discontinuous")
                  for c in ("paper_rerun", "lag1")],
    # the LMC against independent outputs and the paper's ICM, all run by the same code
    "lmc": [(o, "10x8", c) for o in ("synthetic.nonsmooth_reference", "synthetic.discontinuous")
            for c in ("lmc", "independent_rerun")],
    # GP_s on pseudo contexts, on every objective (each task records "pseudo_base" too)
    "pseudo": [(o, "10x8", "pseudo") for o in OBJECTIVES],
    # the beta schedule alone: CGP-UCB against the paper's constant beta = 100
    "beta": [(o, "10x8", c) for o in ("synthetic.nonsmooth_reference", "synthetic.nonsmooth",
                                      "synthetic.discontinuous")
             for c in ("beta_base", "paper_cgp_ucb")],
    "pseudo_large": [(o, "20x10", "pseudo") for o in OBJECTIVES],
    # the two strongest alternatives at the larger budget, each against the paper's settings
    # run beside them by the same code (the stored 20x10 "paper" rows predate a change of
    # the kernel's rounding)
    "large": [(o, "20x10", c) for o in ("synthetic.nonsmooth_reference",
                                       "synthetic.discontinuous")
              for c in ("paper_rerun", "independent", "qlognei")],
}

JSONL = RESULTS / "policy_quality.jsonl"
REPORT = Path(__file__).resolve().parent.parent / "docs" / "policy-quality.md"


def spec_for(objective: str, budget: str, config: str, seed: int) -> Any:
    from ctxcore import StudySpec
    from ctxcore.objectives import get

    obj = get(objective).objective()
    jo, ji, ko, ki = BUDGETS[budget]
    d: dict[str, Any] = {
        "name": f"pq-{objective}-{budget}-{config}-{seed}", "seed": seed,
        "objective": {"name": objective, "simulations": 1, "batch_size": 1},
        "contexts": obj.contexts.to_list(), "variables": obj.variables.to_list(),
        "outer": {"iterations": jo, "initial": ji}, "inner": {"iterations": ko, "initial": ki},
    }
    for section, values in CONFIGS[config].items():
        d[section] = {**d.get(section, {}), **values}
    return StudySpec.model_validate(d), obj


def run_task(objective: str, budget: str, config: str, seed: int) -> list[dict[str, Any]]:
    """The task's records: one, or for ``pseudo`` also its study's ``pseudo_base`` policy
    (GP_s on the studied contexts, restored from the study's checkpoint under the paper's
    spec; ``seconds`` is the pseudo study's)."""
    from ctxcore import run_study
    from ctxcore.driver import Observation, StudyDriver

    spec, obj = spec_for(objective, budget, config, seed)
    t0 = time.perf_counter()
    result = run_study(spec)
    seconds = time.perf_counter() - t0
    out = [record(objective, budget, config, seed, result.policy, obj, seconds, spec)]
    if config == "pseudo":
        base, _ = spec_for(objective, budget, "pseudo_base", seed)
        obs = [Observation(e.request, e.value) for e in result.evaluations]
        plain = StudyDriver.restore(base, obs, result.checkpoint).policy
        out.append(record(objective, budget, "pseudo_base", seed, plain, obj, seconds, base))
    return out


def record(objective: str, budget: str, config: str, seed: int, policy: Any, obj: Any,
           seconds: float, spec: StudySpec) -> dict[str, Any]:
    """One study's line of the record: its policy scored on the test contexts (drawn from the
    spec's context distribution)."""
    from ctxcore import policy_error

    err = policy_error(policy, obj, n_test=N_TEST, seed=TEST_SEED,
                       distribution=spec.context_distribution)
    return {"objective": objective, "budget": budget, "config": config, "seed": seed,
            "mean_error": err.mean_error, "max_error": err.max_error,
            "mean_regret": err.mean_regret,
            "mean_normalized_regret": err.mean_normalized_regret,
            "median_normalized_regret": err.median_normalized_regret,
            "seconds": seconds, "overrides": CONFIGS[config]}


def load() -> list[dict[str, Any]]:
    if not JSONL.exists():
        return []
    return [json.loads(line) for line in JSONL.read_text().splitlines() if line.strip()]


def cmd_run(suites: list[str], seeds: list[int], shard: str,
            objectives: list[str] | None = None) -> None:
    done = {(r["objective"], r["budget"], r["config"], r["seed"]) for r in load()}
    todo = [(o, b, c, s) for suite in suites for (o, b, c) in SUITES[suite] for s in seeds
            if (o, b, c, s) not in done and (not objectives or o in objectives)]
    k, n = (int(x) for x in shard.split("/"))
    todo = todo[k::n]  # shard k of n: several processes share the list, each line once
    print(f"{len(todo)} tasks to run ({len(done)} already in {JSONL.name})", flush=True)
    t_start = time.perf_counter()
    JSONL.parent.mkdir(parents=True, exist_ok=True)
    for i, task in enumerate(todo, 1):
        recs = run_task(*task)
        with JSONL.open("a") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in recs)
        rec = recs[0]
        elapsed = time.perf_counter() - t_start
        eta = elapsed / i * (len(todo) - i)
        print(f"[{i}/{len(todo)}] {task[0]} {task[1]} {task[2]} seed {task[3]}: error "
              f"{rec['mean_error']:.3f}, normalized regret {rec['mean_normalized_regret']:.4f}, "
              f"{rec['seconds']:.0f} s (elapsed {elapsed / 60:.1f} min, eta {eta / 60:.1f} min)",
              flush=True)


def _iqr(x: np.ndarray) -> str:
    q1, q2, q3 = np.percentile(x, [25, 50, 75])
    return f"{q2:.3g} [{q1:.3g}, {q3:.3g}] (mean {np.mean(x):.3g})"


def compare(rows: list[dict[str, Any]], objective: str, budget: str, config: str,
            against: str, metric: str) -> dict[str, Any] | None:
    """Paired comparison of ``config`` against ``against`` on the seeds both have."""
    by = defaultdict(dict)
    for r in rows:
        if r["objective"] == objective and r["budget"] == budget:
            by[r["config"]][r["seed"]] = r[metric]
    seeds = sorted(set(by[config]) & set(by[against]))
    if not seeds:
        return None
    a = np.array([by[config][s] for s in seeds])
    b = np.array([by[against][s] for s in seeds])
    return {"n": len(seeds), "a": a, "b": b, "p": paired_wilcoxon(a, b),
            "ratio": float(np.median(a) / np.median(b)) if np.median(b) > 0 else float("nan"),
            "wins": int((a < b).sum())}


def _fmt_p(p: float | None) -> str:
    return "—" if p is None else f"{p:.3f}"


def _ratio(c: dict[str, Any] | None) -> str:
    return f"{c['ratio']:.2f}" if c else ""


def _wins(c: dict[str, Any] | None) -> str:
    return f"{c['wins']}/{c['n']}" if c else ""


def _paired_section(rows: list[dict[str, Any]], config: str, against: str, a: str, b: str,
                    title: str, budget: str = "10x8") -> list[str]:
    """A report section: ``config`` (labelled ``a``) against ``against`` (``b``) at ``budget``,
    paired by seed, on every objective ``against`` was run on there; no lines when there is
    none."""
    objs = sorted({r["objective"] for r in rows
                   if r["config"] == against and r["budget"] == budget}, key=OBJECTIVES.index)
    lines = ["", f"## {title}", "", f"| objective | seeds | nregret {a} | nregret {b} | p | "
             f"ratio {a} / {b} | {a} better on | error {a} / {b} | p |",
             "|---|---|---|---|---|---|---|---|---|"]
    for o in objs:  # compare() keeps the rows of the budget
        cn = compare(rows, o, budget, config, against, "mean_normalized_regret")
        ce = compare(rows, o, budget, config, against, "mean_error")
        if not cn or not ce:
            continue
        lines.append(
            f"| {o.removeprefix('synthetic.')} | {cn['n']} | {_iqr(cn['a'])} | "
            f"{_iqr(cn['b'])} | {_fmt_p(cn['p'])} | {_ratio(cn)} | {_wins(cn)} | "
            f"{np.median(ce['a']):.3g} / {np.median(ce['b']):.3g} | {_fmt_p(ce['p'])} |")
    return lines if objs else []


def cmd_report() -> None:
    rows = load()
    lines = [
        "# Policy quality: the paper's settings against the alternatives",
        "",
        "Generated by `python bench/bench_policy_quality.py report` from "
        "`bench/results/policy_quality.jsonl` (one line per study; the command of each suite "
        "is in the module docstring of `bench/bench_policy_quality.py`). Every study: one noisy "
        "run per evaluation (the objective's default noise), seeds "
        f"{SEEDS[0]}–{SEEDS[-1]} paired (same initial Sobol points per seed), the policy scored "
        f"on {N_TEST} test contexts drawn from seed {TEST_SEED}. *error*: mean distance of μ_s(θ) "
        "to the true z*(θ) in box widths; *nregret*: mean normalized regret "
        "(f(ẑ) − f*) / (max_z f − f*), 0 at the optimum, 1 at the worst z of the box. "
        "Figures are median [IQR] (and mean) over seeds; *p*: two-sided paired Wilcoxon "
        "signed-rank test against the paper's settings on the seeds both have; *wins*: seeds "
        "where the row is better.",
        "",
        "Configurations (spec overrides of the paper's settings):",
        "",
    ]
    used = sorted({r["config"] for r in rows}, key=list(CONFIGS).index)
    for c in used:
        lines.append(f"- `{c}`: `{json.dumps(CONFIGS[c])}`")
    for budget in BUDGETS:
        sub = [r for r in rows if r["budget"] == budget]
        if not sub:
            continue
        jo, ji, ko, ki = BUDGETS[budget]
        lines += ["", f"## Budget {budget}: outer {jo} ({ji} Sobol) × inner {ko}, "
                  f"{ki} Sobol points first",
                  "", "| objective | config | seeds | error | p | nregret | p | nregret ratio "
                  "to paper | wins | s/study |", "|---|---|---|---|---|---|---|---|---|---|"]
        for o in OBJECTIVES:
            cfgs = [c for c in used if any(r["objective"] == o and r["config"] == c
                                           for r in sub)]
            for c in cfgs:
                mine = [r for r in sub if r["objective"] == o and r["config"] == c]
                err = np.array([r["mean_error"] for r in mine])
                nr = np.array([r["mean_normalized_regret"] for r in mine])
                secs = np.median([r["seconds"] for r in mine])
                ce = compare(sub, o, budget, c, "paper", "mean_error") if c != "paper" else None
                cn = (compare(sub, o, budget, c, "paper", "mean_normalized_regret")
                      if c != "paper" else None)
                lines.append(
                    f"| {o.removeprefix('synthetic.')} | {c} | {len(mine)} | {_iqr(err)} | "
                    f"{_fmt_p(ce['p']) if ce else ''} | {_iqr(nr)} | "
                    f"{_fmt_p(cn['p']) if cn else ''} | "
                    f"{_ratio(cn)} | {_wins(cn)} | {secs:.0f} |")
    # context sampling: each rule against random, paired
    names = {"independent": "logdet", "independent_trace": "trace", "independent_ipv": "ipv",
             "independent_regret": "regret", "independent_grid": "grid",
             "independent_random": "random"}
    samp = [r for r in rows if r["config"] in names and r["budget"] == "10x8"]
    objs = sorted({r["objective"] for r in samp if r["config"] == "independent_random"},
                  key=OBJECTIVES.index)
    if objs:
        lines += ["", "## Context sampling at 10x8, against random (on top of `independent`)",
                  "",
                  "| objective | rule | seeds | nregret | p vs random | ratio to random | wins "
                  "| error | p vs random |", "|---|---|---|---|---|---|---|---|---|"]
        for o in objs:
            for c, label in names.items():
                mine = [r for r in samp if r["objective"] == o and r["config"] == c]
                if not mine:
                    continue
                nr = np.array([r["mean_normalized_regret"] for r in mine])
                err = np.array([r["mean_error"] for r in mine])
                cn = compare(samp, o, "10x8", c, "independent_random",
                             "mean_normalized_regret")
                ce = compare(samp, o, "10x8", c, "independent_random", "mean_error")
                other = c != "independent_random" and cn
                lines.append(
                    f"| {o.removeprefix('synthetic.')} | {label} | {len(mine)} | {_iqr(nr)} | "
                    f"{_fmt_p(cn['p']) if other else ''} | "
                    f"{_ratio(cn) if other else ''} | {_wins(cn) if other else ''} | {_iqr(err)} | "
                    f"{_fmt_p(ce['p']) if other else ''} |")
    # paired sections: (config, against, label of each, title, budget)
    pairs = [
        ("paper", "random", "log-det", "random", "Context sampling at 10x8 with the default "
         "settings (log-det on the ICM model): log-det against random", "10x8"),
        ("lag1", "paper_rerun", "lag1", "paper_rerun", "Refits one step behind the data at "
         "10x8: `lag1` against `paper_rerun` (the same code)", "10x8"),
        ("lmc", "independent_rerun", "lmc", "independent", "The LMC solution model at "
         "10x8: `lmc` against `independent_rerun` (the same code)", "10x8"),
        ("lmc", "paper_rerun", "lmc", "ICM", "The LMC solution model at 10x8: `lmc` against "
         "`paper_rerun` (the ICM, the same code)", "10x8"),
        ("pseudo", "pseudo_base", "pseudo", "paper", "GP_s on 128 pseudo contexts at 10x8: "
         "`pseudo` against the paper's policy of the same studies (`pseudo_base`)", "10x8"),
        ("paper_cgp_ucb", "beta_base", "CGP-UCB", "β = 100", "The CGP-UCB β schedule at "
         "10x8: `paper_cgp_ucb` against `beta_base` (the paper's settings, the same code)",
         "10x8"),
        ("pseudo", "pseudo_base", "pseudo", "paper", "GP_s on 128 pseudo contexts at 20x10: "
         "`pseudo` against the paper's policy of the same studies (`pseudo_base`)", "20x10"),
    ]
    # the ablation rows run beside ablation_base, the large suite's beside paper_rerun
    pairs += [(c, against, c, "paper", f"`{c}` at {budget} against `{against}` (the paper's "
               "settings, the same code)", budget)
              for cs, against, budget in ((("best_observed", "cgp_ucb"), "ablation_base", "10x8"),
                                          (("independent", "qlognei"), "paper_rerun", "20x10"))
              for c in cs]
    for config, against, a, b, title, budget in pairs:
        lines += _paired_section(rows, config, against, a, b, title, budget=budget)
    info = machine_info()
    cpu = info.get("cpu", info["processor"])
    lines += ["", f"Report written on: {cpu}, {info['cores']} cores; "
              "the studies ran over several sessions on 2-core shared machines, so seconds per "
              f"study are indicative only; torch {info.get('torch')}, "
              f"botorch {info.get('botorch')}.", ""]
    REPORT.write_text("\n".join(lines))
    print(f"wrote {REPORT} ({len(rows)} studies)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the tasks of some suites not run yet")
    r.add_argument("--suite", action="append", choices=list(SUITES), required=True)
    r.add_argument("--seeds", type=int, nargs="*", default=SEEDS)
    r.add_argument("--shard", default="0/1", help="K/N: run every N-th task from the K-th")
    r.add_argument("--objective", action="append", choices=OBJECTIVES,
                   help="only the suites' tasks on this objective (repeatable; default all)")
    sub.add_parser("report", help="write docs/policy-quality.md")
    args = ap.parse_args()
    if args.cmd == "run":
        cmd_run(args.suite, args.seeds, args.shard, args.objective)
    else:
        cmd_report()


if __name__ == "__main__":
    main()
