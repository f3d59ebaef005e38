"""The MPC of eq. (14): bounds and safety at every predicted step; fallbacks never raise."""

import numpy as np

from ctxcore.objectives.cav import CavParams, run_metrics, simulate
from ctxcore.objectives.cav.hdv import hdv_action
from ctxcore.objectives.cav.mpc import CavMPC, get_solvers

TOL = 1e-6


def _check_prediction(sol, m):
    h = m.horizon
    assert sol.a1.shape == (h,) and sol.p1.shape == (h + 1,)
    for a in (sol.a1, sol.a2):
        assert a.min() >= m.u_min - TOL and a.max() <= m.u_max + TOL
    assert sol.v1[1:].min() >= m.v_min - TOL and sol.v1[1:].max() <= m.v_max + TOL
    d2 = sol.p1[1:] ** 2 + sol.p2[1:] ** 2
    assert np.all(m.r ** 2 - d2 <= TOL)
    # the predicted trajectory is the dynamics eq. (6) applied to the returned inputs
    dt = m.dt
    np.testing.assert_allclose(sol.p1[1:], sol.p1[:-1] + dt * sol.v1[:-1] + 0.5 * dt * dt *
                               sol.a1, atol=1e-12)
    np.testing.assert_allclose(sol.v2[1:], sol.v2[:-1] + dt * sol.a2, atol=1e-12)


def test_every_feasible_solution_respects_bounds_and_safety():
    rng = np.random.default_rng(2)
    hard = 0
    for _ in range(8):
        m = CavMPC()
        p1, p2 = rng.uniform(-2.0, -1.5, 2)
        v1, v2 = rng.uniform(0.2, 0.5, 2)
        w1, w2 = 10.0 ** rng.uniform(-2, 2, 2), 10.0 ** rng.uniform(-2, 2, 2)
        for _ in range(60):
            sol = m.solve([p1, v1, p2, v2], w1, w2)
            if sol.mode == "hard":
                hard += 1
                _check_prediction(sol, m)
            a2 = hdv_action(p2, v2, p1, v1, *w2)
            a1 = sol.u
            p1, v1 = p1 + 0.2 * v1 + 0.02 * a1, v1 + 0.2 * a1
            p2, v2 = p2 + 0.2 * v2 + 0.02 * a2, v2 + 0.2 * a2
            if p1 >= 1.0:
                break
    assert hard >= 150


def test_near_conflict_states_solve_safely():
    """States close to the conflict point, where the safety constraint is active."""
    rng = np.random.default_rng(4)
    active = 0
    for _ in range(40):
        m = CavMPC()
        p1, p2 = rng.uniform(-0.6, -0.25, 2)
        v1, v2 = rng.uniform(0.0, 0.5, 2)
        sol = m.solve([p1, v1, p2, v2], [1.0, 1.0], 10.0 ** rng.uniform(-2, 2, 2))
        if sol.mode == "hard":
            _check_prediction(sol, m)
            d = np.sqrt(sol.p1[1:] ** 2 + sol.p2[1:] ** 2)
            active += d.min() < m.r + 1e-3
    assert active >= 5


def test_solver_is_cached_per_process():
    a = get_solvers(20, 0.2, 0.5, 1e-6, 0.2)
    b = get_solvers(20, 0.2, 0.5, 1e-6, 0.2)
    assert a is b and a["cold"] is b["cold"]


def test_infeasible_start_runs_to_the_end_with_fallbacks():
    params = CavParams()
    state0 = np.array([-0.05, 0.3, -0.04, 0.3])  # both inside r of the conflict point
    traj = simulate(params, np.array([0.0, 0.0]), np.array([0.0, 0.0]), 0, state0=state0)
    assert traj.fallbacks >= 1
    assert traj.modes[0] in ("slack", "default")
    assert traj.exited
    m = run_metrics(traj, params)
    assert m["fallbacks"] == traj.fallbacks
    # the CAV's applied speed stays within its bounds even on fallback steps
    assert traj.v[0].min() >= -1e-9 and traj.v[0].max() <= 0.5 + 1e-9


def test_default_brake_keeps_speed_nonnegative():
    m = CavMPC()
    x = m._default(np.array([-1.0, 0.1, -1.0, 0.3]))
    v = 0.1 + 0.2 * np.cumsum(x[:20])
    assert x[0] == -0.5 and v.min() >= -1e-12
