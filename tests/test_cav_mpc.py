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


# A run of the paper-scale study (seed 0) in which both cars stop before the conflict point
# and stay there: from step ~24 on every step is a cold, infeasible hard problem and a slack
# solve with the same inputs.
DEADLOCK = (np.array([2.0, -0.42951663312954724]), np.array([-0.6279997946505267,
                                                             -0.8594961937926946]), 728961761)


def test_a_repeated_cold_step_returns_the_same_solution_as_solving_it(monkeypatch):
    """``reuse_cold``: the deadlocked run's trajectory, modes and solver counters are bit for
    bit those of solving every step, and almost every deadlocked step is a reuse."""
    from ctxcore.objectives.cav import mpc as mpc_mod
    from ctxcore.objectives.cav import sim as sim_mod

    params = CavParams(max_steps=60)
    z, theta, seed = DEADLOCK
    built: list[CavMPC] = []
    solves = {"n": 0}
    inner = mpc_mod.CavMPC._solve

    def counting(self, *args):
        solves["n"] += 1
        return inner(self, *args)

    def runs(reuse: bool):
        def make(**kw):
            m = CavMPC(**kw, reuse_cold=reuse)
            built.append(m)
            return m
        monkeypatch.setattr(sim_mod, "CavMPC", make)
        solves["n"] = 0
        traj = simulate(params, z, theta, seed)
        return traj, built[-1], solves["n"]

    monkeypatch.setattr(mpc_mod.CavMPC, "_solve", counting)
    solved, m_solved, n_solved = runs(False)
    reused, m_reused, n_reused = runs(True)
    assert not solved.exited and solved.fallbacks >= 30  # the deadlock
    assert n_solved == 60 and n_reused < 30  # the repeated steps were not solved again
    for key in ("p", "v", "a"):
        np.testing.assert_array_equal(getattr(reused, key), getattr(solved, key))
    assert reused.modes == solved.modes
    a, b = run_metrics(reused, params), run_metrics(solved, params)
    assert {k: a[k] for k in a if k != "mpc_ms_median"} == \
        {k: b[k] for k in b if k != "mpc_ms_median"}  # the one timing metric differs
    for counter in ("fast_steps", "nonconvex_steps", "cold_fast_steps", "restart_steps"):
        assert getattr(m_reused, counter) == getattr(m_solved, counter)


def test_a_warm_step_is_never_reused():
    """Equal inputs on a warm step are solved: the warm start is an input of its own."""
    m = CavMPC()
    state, w1, w2 = [-1.6, 0.4, -1.7, 0.45], [1.0, 1.0], [1.0, 1.0]
    calls = []
    inner = m._solve
    m._solve = lambda *a: calls.append(1) or inner(*a)  # type: ignore[method-assign]
    first = m.solve(state, w1, w2)
    assert first.mode == "hard" and m._x is not None  # solved: the next step is warm
    m.solve(state, w1, w2)
    m.solve(state, w1, w2)
    assert len(calls) == 3
    m.reset()
    again = m.solve(state, w1, w2)  # cold, and the last cold step's inputs: reused
    assert len(calls) == 3
    np.testing.assert_array_equal(again.a1, first.a1)
    assert again.status == first.status


# Another run of that study: both cars stop inside r of each other and the CAV creeps on at
# ~1e-7 m/s, so no two steps have the same inputs; every hard problem is infeasible.
CREEP = (np.array([2.0, 0.41546883602397333]), np.array([-2.0, -0.09788189944164372]), 694718501)


def test_first_step_unsafe_matches_a_brute_force_search_of_the_input_box():
    """The closed-form certificate against a 201 × 201 grid of both inputs: when it says no
    input keeps the first step safe, none on the grid does; when it says some may, the grid
    has one within 1e-6 of the constraint (the grid spacing's error, 2e-4 m² at most)."""
    m = CavMPC()
    rng = np.random.default_rng(7)
    grid = np.linspace(m.u_min, m.u_max, 201)
    a1, a2 = np.meshgrid(grid, grid)
    half = 0.5 * m.dt ** 2
    seen = {True: 0, False: 0}
    for _ in range(400):
        state = np.array([rng.uniform(-0.3, 0.1), rng.uniform(0, 0.5),
                          rng.uniform(-0.3, 0.1), rng.uniform(0, 0.5)])
        p1 = state[0] + m.dt * state[1] + half * a1
        p2 = state[2] + m.dt * state[3] + half * a2
        best = np.min(m.r ** 2 - (p1 ** 2 + p2 ** 2))  # the least violation on the grid
        unsafe = m.first_step_unsafe(state)
        seen[unsafe] += 1
        if unsafe:
            assert best > 1e-6
        else:
            assert best <= 1e-6 + 2e-4
    assert seen[True] > 50 and seen[False] > 50  # both verdicts were exercised


def test_an_infeasible_hard_problem_goes_straight_to_the_slack_solve(monkeypatch):
    """With the certificate the creeping deadlock's trajectory, modes and metrics are bit for
    bit those of trying the hard problem first at every step, and IPOPT never sees it."""
    from ctxcore.objectives.cav import mpc as mpc_mod

    params = CavParams(max_steps=60)
    z, theta, seed = CREEP
    calls: list[str] = []
    call = mpc_mod.CavMPC._call

    def named(solver, args):
        calls.append(solver.name())
        return call(solver, args)

    monkeypatch.setattr(mpc_mod.CavMPC, "_call", staticmethod(named))
    with_cert = simulate(params, z, theta, seed)
    cert_calls = list(calls)
    monkeypatch.setattr(mpc_mod.CavMPC, "first_step_unsafe", lambda self, state: False)
    calls.clear()
    tried = simulate(params, z, theta, seed)
    assert not tried.exited and tried.fallbacks >= 30
    for key in ("p", "v", "a"):
        np.testing.assert_array_equal(getattr(with_cert, key), getattr(tried, key))
    assert with_cert.modes == tried.modes
    a, b = run_metrics(with_cert, params), run_metrics(tried, params)
    assert {k: a[k] for k in a if k != "mpc_ms_median"} == \
        {k: b[k] for k in b if k != "mpc_ms_median"}
    hard = [n for n in cert_calls if "slack" not in n]
    assert len(cert_calls) - len(hard) == with_cert.fallbacks  # one slack solve a fallback
    # without the certificate IPOPT tried (and failed) the hard problem at every one of them
    assert len([n for n in calls if "slack" not in n]) >= len(hard) + with_cert.fallbacks
    assert len(hard) <= 2  # the steps before the cars stood inside r of each other
