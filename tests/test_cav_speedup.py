"""The fast MPC path (compiled SQP, ``fast.py``) gives the plain IPOPT path's inputs and metrics."""

import numpy as np
import pytest

from ctxcore import config
from ctxcore.objectives.cav import CavParams, run_metrics, simulate
from ctxcore.objectives.cav import fast as fastmod
from ctxcore.objectives.cav.hdv import hdv_action
from ctxcore.objectives.cav.mpc import CavMPC, get_solvers


@pytest.fixture(scope="module", autouse=True)
def _build_cache(tmp_path_factory):
    """Build the compiled solver once per session in a temporary cache directory."""
    with config.override(cache_dir=tmp_path_factory.mktemp("ctx-cache"), cav_fast=True):
        yield get_solvers(20, 0.2, 0.5, 1e-6, 0.2)


def test_fast_solver_is_available(_build_cache):
    assert "fast" in _build_cache
    assert _build_cache["fast_kind"] in ("compiled", "sqp")


def _random_case(rng, p_range, v_range):
    """A random initial ``[p1, v1, p2, v2]`` and the weights ``ω1``, ``ω2`` (10^U[-2, 2])."""
    p1, p2 = rng.uniform(*p_range, 2)
    v1, v2 = rng.uniform(*v_range, 2)
    return [p1, v1, p2, v2], 10.0 ** rng.uniform(-2, 2, 2), 10.0 ** rng.uniform(-2, 2, 2)


def _advance(state, u, w2):
    """One closed-loop step: the CAV applies ``u``, the HDV its IRL action (eq. 6)."""
    p1, v1, p2, v2 = state
    a2 = hdv_action(p2, v2, p1, v1, *w2)
    return [p1 + 0.2 * v1 + 0.02 * u, v1 + 0.2 * u, p2 + 0.2 * v2 + 0.02 * a2, v2 + 0.2 * a2]


def test_same_inputs_on_closed_loop_states():
    """Warm steps from the same cold solution (IPOPT's; cold starts: the next test) give
    IPOPT's input, except restarts (``CavMPC._fast_tries``: another local optimum allowed),
    which are rare; after one the fast controller takes IPOPT's warm start again."""
    rng = np.random.default_rng(7)
    compared = fast_steps = restarts = 0
    for _ in range(6):
        fast, plain = CavMPC(fast=True), CavMPC(fast=False)
        state, w1, w2 = _random_case(rng, (-2.0, -1.5), (0.2, 0.5))
        state = _advance(state, plain.solve(state, w1, w2).u, w2)
        fast._x, fast._lam_x, fast._lam_g = plain._x, plain._lam_x, plain._lam_g
        for _ in range(40):
            sf = fast.solve(state, w1, w2)
            sp = plain.solve(state, w1, w2)
            assert sf.mode == sp.mode
            compared += 1
            if sf.status == "restart":
                restarts += 1
                fast._x, fast._lam_x, fast._lam_g = plain._x, plain._lam_x, plain._lam_g
                fast._prev = None
            else:
                assert abs(sf.u - sp.u) <= 1e-4
            state = _advance(state, sp.u, w2)
            if state[0] >= 1.0:
                break
        assert plain.fast_steps == 0
        fast_steps += fast.fast_steps
    assert compared >= 100 and fast_steps >= compared // 2  # the fast path did most steps
    assert restarts <= 0.05 * compared, (restarts, compared)


def test_cold_starts_are_checked_kkt_points_mostly_ipopts():
    """The first step of a run: the compiled SQP from ``CavMPC._cold_starts`` instead of the
    cold IPOPT solve. Every accepted answer is feasible and a KKT point by the numpy check;
    most are IPOPT's solution (the others another local optimum), few go to IPOPT."""
    entry = get_solvers(20, 0.2, 0.5, 1e-6, 0.2)
    params = CavParams()
    rng = np.random.default_rng(3)
    cold = same = 0
    for _ in range(40):
        state, w1, w2 = _random_case(rng, (params.p0_low, params.p0_high),
                                     (params.v0_low, params.v0_high))
        new, ref = CavMPC(fast=True), CavMPC(fast=False)
        sn, sr = new.solve(state, w1, w2), ref.solve(state, w1, w2)
        if sn.status != "cold":
            assert new.cold_fast_steps == 0
            continue
        cold += 1
        same += abs(sn.u - sr.u) <= 1e-4
        par = np.r_[state, w1, w2, 1.0]
        assert new.cold_fast_steps == 1
        assert new.violation(new._x, np.asarray(state)) <= 1e-6
        assert fastmod.kkt_residual(entry["kkt"], new._x, par, new._lam_x, new._lam_g,
                                    new._lbx, new._ubx, new._lbg, new._ubg) <= fastmod.KKT_TOL
    assert cold >= 30 and same >= 0.8 * cold, (cold, same)


def test_same_metrics_on_seeded_runs():
    """Same metrics as the IPOPT path, except on runs where a step took another local optimum
    (the cold SQP's first step mostly: on the first steps of 200 seeded runs 5 of its answers
    differed from IPOPT's beyond tolerance, each with a lower MPC cost): at most one of ten
    here, and safety the same on all (``bench/bench_cav.py`` compares 200 runs' statistics)."""
    params = CavParams()
    rng = np.random.default_rng(0)
    same = 0
    for seed in range(10):
        z, theta = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        with config.override(cav_fast=True):
            mf = run_metrics(simulate(params, z, theta, seed), params)
        with config.override(cav_fast=False):
            mp = run_metrics(simulate(params, z, theta, seed), params)
        assert mf["safe"] == mp["safe"]
        same += (all(mf[k] == pytest.approx(mp[k], rel=1e-3)
                     for k in ("travel_time", "accel_integral"))
                 and abs(mf["g_coll"] - mp["g_coll"]) <= 1e-4)
    assert same >= 9


def test_kkt_check_rejects_a_wrong_point():
    entry = get_solvers(20, 0.2, 0.5, 1e-6, 0.2)
    m = CavMPC(fast=False)
    state = [-1.8, 0.3, -1.7, 0.4]
    m.solve(state, [1.0, 1.0], [1.0, 1.0])
    par = np.r_[state, 1.0, 1.0, 1.0, 1.0, 1.0]
    res = fastmod.kkt_residual(entry["kkt"], m._x, par, m._lam_x, m._lam_g, m._lbx, m._ubx,
                               m._lbg, m._ubg)
    assert res <= fastmod.KKT_TOL
    bad = fastmod.kkt_residual(entry["kkt"], m._x + 0.05, par, m._lam_x, m._lam_g, m._lbx,
                               m._ubx, m._lbg, m._ubg)
    assert bad > fastmod.KKT_TOL


def test_compile_failure_falls_back_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(fastmod, "CFLAGS", ["-O2", "-fPIC", "-shared", "--no-such-flag"])
    monkeypatch.setattr(fastmod, "_WARNED", set())
    from ctxcore.objectives.cav.mpc import _nlp
    nlp = _nlp(3, 0.2, 0.5, 1e-6, 0.2, slack=False)
    with config.override(cache_dir=tmp_path), pytest.warns(RuntimeWarning, match="uncompiled"):
        solver, kind = fastmod.fast_solver(nlp, 3, 0.2)
    assert kind == "sqp"
    assert not list(tmp_path.rglob("*.so"))


def test_sqp_steps_match_ipopt_on_the_same_problems_near_the_conflict_point():
    """Warm steps near the conflict point: the SQP tries (``fast``: daqp; ``aug``: daqp on the
    augmented NLP; ``nonconvex``: ipqp) against IPOPT's warm solve of the same problem from the
    same warm start. Every accepted answer is feasible and a KKT point by the numpy check of
    ``fast.kkt_residual``, and the applied input equals IPOPT's on most steps (a different
    local optimum on the others)."""
    entry = get_solvers(20, 0.2, 0.5, 1e-6, 0.2)
    rng = np.random.default_rng(13)
    counts = {"fast": 0, "aug": 0, "nonconvex": 0}
    same = {"fast": 0, "aug": 0, "nonconvex": 0}
    for _ in range(12):
        new, ref = CavMPC(fast=True), CavMPC(fast=False)
        state, w1, w2 = _random_case(rng, (-0.9, -0.4), (0.1, 0.5))
        for _ in range(25):
            if ref._x is not None:  # the same warm start for both
                new._x, new._lam_x, new._lam_g = ref._x, ref._lam_x, ref._lam_g
                new._prev = None
            sn = new.solve(state, w1, w2)
            sr = ref.solve(state, w1, w2)
            if sn.status in counts:
                counts[sn.status] += 1
                same[sn.status] += abs(sn.u - sr.u) <= 1e-4
                par = np.r_[state, w1, w2, 1.0]
                assert new.violation(new._x, np.asarray(state)) <= 1e-6
                assert fastmod.kkt_residual(entry["kkt"], new._x, par, new._lam_x, new._lam_g,
                                            new._lbx, new._ubx, new._lbg,
                                            new._ubg) <= fastmod.KKT_TOL
            state = _advance(state, sr.u, w2)
            if state[0] >= 1.0:
                break
    second = counts["aug"] + counts["nonconvex"]  # steps where the plain daqp SQP failed
    assert counts["fast"] >= 100 and counts["aug"] >= 10 and second >= 30, counts
    assert same["fast"] >= 0.97 * counts["fast"], (same, counts)
    assert same["aug"] + same["nonconvex"] >= 0.85 * second, (same, counts)
