"""Benchmark of the CAV–HDV intersection objective (paper §IV): MPC, full runs, IRL.

Figures, for the plain IPOPT controller and the fast path (compiled SQP warm steps, ``fast.py``)
on the same seeded runs (z and θ uniform in [-2, 2]² as a study would ask them): MPC solve per
step (median, p99 ms), one full run (median s), runs per second on one core, the share of steps
the fast path solved, and the moving-horizon IRL estimate per step. The two variants alternate
run by run so machine load hits both alike. The equality check runs ``N_EQUAL`` seeded runs with
both and compares the metrics (travel_time and accel_integral within 1e-3 relative, ``safe``
identical, g_coll within 1e-4). A spawned subprocess checks the compiled solver loads there.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from typing import Any

import numpy as np

try:
    from bench.common import stats, write_result
except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
    from common import stats, write_result  # type: ignore[no-redef]
from ctxcore.objectives.cav import CavParams, HdvObservation, IrlEstimator, run_metrics, simulate
from ctxcore.objectives.cav.mpc import get_solvers

N_RUNS = 60
N_EQUAL = 100
VARIANTS = {"plain": "0", "fast": "1"}


def _spawned_kind() -> str:
    params = CavParams()
    entry = get_solvers(params.horizon, params.dt, params.v_ref, params.eps, params.r)
    simulate(params, np.zeros(2), np.zeros(2), 0)
    return str(entry.get("fast_kind"))


def _run(params: CavParams, variant: str, z: np.ndarray, theta: np.ndarray, seed: int) -> Any:
    os.environ["CTX_CAV_FAST"] = VARIANTS[variant]
    t0 = time.perf_counter()
    traj = simulate(params, z, theta, seed)
    return traj, time.perf_counter() - t0


def main() -> None:
    params = CavParams()
    os.environ["CTX_CAV_FAST"] = "1"
    t0 = time.perf_counter()
    entry = get_solvers(params.horizon, params.dt, params.v_ref, params.eps, params.r)
    build_s = time.perf_counter() - t0
    for v in VARIANTS:
        _run(params, v, np.zeros(2), np.zeros(2), 0)  # warm-up
    rng = np.random.default_rng(0)
    cases = [(rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2), s) for s in range(N_EQUAL)]
    run_s: dict[str, list[float]] = {v: [] for v in VARIANTS}
    mpc_ms: dict[str, list[float]] = {v: [] for v in VARIANTS}
    steps = {v: 0 for v in VARIANTS}
    fallbacks = {v: 0 for v in VARIANTS}
    metrics: dict[str, list[dict[str, float]]] = {v: [] for v in VARIANTS}
    trajs = []
    for i, (z, theta, s) in enumerate(cases):
        order = list(VARIANTS) if i % 2 == 0 else list(VARIANTS)[::-1]
        for v in order:
            traj, dt = _run(params, v, z, theta, s)
            metrics[v].append(run_metrics(traj, params))
            if i < N_RUNS:
                run_s[v].append(dt)
                mpc_ms[v].extend(traj.mpc_ms.tolist())
                steps[v] += traj.a.shape[1]
                fallbacks[v] += traj.fallbacks
                if v == "plain":
                    trajs.append(traj)
    os.environ["CTX_CAV_FAST"] = "1"
    mismatches = []
    worst = {"travel_time": 0.0, "accel_integral": 0.0, "g_coll": 0.0}
    for (_, _, s), mf, mp_ in zip(cases, metrics["fast"], metrics["plain"], strict=True):
        e = {k: abs(mf[k] - mp_[k]) / (1.0 if k == "g_coll" else max(abs(mp_[k]), 1e-12))
             for k in worst}
        for k in worst:
            worst[k] = max(worst[k], e[k])
        if (e["travel_time"] > 1e-3 or e["accel_integral"] > 1e-3 or e["g_coll"] > 1e-4
                or mf["safe"] != mp_["safe"]):
            mismatches.append(s)
    irl_s: list[float] = []
    for traj in trajs[:20]:
        est = IrlEstimator()
        for k in range(traj.a.shape[1]):
            obs = HdvObservation(traj.p[0, k], traj.v[0, k], traj.p[1, k], traj.v[1, k],
                                 traj.a[1, k])
            t0 = time.perf_counter()
            est.make_step(obs)
            irl_s.append(time.perf_counter() - t0)
    with mp.get_context("spawn").Pool(1) as pool:
        spawned = pool.apply(_spawned_kind)
    figures: dict[str, Any] = {}
    for v in VARIANTS:
        mpc = stats(np.asarray(mpc_ms[v]) / 1e3, "ms")
        runs = stats(run_s[v], "s")
        figures[v] = {
            "mpc_solve_median_ms": mpc["median_ms"],
            "mpc_solve_p99_ms": mpc["p99_ms"],
            "run_median_s": runs["median_s"],
            "run_p90_s": runs["p90_s"],
            "runs_per_second_per_core": float(1.0 / np.mean(run_s[v])),
            "steps_per_run_mean": steps[v] / N_RUNS,
            "fallback_steps": fallbacks[v],
            "mpc_steps": mpc["n"],
        }
    irl = stats(irl_s, "ms")
    figures.update({
        "speedup_run_median": figures["plain"]["run_median_s"] / figures["fast"]["run_median_s"],
        "speedup_runs_per_second": (figures["fast"]["runs_per_second_per_core"]
                                    / figures["plain"]["runs_per_second_per_core"]),
        "fast_kind": entry.get("fast_kind"),
        "fast_kind_in_spawned_process": spawned,
        "solver_build_s": build_s,
        "equality_runs": N_EQUAL,
        "equality_mismatches": len(mismatches),
        "equality_mismatch_seeds": mismatches,
        "equality_worst_rel_travel_time": worst["travel_time"],
        "equality_worst_rel_accel_integral": worst["accel_integral"],
        "equality_worst_abs_g_coll": worst["g_coll"],
        "irl_step_median_ms": irl["median_ms"],
        "irl_step_p99_ms": irl["p99_ms"],
        "runs": N_RUNS,
        "load_average_1min": os.getloadavg()[0],
    })
    write_result("cav", figures, "python -m bench.bench_cav")


if __name__ == "__main__":
    main()
