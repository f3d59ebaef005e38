"""Benchmark of the CAV–HDV intersection objective (paper §IV): MPC, full runs, IRL.

Figures: MPC solve per step (median, p99 ms), one full run (median s), runs per second on one
core, and the moving-horizon IRL estimate per step (median ms). Runs are seeded; z and θ are
drawn uniformly in [-2, 2]² as a study would ask them.
"""

from __future__ import annotations

import time

import numpy as np

try:
    from bench.common import stats, write_result
except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
    from common import stats, write_result  # type: ignore[no-redef]
from ctxcore.objectives.cav import CavParams, HdvObservation, IrlEstimator, simulate
from ctxcore.objectives.cav.mpc import get_solvers

N_RUNS = 60


def main() -> None:
    params = CavParams()
    get_solvers(params.horizon, params.dt, params.v_ref, params.eps, params.r)  # build once
    rng = np.random.default_rng(0)
    simulate(params, np.zeros(2), np.zeros(2), 0)  # warm-up
    run_s: list[float] = []
    mpc_ms: list[float] = []
    steps = 0
    fallbacks = 0
    trajs = []
    for s in range(N_RUNS):
        z, theta = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        t0 = time.perf_counter()
        traj = simulate(params, z, theta, s)
        run_s.append(time.perf_counter() - t0)
        mpc_ms.extend(traj.mpc_ms.tolist())
        steps += traj.a.shape[1]
        fallbacks += traj.fallbacks
        trajs.append(traj)
    irl_s: list[float] = []
    for traj in trajs[:20]:
        est = IrlEstimator()
        for k in range(traj.a.shape[1]):
            obs = HdvObservation(traj.p[0, k], traj.v[0, k], traj.p[1, k], traj.v[1, k],
                                 traj.a[1, k])
            t0 = time.perf_counter()
            est.make_step(obs)
            irl_s.append(time.perf_counter() - t0)
    mpc = stats(np.asarray(mpc_ms) / 1e3, "ms")
    runs = stats(run_s, "s")
    irl = stats(irl_s, "ms")
    figures = {
        "mpc_solve_median_ms": mpc["median_ms"],
        "mpc_solve_p99_ms": mpc["p99_ms"],
        "run_median_s": runs["median_s"],
        "run_p90_s": runs["p90_s"],
        "runs_per_second_per_core": float(1.0 / np.mean(run_s)),
        "irl_step_median_ms": irl["median_ms"],
        "irl_step_p99_ms": irl["p99_ms"],
        "steps_per_run_mean": steps / N_RUNS,
        "fallback_steps": fallbacks,
        "runs": N_RUNS,
        "mpc_steps": mpc["n"],
    }
    write_result("cav", figures, "python -m bench.bench_cav")


if __name__ == "__main__":
    main()
