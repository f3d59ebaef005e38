"""One side of ``bench/bench_cav.py``: runs the CAV simulations it is sent, with whichever
``ctxcore`` is first on ``PYTHONPATH`` (the tree, or an extracted older revision).

Reads one JSON case per line on stdin (``{"z": [..], "theta": [..], "seed": s}`` or
``{"irl": [[p1, v1, p2, v2, a2], ...]}`` to time the IRL estimator on a recorded HDV trajectory)
and answers one JSON line each: the run's metrics, its wall time, the MPC time per step, the
solver behind each step (counted by wrapping ``CavMPC.solve``, which both revisions have) and
the time of every HDV action. Only the standard interfaces of ``ctxcore.objectives.cav`` are
used, so the same worker drives today's code and an older revision alike.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from ctxcore.objectives.cav import CavParams, HdvObservation, IrlEstimator, run_metrics, simulate
from ctxcore.objectives.cav import mpc as mpc_mod
from ctxcore.objectives.cav import sim as sim_mod

FAST_STATUSES = ("fast", "aug", "nonconvex", "cold", "restart")  # solved by fast.py's SQPs


def main() -> None:
    params = CavParams()
    steps: list[tuple[bool, str]] = []  # (warm, status) of every MPC step of the current run
    hdv_s: list[float] = []
    solve = mpc_mod.CavMPC.solve
    action = sim_mod.hdv_action

    def counted_solve(self, *args, **kw):  # type: ignore[no-untyped-def]
        warm = self._x is not None
        sol = solve(self, *args, **kw)
        steps.append((warm, sol.status))
        return sol

    def timed_action(*args, **kw):  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        a = action(*args, **kw)
        hdv_s.append(time.perf_counter() - t0)
        return a

    mpc_mod.CavMPC.solve = counted_solve  # type: ignore[method-assign]
    sim_mod.hdv_action = timed_action
    simulate(params, np.zeros(2), np.zeros(2), 0)  # build the solvers, warm the caches
    entry = mpc_mod.get_solvers(params.horizon, params.dt, params.v_ref, params.eps, params.r)
    print(json.dumps({"ready": True, "fast_kind": entry.get("fast_kind"),
                      "nonconvex_kind": entry.get("nonconvex_kind")}), flush=True)
    for line in sys.stdin:
        case = json.loads(line)
        if "irl" in case:
            est = IrlEstimator()
            times = []
            for row in case["irl"]:
                obs = HdvObservation(*row)
                t0 = time.perf_counter()
                est.make_step(obs)
                times.append(time.perf_counter() - t0)
            print(json.dumps({"irl_s": times}), flush=True)
            continue
        steps.clear()
        hdv_s.clear()
        t0 = time.perf_counter()
        traj = simulate(params, np.asarray(case["z"]), np.asarray(case["theta"]), case["seed"])
        run_s = time.perf_counter() - t0
        warm_ipopt = sum(w and s not in FAST_STATUSES for w, s in steps)
        hdv = [[float(x) for x in (traj.p[0, k], traj.v[0, k], traj.p[1, k], traj.v[1, k],
                                   traj.a[1, k])] for k in range(traj.a.shape[1])]
        print(json.dumps({
            "metrics": run_metrics(traj, params), "run_s": run_s,
            "mpc_ms": traj.mpc_ms.tolist(), "steps": len(steps),
            "warm_steps": sum(w for w, _ in steps), "warm_ipopt_steps": warm_ipopt,
            "cold_steps": sum(not w for w, _ in steps),
            "cold_ipopt_steps": sum(not w and s not in FAST_STATUSES for w, s in steps),
            "hdv_s": hdv_s, "hdv": hdv,
        }), flush=True)


if __name__ == "__main__":
    main()
