"""Policy quality at equal evaluations: parallel settings against the sequential driver.

    python bench/bench_parallel_quality.py run [--seeds 1 2 3 4 5 6]   # resumable
    python bench/bench_parallel_quality.py report   # bench/results/parallel_quality.json

Reuses ``bench/bench_policy_quality.py`` (its 10x8 budget: outer 10 with 3 Sobol contexts,
inner 8 with 5 Sobol points first; one noisy run per evaluation; the policy scored on its
1,000 test contexts by ``ctxcore.metrics.policy_error``) with the paper's settings, once
sequential (``paper``) and once with ``parallel: {contexts: 4, inner_batch: 2}`` (``p4q2``),
seeds paired (both start from the same Sobol points). The sequential studies are run again
here rather than read from ``policy_quality.jsonl`` (written by an older driver). One JSON line
per study in ``bench/results/parallel_quality.jsonl``; a paired Wilcoxon test per objective.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import bench.bench_policy_quality as pq  # noqa: E402
from bench.common import RESULTS, write_result  # noqa: E402

OBJECTIVES = ["synthetic.nonsmooth_reference", "synthetic.context4"]
CONFIGS = {"paper": {}, "p4q2": {"parallel": {"contexts": 4, "inner_batch": 2}},
           "p2q2": {"parallel": {"contexts": 2, "inner_batch": 2}},
           "p4q2async": {"parallel": {"contexts": 4, "inner_batch": 2,
                                      "mode": "asynchronous"}}}
JSONL = RESULTS / "parallel_quality.jsonl"


def load() -> list[dict[str, Any]]:
    if not JSONL.exists():
        return []
    return [json.loads(line) for line in JSONL.read_text().splitlines() if line.strip()]


def run_asynchronous(objective: str, config: str, seed: int) -> dict[str, Any]:
    """An asynchronous study on a virtual clock: every request in flight has a worker of its
    own and a run time drawn from an exponential of mean 1 (seeded by the study's seed), and
    the one that would finish first is told first. In process the runs end inside ``submit``
    (``run_study`` would tell each before the next is asked), so the order a real pool of
    workers gives is emulated here, deterministically."""
    from ctxcore import StudyDriver
    from ctxcore.executors import aggregate
    from ctxcore.objectives import get

    spec, obj = pq.spec_for(objective, "10x8", config, seed)
    f = get(spec.objective.name, **spec.objective.params)
    rng = np.random.default_rng([seed, 15])
    d = StudyDriver(spec)
    t0 = time.perf_counter()
    now, ends = 0.0, {}
    while not d.done:
        for r in d.ask_batch():
            ends.setdefault((r.outer, r.inner), now + rng.exponential(1.0))
        req = min(d.untold, key=lambda r: ends[(r.outer, r.inner)])
        now = ends.pop((req.outer, req.inner))
        d.tell(req, aggregate([f(req.z, req.theta, s) for s in req.seeds]))
    return pq.record(objective, "10x8", config, seed, d.policy, obj,
                     time.perf_counter() - t0, spec) | {"virtual_clock": now}


def run(seeds: list[int], configs: list[str]) -> None:
    pq.CONFIGS.update(CONFIGS)
    done = {(r["objective"], r["config"], r["seed"]) for r in load()}
    todo = [(o, c, s) for s in seeds for o in OBJECTIVES for c in configs
            if (o, c, s) not in done]
    print(f"{len(todo)} studies to run ({len(done)} already in {JSONL.name})", flush=True)
    t0 = time.perf_counter()
    for i, (o, c, s) in enumerate(todo, 1):
        asynchronous = CONFIGS[c].get("parallel", {}).get("mode") == "asynchronous"
        rec = run_asynchronous(o, c, s) if asynchronous else pq.run_task(o, "10x8", c, s)
        with JSONL.open("a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(f"[{i}/{len(todo)}] {o} {c} seed {s}: normalized regret "
              f"{rec['mean_normalized_regret']:.4f}, error {rec['mean_error']:.3f}, "
              f"{rec['seconds']:.0f} s (elapsed {(time.perf_counter() - t0) / 60:.1f} min)",
              flush=True)


def report() -> dict[str, Any]:
    rows = load()
    out: dict[str, Any] = {"budget": "10x8: outer 10 (3 Sobol) x inner 8 (5 Sobol first), "
                           "1 run per evaluation, 1,000 test contexts", "objectives": {}}
    for o in OBJECTIVES:
        for c in [c for c in CONFIGS if c != "paper"]:
            cmp = pq.compare(rows, o, "10x8", c, "paper", "mean_normalized_regret")
            cme = pq.compare(rows, o, "10x8", c, "paper", "mean_error")
            if cmp is None:
                continue
            secs = {k: float(np.median([r["seconds"] for r in rows if r["objective"] == o
                                        and r["config"] == k])) for k in ("paper", c)}
            out["objectives"].setdefault(o, {})[c] = {
                "seeds": cmp["n"],
                "nregret_parallel": [round(float(x), 5) for x in cmp["a"]],
                "nregret_sequential": [round(float(x), 5) for x in cmp["b"]],
                "mean_nregret_parallel": round(float(np.mean(cmp["a"])), 5),
                "mean_nregret_sequential": round(float(np.mean(cmp["b"])), 5),
                "ratio_of_means": round(float(np.mean(cmp["a"]) / np.mean(cmp["b"])), 3),
                "ratio_of_medians": round(cmp["ratio"], 3),
                "wilcoxon_p": cmp["p"], "parallel_wins": cmp["wins"],
                "mean_error_parallel": round(float(np.mean(cme["a"])), 4),
                "mean_error_sequential": round(float(np.mean(cme["b"])), 4),
                "error_wilcoxon_p": cme["p"],
                "median_seconds": secs}
    return out


def rules(old: Path, config: str) -> dict[str, Any]:
    """One config's records here against the same config's records of an older rule (another
    JSON-lines file, e.g. from a worktree of the old code), both against the sequential
    ``paper`` records here: mean normalized regret (and mean error), paired by seed."""
    label = f"{config}_old"
    rows = load() + [r | {"config": label} for r in map(json.loads, old.read_text().splitlines())
                     if r.get("config") == config]
    out: dict[str, Any] = {}
    for o in OBJECTIVES:
        for a, b in [(config, "paper"), (label, "paper"), (config, label)]:
            c = pq.compare(rows, o, "10x8", a, b, "mean_normalized_regret")
            ce = pq.compare(rows, o, "10x8", a, b, "mean_error")
            if c is None or ce is None:
                continue
            out.setdefault(o, {})[f"{a}_vs_{b}"] = {
                "seeds": c["n"],
                "ratio_of_means": round(float(np.mean(c["a"]) / np.mean(c["b"])), 3),
                "ratio_of_medians": round(float(c["ratio"]), 3),
                "wilcoxon_p": round(float(c["p"]), 4), "wins": c["wins"],
                "nregret_a": [round(float(x), 5) for x in c["a"]],
                "nregret_b": [round(float(x), 5) for x in c["b"]],
                "mean_error_a": round(float(np.mean(ce["a"])), 4),
                "mean_error_b": round(float(np.mean(ce["b"])), 4),
                "error_p": round(float(ce["p"]), 4)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    r.add_argument("--config", nargs="+", default=["paper", "p4q2"], choices=list(CONFIGS))
    sub.add_parser("report")
    ru = sub.add_parser("rules", help="a config here against an older rule's records of it")
    ru.add_argument("old", type=Path, help="the older rule's JSON lines")
    ru.add_argument("--config", default="p4q2async", choices=list(CONFIGS))
    ru.add_argument("--name", default="parallel_quality_async_gpo")
    args = ap.parse_args()
    if args.cmd == "rules":
        write_result(args.name, rules(args.old, args.config),
                     command="python bench/bench_parallel_quality.py " + " ".join(sys.argv[1:]))
        return
    if args.cmd == "run":
        run(args.seeds, args.config)
    write_result("parallel_quality", report(),
                 command="python bench/bench_parallel_quality.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
