"""Moving-horizon IRL: recovers θ on informative windows, returns its prior otherwise."""

import numpy as np

from ctxcore.objectives.cav import CavParams, HdvObservation, IrlEstimator, simulate
from ctxcore.objectives.cav.hdv import hdv_action
from ctxcore.objectives.cav.irl import box_lsq

# Measured: over 30 runs with random θ ∈ [-2, 2]² (1288 informative windows) the largest error
# of θ̂ on noise-free trajectories was 1.1e-10; the test allows 1e-6.
TOL = 1e-6


def _observations(traj):
    return [HdvObservation(traj.p[0, k], traj.v[0, k], traj.p[1, k], traj.v[1, k],
                           traj.a[1, k]) for k in range(traj.a.shape[1])]


def test_recovers_theta_on_informative_windows():
    rng = np.random.default_rng(21)
    params = CavParams()
    informative = 0
    for i in range(8):
        theta = rng.uniform(-2, 2, 2)
        traj = simulate(params, np.array([-1.0, 0.5]), theta, 100 + i)
        est = IrlEstimator()
        for obs in _observations(traj):
            th = est.make_step(obs)
            if est.informative:
                informative += 1
                assert np.abs(th - theta).max() < TOL
            else:
                np.testing.assert_array_equal(th, [0.0, 0.0])
    assert informative >= 100


def test_prior_when_standing_still_or_constant_speed():
    est = IrlEstimator(prior=(0.5, -0.5))
    for _ in range(25):  # standing still: a = 0, v = 0 gives no information on ω21
        th = est.make_step((-1.0, 0.3, -1.0, 0.0, 0.0))
    np.testing.assert_array_equal(th, [0.5, -0.5])
    assert not est.informative
    est.reset()
    for k in range(25):  # cruising at v_ref: zero rows
        th = est.make_step((-3.0 + 0.1 * k, 0.5, 2.0 + 0.1 * k, 0.5, 0.0))
    np.testing.assert_array_equal(th, [0.5, -0.5])


def test_prior_when_all_actions_at_bounds():
    est = IrlEstimator()
    for k in range(20):
        th = est.make_step((-1.0, 0.3, -1.5 + 0.02 * k, 0.3, 0.8))
    np.testing.assert_array_equal(th, [0.0, 0.0])


def test_window_forgets_old_data_and_hold_last():
    rng = np.random.default_rng(5)
    theta = np.array([0.7, -0.4])
    w = 10.0 ** theta
    est = IrlEstimator(window=20, hold_last=True)
    p1, v1, p2, v2 = -1.8, 0.35, -1.6, 0.25
    for _ in range(30):
        a = hdv_action(p2, v2, p1, v1, *w)
        est.make_step((p1, v1, p2, v2, a))
        p1 += 0.2 * v1
        p2, v2 = p2 + 0.2 * v2 + 0.02 * a, v2 + 0.2 * a
        v1 = float(np.clip(v1 + rng.normal(0, 0.01), 0, 0.5))
    assert est.informative and np.abs(est.theta - theta).max() < TOL
    assert len(est._obs) == 20
    for _ in range(25):  # uninformative data: hold_last keeps the estimate
        th = est.make_step((-1.0, 0.3, 3.0, 0.5, 0.0))
    np.testing.assert_allclose(th, theta, atol=TOL)


def test_box_lsq_matches_brute_force():
    rng = np.random.default_rng(9)
    for _ in range(10):
        x = rng.normal(size=(12, 2))
        y = rng.normal(size=12) * 3
        w = box_lsq(x, y, 0.01, 100.0)
        g = np.linspace(0.01, 5.0, 300)
        ww = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        best = np.min(np.sum((ww @ x.T - y) ** 2, axis=1))
        assert np.sum((x @ w - y) ** 2) <= best + 1e-9


def _reference_estimate(obs, lo=-2.0, hi=2.0, max_cond=1e3, tol=1e-7):
    """θ̂ of the module docstring computed independently: numpy rows, an SVD for the
    condition number and scipy's bounded least squares for every fit."""
    from scipy.optimize import lsq_linear

    from ctxcore.objectives.cav.hdv import admissible_interval
    dt, c = 0.2, 0.02
    x, y, kind = [], [], []
    for o in obs:
        pn = o.p2 + dt * o.v2 + c * o.a2
        x.append([2 * o.a2, 2 * dt * (o.v2 + dt * o.a2 - 0.5)])
        y.append(2 * c * pn / ((o.p1 + dt * o.v1) ** 2 + pn * pn + 1e-6))
        ilo, ihi = admissible_interval(o.v2, -1.0, 0.8, dt)
        kind.append(-1 if o.a2 <= ilo + tol else 1 if o.a2 >= ihi - tol else 0)
    x, y, kind = np.array(x), np.array(y), np.array(kind)
    interior = kind == 0
    if interior.sum() < 3:
        return None
    xi = x[interior]
    norms = np.linalg.norm(xi, axis=0)
    if np.any(norms < 1e-9):
        return None
    sv = np.linalg.svd(xi / norms, compute_uv=False)
    if sv[-1] <= 0 or sv[0] / sv[-1] > max_cond:
        return None
    active = interior.copy()
    bounds = (10.0 ** lo, 10.0 ** hi)
    w = lsq_linear(x[active], y[active], bounds, tol=1e-14, lsmr_tol="auto").x
    for _ in range(5):
        grad = x @ w - y
        viol = ~active & (((kind == -1) & (grad < 0)) | ((kind == 1) & (grad > 0)))
        if not viol.any():
            break
        active |= viol
        w = lsq_linear(x[active], y[active], bounds, tol=1e-14, lsmr_tol="auto").x
    return np.clip(np.log10(np.maximum(w, bounds[0])), lo, hi)


def test_estimates_match_an_independent_numpy_scipy_reference():
    """Every window of 12 closed-loop runs (random z, θ, seeds) and of noisy observations."""
    rng = np.random.default_rng(33)
    params = CavParams()
    compared = informative = 0
    for i in range(12):
        traj = simulate(params, rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2), 300 + i)
        obs = _observations(traj)
        if i % 2:  # noisy actions: the fit is no longer exact, bounds get active
            obs = [HdvObservation(o.p1, o.v1, o.p2, o.v2,
                                  float(np.clip(o.a2 + rng.normal(0, 0.05), -1.0, 0.8)))
                   for o in obs]
        est = IrlEstimator()
        for k, o in enumerate(obs):
            th = est.make_step(o)
            ref = _reference_estimate(obs[max(0, k - 19):k + 1])
            compared += 1
            if ref is None:
                assert not est.informative
                np.testing.assert_array_equal(th, [0.0, 0.0])
            else:
                informative += 1
                assert est.informative
                np.testing.assert_allclose(th, ref, atol=1e-6)
    assert compared >= 300 and informative >= 100
