"""Dynamics eq. (6) against the closed form, and the HDV's global one-step IRL minimizer."""

import numpy as np
import pytest

from ctxcore.objectives.cav.dynamics import rollout, step
from ctxcore.objectives.cav.hdv import (
    _real_roots,
    admissible_interval,
    hdv_action,
    hdv_cost,
    stationary_cubic,
)

DT = 0.2


@pytest.mark.parametrize("a", [-1.0, -0.3, 0.0, 0.45, 0.8])
def test_constant_acceleration_matches_closed_form(a):
    p0, v0 = -1.83, 0.37
    n = 150
    p, v = p0, v0
    ps = [p]
    for _ in range(n):
        p, v = step(p, v, a, DT)
        ps.append(p)
    t = DT * np.arange(n + 1)
    np.testing.assert_allclose(ps, p0 + v0 * t + 0.5 * a * t ** 2, rtol=0, atol=1e-10)
    assert v == pytest.approx(v0 + a * t[-1], abs=1e-12)
    pr, vr = rollout(p0, v0, np.full(n, a), DT)
    np.testing.assert_allclose(pr, p0 + v0 * t + 0.5 * a * t ** 2, atol=1e-10)
    np.testing.assert_allclose(vr, v0 + a * t, atol=1e-12)


def test_rollout_matches_stepping_for_varying_inputs():
    rng = np.random.default_rng(3)
    acc = rng.uniform(-1, 0.8, 40)
    p, v = -1.6, 0.25
    ps, vs = [p], [v]
    for a in acc:
        p, v = step(p, v, a, DT)
        ps.append(p)
        vs.append(v)
    pr, vr = rollout(-1.6, 0.25, acc, DT)
    np.testing.assert_allclose(pr, ps, atol=1e-12)
    np.testing.assert_allclose(vr, vs, atol=1e-12)


def _grid_min(p2, v2, p1, v1, w21, w22, lo, hi):
    g = np.linspace(lo, hi, 10001)
    f = hdv_cost(g, p2, v2, p1 + DT * v1, w21, w22, 1.0, 0.5, 1e-6, DT)
    return g, f


def _check(p2, v2, p1, v1, w21, w22):
    lo, hi = admissible_interval(v2, -1.0, 0.8, DT)
    a = hdv_action(p2, v2, p1, v1, w21, w22)
    assert lo - 1e-12 <= a <= hi + 1e-12
    g, f = _grid_min(p2, v2, p1, v1, w21, w22, lo, hi)
    fa = hdv_cost(a, p2, v2, p1 + DT * v1, w21, w22, 1.0, 0.5, 1e-6, DT)
    # never worse than the 10,001-point grid, and the grid gets within its resolution of it
    assert fa <= f.min() + 1e-10
    assert f.min() - fa <= 1e-4 * max(1.0, abs(fa))
    return a, lo, hi


def test_hdv_action_is_grid_global_minimizer_random_states():
    rng = np.random.default_rng(11)
    at_bound = 0
    for _ in range(400):
        p2, p1 = rng.uniform(-2.0, 1.0, 2)
        v2, v1 = rng.uniform(0.0, 0.6), rng.uniform(0.0, 0.5)
        w21, w22 = 10.0 ** rng.uniform(-2, 2, 2)
        a, lo, hi = _check(p2, v2, p1, v1, w21, w22)
        at_bound += a in (lo, hi)
    assert 0 < at_bound < 400  # both interior and boundary minimizers occur


def test_hdv_action_three_real_roots_near_conflict():
    """Constructed states where the log barrier's peak makes f' a cubic with 3 real roots."""
    rng = np.random.default_rng(7)
    three = 0
    picked_far_side = 0
    for _ in range(300):
        v1 = rng.uniform(0.05, 0.4)
        p1 = -DT * v1 + rng.normal(0, 0.005)     # the CAV predicted at the conflict point
        v2 = rng.uniform(0.1, 0.5)
        peak = rng.uniform(-0.8, 0.6)            # a of the barrier's peak, inside the interval
        p2 = -DT * v2 - 0.5 * DT * DT * peak
        w21, w22 = 10.0 ** rng.uniform(-2, 0.5, 2)
        coeffs = stationary_cubic(p2, v2, p1 + DT * v1, w21, w22, 1.0, 0.5, 1e-6, DT)
        lo, hi = admissible_interval(v2, -1.0, 0.8, DT)
        roots = [x for x in _real_roots(coeffs) if lo < x < hi]
        if len(roots) == 3:
            three += 1
            a, _, _ = _check(p2, v2, p1, v1, w21, w22)
            # "the first real root" would often be wrong: the minimizer is an outer root
            picked_far_side += abs(a - roots[0]) > 1e-6
        else:
            _check(p2, v2, p1, v1, w21, w22)
    assert three >= 15
    assert picked_far_side >= 1


def test_hdv_interval_keeps_speed_nonnegative():
    lo, hi = admissible_interval(0.1, -1.0, 0.8, DT)
    assert lo == pytest.approx(-0.5) and hi == 0.8
    a = hdv_action(-0.3, 0.1, -0.25, 0.3, 0.01, 0.01)  # wants to brake hard before the CAV
    assert 0.1 + DT * a >= -1e-12


def _numpy_real_roots(coeffs):
    """The reference: ``np.roots`` (companion-matrix eigenvalues), real ones kept."""
    c = np.trim_zeros(np.asarray(coeffs, float) / np.max(np.abs(coeffs)), "f")
    return sorted(z.real for z in np.roots(c) if abs(z.imag) <= 1e-7 * max(1.0, abs(z.real)))


def test_closed_form_cubic_roots_match_numpy_on_random_cubics():
    """10⁵ cubics: random ones, the HDV model's own (random states and weights) and degenerate
    leading coefficients (exactly zero, 1e-13 and 1e-9 of the others), both outer ones zero
    and a tiny constant term. Every real root
    ``np.roots`` finds in [-5, 5] is found, and no root is found that ``np.roots`` does not
    see (up to double roots that ``np.roots`` reports as a complex pair)."""
    rng = np.random.default_rng(12)
    n = 100_000
    cubics = rng.normal(size=(n, 4))
    m = n // 2
    p2, p1 = rng.uniform(-2.0, 1.0, (2, m))
    v2 = rng.uniform(0.0, 0.6, m)
    w21, w22 = 10.0 ** rng.uniform(-2, 2, (2, m))
    for i in range(m):
        cubics[i] = stationary_cubic(p2[i], v2[i], p1[i], w21[i], w22[i], 1.0, 0.5, 1e-6, DT)
    cubics[m:m + 5000, 0] = 0.0
    cubics[m + 5000:m + 10000, 0] *= 1e-13
    cubics[m + 10000:m + 15000, 0] *= 1e-9
    cubics[m + 15000:m + 16000, 0] = cubics[m + 15000:m + 16000, 3] = 0.0
    cubics[m + 16000:m + 17000, 3] *= 1e-11
    missed = extra = 0
    for c in cubics:
        ref = [x for x in _numpy_real_roots(c) if abs(x) <= 5.0]
        got = [x for x in _real_roots(c) if abs(x) <= 5.0]
        scale = np.max(np.abs(c))
        for x in ref:
            if not any(abs(x - y) <= 1e-6 * max(1.0, abs(x)) for y in got):
                missed += 1
        for y in got:
            # a root the reference misses must at least be a (double) root of the polynomial
            if not any(abs(x - y) <= 1e-6 * max(1.0, abs(x)) for x in ref):
                extra += 1
                assert abs(np.polyval(c / scale, y)) <= 1e-9
    assert missed == 0
    assert extra <= 10, extra  # near-double roots only


def test_closed_form_hdv_action_matches_numpy_roots_minimizer():
    """The HDV's action with the closed-form roots against the same candidate search with
    ``np.roots`` on 2·10⁴ random states (half of them near the conflict point)."""
    rng = np.random.default_rng(5)
    n = 20_000
    worse = 0
    for i in range(n):
        if i % 2:
            v1 = rng.uniform(0.05, 0.4)
            p1 = -DT * v1 + rng.normal(0, 0.01)
            v2 = rng.uniform(0.0, 0.5)
            p2 = -DT * v2 - 0.5 * DT * DT * rng.uniform(-1.0, 0.8)
        else:
            p2, p1 = rng.uniform(-2.0, 1.0, 2)
            v2, v1 = rng.uniform(0.0, 0.6), rng.uniform(0.0, 0.5)
        w21, w22 = 10.0 ** rng.uniform(-2, 2, 2)
        a = hdv_action(p2, v2, p1, v1, w21, w22)
        lo, hi = admissible_interval(v2, -1.0, 0.8, DT)
        p1n = p1 + DT * v1
        cand = [lo, hi] + [x for x in _numpy_real_roots(
            stationary_cubic(p2, v2, p1n, w21, w22, 1.0, 0.5, 1e-6, DT)) if lo < x < hi]
        f = hdv_cost(np.array(cand), p2, v2, p1n, w21, w22, 1.0, 0.5, 1e-6, DT)
        ref = cand[int(np.argmin(f))]
        fa = hdv_cost(a, p2, v2, p1n, w21, w22, 1.0, 0.5, 1e-6, DT)
        if abs(a - ref) > 1e-8:
            # only a tie of two candidates may pick the other one
            assert fa <= f.min() + 1e-12 * max(1.0, abs(f.min()))
            worse += 1
        assert fa <= f.min() + 1e-12 * max(1.0, abs(f.min()))
    assert worse <= 5
