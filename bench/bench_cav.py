"""Benchmark of the CAV–HDV intersection objective (paper §IV): this tree against a baseline.

``python -m bench.bench_cav [--baseline REV] [--runs N | --cases FILE] [--name NAME]``: the
baseline revision's ``ctxcore`` (default ``0f4ef13``, the code before issue #12) is extracted
with ``git archive`` into a temporary directory and driven by ``bench/cav_worker.py`` in one
process, this tree's by the same worker in another; both get the same seeded cases (z and θ
uniform in [-2, 2]² as a study would ask them, seeds 0..N-1; or ``--cases``, a JSON list of
``{z, theta, seed}`` such as a study's slowest batches,
``docs/results/deadlock/slow_batches.json``) one at a time, alternating which goes first, so
machine load hits both alike. Figures per side: one run (median, p90 s), runs per second on
one core, MPC solve per step (median, p99 ms), warm steps that went to IPOPT, slack
fallbacks, the HDV action and the IRL estimate per step (the estimator replayed on the first
20 runs' HDV trajectories).

Equivalence, on all N runs: how many runs give every metric within 1e-6 relative of the
baseline, and — where a different local optimum of the MPC was taken — whether the safety and
travel-time statistics agree: each side's mean inside the other's 95 % interval, the safe rates'
Wilson intervals overlapping, and the paired travel-time difference's 95 % interval.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

try:
    from bench.common import stats, wilson, write_result
except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
    from common import stats, wilson, write_result  # type: ignore[no-redef]

ROOT = Path(__file__).resolve().parent.parent
WORKER = Path(__file__).resolve().parent / "cav_worker.py"
BASELINE = "0f4ef13"
KEYS = ("value", "travel_time", "accel_integral", "mean_abs_accel", "min_distance", "g_coll")


class Worker:
    """A ``cav_worker.py`` process with ``pythonpath`` first on its path."""

    def __init__(self, pythonpath: Path) -> None:
        env = {**os.environ, "PYTHONPATH": str(pythonpath), "CTX_CAV_FAST": "1"}
        self.proc = subprocess.Popen([sys.executable, str(WORKER)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, text=True, cwd=ROOT)
        self.ready = json.loads(self._readline())
        assert self.ready["ready"]

    def _readline(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit("cav_worker.py died")
        return line

    def ask(self, case: dict[str, Any]) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(case) + "\n")
        self.proc.stdin.flush()
        return json.loads(self._readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(30)


def extract(rev: str, into: Path) -> None:
    """``ctxcore`` of revision ``rev`` under ``into``."""
    tar = into / "src.tar"
    subprocess.run(["git", "archive", "-o", str(tar), rev, "ctxcore"], cwd=ROOT, check=True)
    with tarfile.open(tar) as t:
        t.extractall(into, filter="data")


def mean_ci(x: np.ndarray) -> tuple[float, float, float]:
    m = float(x.mean())
    half = 1.96 * float(x.std(ddof=1)) / math.sqrt(x.size)
    return m, m - half, m + half


def side_figures(res: list[dict[str, Any]], irl_s: list[float]) -> dict[str, Any]:
    run_s = [r["run_s"] for r in res]
    mpc = stats(np.concatenate([r["mpc_ms"] for r in res]) / 1e3, "ms")
    runs = stats(run_s, "s")
    hdv = stats(np.concatenate([r["hdv_s"] for r in res]), "ms")
    irl = stats(irl_s, "ms")
    warm = sum(r["warm_steps"] for r in res)
    warm_ipopt = sum(r["warm_ipopt_steps"] for r in res)
    steps = sum(r["steps"] for r in res)
    return {
        "run_median_s": runs["median_s"], "run_p90_s": runs["p90_s"],
        "runs_per_second_per_core": float(1.0 / np.mean(run_s)),
        "mpc_solve_median_ms": mpc["median_ms"], "mpc_solve_p99_ms": mpc["p99_ms"],
        "mpc_steps": steps, "steps_per_run_mean": steps / len(res),
        "warm_steps": warm, "warm_steps_to_ipopt": warm_ipopt,
        "warm_steps_to_ipopt_share": warm_ipopt / max(warm, 1),
        "cold_steps": sum(r["cold_steps"] for r in res),
        "cold_steps_ipopt": sum(r["cold_ipopt_steps"] for r in res),
        "fallback_steps": int(sum(r["metrics"]["fallbacks"] for r in res)),
        "hdv_action_median_ms": hdv["median_ms"], "hdv_action_p99_ms": hdv["p99_ms"],
        "irl_step_median_ms": irl["median_ms"], "irl_step_p99_ms": irl["p99_ms"],
    }


def equivalence(old: list[dict[str, Any]], new: list[dict[str, Any]]) -> dict[str, Any]:
    mo = [r["metrics"] for r in old]
    mn = [r["metrics"] for r in new]
    n = len(mo)
    rel = np.array([[abs(b[k] - a[k]) / max(abs(a[k]), 1e-12) for k in KEYS]
                    for a, b in zip(mo, mn, strict=True)])
    same = rel.max(axis=1) <= 1e-6
    out: dict[str, Any] = {
        "runs": n,
        "runs_within_1e-6_relative": int(same.sum()),
        "differing_seeds": [i for i in range(n) if not same[i]],
        "worst_relative": {k: float(rel[:, i].max()) for i, k in enumerate(KEYS)},
        "median_relative_of_differing": (
            {k: float(np.median(rel[~same, i])) for i, k in enumerate(KEYS)}
            if (~same).any() else {}),
    }
    for side, m in (("baseline", mo), ("new", mn)):
        safe = int(sum(r["safe"] for r in m))
        tt = np.array([r["travel_time"] for r in m])
        acc = np.array([r["accel_integral"] for r in m])
        out[side] = {"safe": safe, "safe_wilson_95": wilson(safe, n),
                     "travel_time_mean_ci95": mean_ci(tt),
                     "accel_integral_mean_ci95": mean_ci(acc),
                     "min_distance_min": float(min(r["min_distance"] for r in m))}
    b, w = out["baseline"], out["new"]
    diff = np.array([b2["travel_time"] - a2["travel_time"] for a2, b2 in zip(mo, mn, strict=True)])
    out["paired_travel_time_diff_ci95"] = mean_ci(diff)
    out["criteria"] = {
        "travel_time_means_inside_each_others_ci95": bool(
            b["travel_time_mean_ci95"][1] <= w["travel_time_mean_ci95"][0]
            <= b["travel_time_mean_ci95"][2]
            and w["travel_time_mean_ci95"][1] <= b["travel_time_mean_ci95"][0]
            <= w["travel_time_mean_ci95"][2]),
        "safe_rate_intervals_overlap": bool(
            b["safe_wilson_95"][0] <= w["safe_wilson_95"][1]
            and w["safe_wilson_95"][0] <= b["safe_wilson_95"][1]),
        "paired_travel_time_diff_ci95_contains_0": bool(
            out["paired_travel_time_diff_ci95"][1] <= 0.0
            <= out["paired_travel_time_diff_ci95"][2]),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default=BASELINE, help="git revision to compare against")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--name", default="cav", help="bench/results/NAME.json")
    ap.add_argument("--cases", default=None,
                    help="a JSON list of {z, theta, seed} to run instead of --runs random ones")
    args = ap.parse_args()
    if args.cases:
        cases = [{k: c[k] for k in ("z", "theta", "seed")}
                 for c in json.loads(Path(args.cases).read_text())]
    else:
        rng = np.random.default_rng(0)
        cases = [{"z": rng.uniform(-2, 2, 2).tolist(), "theta": rng.uniform(-2, 2, 2).tolist(),
                  "seed": s} for s in range(args.runs)]
    with tempfile.TemporaryDirectory(prefix="ctx-bench-cav-") as tmp:
        extract(args.baseline, Path(tmp))
        sides = {"baseline": Worker(Path(tmp)), "new": Worker(ROOT)}
        res: dict[str, list[dict[str, Any]]] = {s: [] for s in sides}
        loads = []
        for i, case in enumerate(cases):
            order = list(sides) if i % 2 == 0 else list(sides)[::-1]
            for s in order:
                res[s].append(sides[s].ask(case))
            if i % 50 == 0:
                loads.append(os.getloadavg()[0])
                print(f"{i}/{len(cases)} load {loads[-1]:.2f}", file=sys.stderr, flush=True)
        irl: dict[str, list[float]] = {s: [] for s in sides}
        for i in range(min(20, len(cases))):
            for s in (list(sides) if i % 2 == 0 else list(sides)[::-1]):
                irl[s] += sides[s].ask({"irl": res["baseline"][i]["hdv"]})["irl_s"]
        for w in sides.values():
            w.close()
    figures: dict[str, Any] = {s: side_figures(res[s], irl[s]) for s in sides}
    b, w = figures["baseline"], figures["new"]
    figures["ratios_baseline_over_new"] = {
        k: b[k] / w[k] for k in ("run_median_s", "mpc_solve_median_ms", "mpc_solve_p99_ms",
                                 "hdv_action_median_ms", "irl_step_median_ms")}
    figures["ratios_baseline_over_new"]["runs_per_second"] = (
        w["runs_per_second_per_core"] / b["runs_per_second_per_core"])
    figures["equivalence"] = equivalence(res["baseline"], res["new"])
    figures["solver_kinds"] = {s: {k: v for k, v in w.ready.items() if k != "ready"}
                               for s, w in sides.items()}
    figures["baseline_revision"] = args.baseline
    figures["load_average_1min_during"] = loads
    figures["load_average_1min"] = os.getloadavg()[0]
    what = f"--cases {args.cases}" if args.cases else f"--runs {args.runs}"
    name = "" if args.name == "cav" else f" --name {args.name}"
    write_result(args.name, figures,
                 f"python -m bench.bench_cav --baseline {args.baseline} {what}{name}")


if __name__ == "__main__":
    main()
