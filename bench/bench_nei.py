"""qLogNEI with the baseline's posterior cached (``BaselineCachedLogNEI``) against BoTorch's
``qLogNoisyExpectedImprovement``, side by side on a stored constrained CAV study's data.

The stored study (an SQLite store, gzipped) is rebuilt batch by batch at its stored requests
and values (no acquisition is run for that); at each of ``--at`` told evaluations one
constrained argmax (``Surrogate.nei_argmax`` at the next context being run, the study's
constraint GPs, seed 1) is timed with each class, alternating, ``--repeat`` times: median
seconds, their ratio and the distance between the two argmaxes.

    python bench/bench_nei.py                      # docs/results/cav905-p4q2/s1-store.db.gz

``--quality SIDE`` instead runs the policy-quality bench's ``qlognei`` configuration (10 x 8,
``bench/bench_policy_quality.py``) with one class (``botorch`` or ``cached``), seeds 1-10, on
Example 2 and ``context4``, appending to ``bench/results/nei_quality.jsonl`` (resumable: a
done (side, objective, seed) is skipped); ``--report`` pairs the two sides by seed::

    python bench/bench_nei.py --quality botorch & python bench/bench_nei.py --quality cached
    python bench/bench_nei.py --report
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import RESULTS, ROOT, write_result  # noqa: E402

QUALITY = RESULTS / "nei_quality.jsonl"
OBJECTIVES = ("synthetic.nonsmooth_reference", "synthetic.context4")


def quality(side: str, seeds: list[int]) -> None:
    from botorch.acquisition import qLogNoisyExpectedImprovement

    import ctxcore.models.surrogate as surrogate_module
    from bench.bench_policy_quality import run_task

    if side == "botorch":
        surrogate_module.BaselineCachedLogNEI = qLogNoisyExpectedImprovement  # type: ignore
    done = set()
    if QUALITY.exists():
        done = {(r["side"], r["objective"], r["seed"])
                for r in map(json.loads, QUALITY.read_text().splitlines())}
    for objective in OBJECTIVES:
        for seed in seeds:
            if (side, objective, seed) in done:
                continue
            row = {"side": side, **run_task(objective, "10x8", "qlognei", seed)}
            with QUALITY.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(f"{side} {objective} seed {seed}: normalized regret "
                  f"{row['mean_normalized_regret']:.4f}, {row['seconds']:.0f} s", flush=True)


def report() -> None:
    from bench.bench_policy_quality import compare

    # the two sides as two configs of the policy-quality record, paired by its own compare
    rows = [{**r, "config": r["side"]}
            for r in map(json.loads, QUALITY.read_text().splitlines())]
    out = {}
    for objective in OBJECTIVES:
        c = compare(rows, objective, "10x8", "cached", "botorch", "mean_normalized_regret")
        if c is None:
            continue
        a, b = c["a"], c["b"]
        seconds = {(r["config"], r["seed"]): r["seconds"] for r in rows
                   if r["objective"] == objective}
        seeds = sorted(s for (side, s) in seconds if side == "cached" and ("botorch", s) in seconds)
        out[objective] = {"seeds": seeds, "cached": a.tolist(), "botorch": b.tolist(),
                          "ratio_of_means": float(a.mean() / b.mean()),
                          "identical_seeds": int(np.sum(np.isclose(a, b, rtol=1e-9, atol=0))),
                          "wilcoxon_p": c["p"],
                          "seconds_cached": sum(seconds[("cached", s)] for s in seeds),
                          "seconds_botorch": sum(seconds[("botorch", s)] for s in seeds)}
    write_result("nei_quality", out, "python bench/bench_nei.py --report")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quality", choices=["botorch", "cached"])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 11)))
    ap.add_argument("--report", action="store_true")
    ap.add_argument("--store", default=str(ROOT / "docs/results/cav905-p4q2/s1-store.db.gz"))
    ap.add_argument("--at", type=int, nargs="+", default=[100, 250, 400, 600, 740])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--name", default="nei_cached")
    args = ap.parse_args()
    if args.quality:
        quality(args.quality, args.seeds)
        return
    if args.report:
        report()
        return

    from botorch.acquisition import qLogNoisyExpectedImprovement

    import ctxcore.models.surrogate as surrogate_module
    from ctxcore.driver import StudyDriver
    from ctxcore.spec import StudySpec
    from services.api.db import Database
    from services.api.store import Store

    tmp = Path(tempfile.mkdtemp(prefix="bench-nei-")) / "store.db"
    with gzip.open(args.store) as src, tmp.open("wb") as dst:
        shutil.copyfileobj(src, dst)
    store = Store(Database(f"sqlite:///{tmp}"))
    study = store.list_studies(1, 0)[0][0]
    spec = StudySpec.model_validate(study.spec)
    obs, _ = store.told_observations(study.id)
    by = {(o.request.outer, o.request.inner): o for o in obs}
    driver = StudyDriver(spec)
    cached = surrogate_module.BaselineCachedLogNEI
    rows = []
    told = 0
    for at in sorted(args.at):
        while told < at:  # whole batches at their stored requests (the restore's adoption)
            pairs = driver._schedule[driver._batch_index]
            if not all(p in by for p in pairs):
                break
            driver._as_stored = {p: by[p].request for p in pairs}
            for r in driver.ask_batch():
                o = by[(r.outer, r.inner)]
                driver.tell(r, o.value, o.variance, o.metrics)
                told += 1
            driver._as_stored = {}
        theta = driver._thetas[max(driver._thetas)]
        cons = list(driver.constraints.values())
        times: dict[str, list[float]] = {"botorch": [], "cached": []}
        zs: dict[str, np.ndarray] = {}
        for _ in range(args.repeat):
            for name, cls in (("botorch", qLogNoisyExpectedImprovement), ("cached", cached)):
                surrogate_module.BaselineCachedLogNEI = cls
                t0 = time.perf_counter()
                zs[name] = driver.surrogate.nei_argmax(theta, seed=1, constraints=cons)
                times[name].append(time.perf_counter() - t0)
        surrogate_module.BaselineCachedLogNEI = cached
        row = {"told": told, "gp_points": driver.surrogate.n,
               "botorch_s": statistics.median(times["botorch"]),
               "cached_s": statistics.median(times["cached"]),
               "argmax_distance": float(np.abs(zs["botorch"] - zs["cached"]).max())}
        row["ratio"] = row["cached_s"] / row["botorch_s"]
        rows.append(row)
        print(f"{told} told ({row['gp_points']} GP points): BoTorch {row['botorch_s']:.2f} s, "
              f"cached {row['cached_s']:.2f} s ({row['ratio']:.2f}x), argmaxes "
              f"{row['argmax_distance']:.1e} apart", flush=True)
    write_result(args.name, {"store": str(Path(args.store).relative_to(ROOT)), "rows": rows},
                 "python bench/bench_nei.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
