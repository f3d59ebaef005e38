"""Synthetic objectives and policy_error, checked against independent brute-force references."""

from __future__ import annotations

import pickle
import time
from dataclasses import dataclass

import numpy as np
import pytest

import ctxcore.objectives as objectives
from ctxcore.errors import ObjectiveError, SpecError
from ctxcore.metrics import PolicyError, policy_error
from ctxcore.objectives.synthetic import (
    Context4,
    Discontinuous,
    Nonsmooth,
    Quadratic1D,
    Smooth,
    make_smooth,
)

NAMES = ["synthetic.smooth", "synthetic.nonsmooth", "synthetic.nonsmooth_reference",
         "synthetic.discontinuous", "synthetic.context4", "synthetic.quadratic1d"]


# -- independent references: the formulas written out again, evaluated on a grid ------------------
def ref_f(name, z, t):
    """The objective as stated in the brief, for z (..., d_z) and t (d_t,)."""
    z = np.asarray(z, float)
    if name == "synthetic.smooth":
        t1, t2 = t
        return ((z[..., 0] - (2 * t1 + 3 * t2)) ** 2 + (z[..., 1] - (4 * t1 - t2)) ** 2
                + (z[..., 2] - t1 * t2) ** 2)
    if name == "synthetic.nonsmooth":
        w1 = 1 / (1 + np.exp(-10 * (t[0] - 0.5)))
        w2 = 1 / (1 + np.exp(-10 * (t[1] + 0.5)))
        return w1 * (z**2).sum(-1) + w2 * ((z - t) ** 2).sum(-1)
    if name == "synthetic.nonsmooth_reference":  # the reference code's Example 2
        w1 = 1 / (1 + np.exp(-10 * (t[0] - 0.5)))
        w2 = 1 / (1 + np.exp(-10 * (t[1] + 0.5)))
        return (w1 * (z**2).sum(-1) + w2 * ((z - t) ** 2).sum(-1)) / (w1 + w2)
    if name == "synthetic.discontinuous":
        z1, z2 = z[..., 0], z[..., 1]
        return z1**3 + t[0] * z1**2 + z2**3 + t[1] * z2**2 + 10 * z1 * z2
    if name == "synthetic.context4":
        z1, z2 = z[..., 0], z[..., 1]
        return (z1 - (2 * t[0] + 3 * t[1])) ** 2 + (z2 - (4 * t[2] - t[3])) ** 2 + (z1 - z2) ** 2
    if name == "synthetic.quadratic1d":
        return (z[..., 0] - (0.5 + 0.3 * np.sin(3 * t[0]))) ** 2
    raise KeyError(name)


BOUNDS = {  # (variable bounds, context bounds) as in the brief
    "synthetic.smooth": ([(-20, 10), (-10, 15), (0, 15)], [(0, 10), (4, 12)]),
    "synthetic.nonsmooth": ([(-5, 10), (0, 15)], [(-5, 5), (-10, 10)]),
    "synthetic.nonsmooth_reference": ([(-5, 10), (0, 15)], [(-5, 5), (-10, 10)]),
    "synthetic.discontinuous": ([(-5, 5), (-5, 5)], [(-5, 10), (-8, 12)]),
    "synthetic.context4": ([(-5, 10), (0, 15)], [(-5, 5), (-3, 3), (-5, 5), (-3, 3)]),
    "synthetic.quadratic1d": ([(-1, 2)], [(0, 2)]),
}
GRID_N = {1: 20001, 2: 601, 3: 121}


def grid(bounds):
    axes = [np.linspace(lo, hi, GRID_N[len(bounds)]) for lo, hi in bounds]
    steps = np.array([a[1] - a[0] for a in axes])
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(bounds)), steps


@pytest.mark.parametrize("name", NAMES)
def test_boxes_and_sense(name):
    obj = objectives.get(name).objective()
    zb, tb = BOUNDS[name]
    np.testing.assert_array_equal(obj.variables.bounds.T, np.array(zb, float))
    np.testing.assert_array_equal(obj.contexts.bounds.T, np.array(tb, float))
    assert obj.variables.names == [f"z{i + 1}" for i in range(len(zb))]
    assert obj.contexts.names == [f"t{i + 1}" for i in range(len(tb))]
    assert obj.sense == "minimize"


@pytest.mark.parametrize("name", NAMES)
def test_noiseless_matches_reference(name):
    obj = objectives.get(name).objective()
    rng = np.random.default_rng(3)
    t = obj.contexts.from_unit(rng.random(obj.contexts.dim))
    z = obj.variables.from_unit(rng.random((50, obj.variables.dim)))
    np.testing.assert_allclose(obj.noiseless(z, t), ref_f(name, z, t), rtol=1e-12, atol=1e-12)
    # rows of z and theta together
    ts = obj.contexts.from_unit(rng.random((50, obj.contexts.dim)))
    vals = obj.noiseless(z, ts)
    assert vals.shape == (50,)
    np.testing.assert_allclose(vals, [ref_f(name, zi, ti) for zi, ti in zip(z, ts, strict=True)],
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_optimum_is_grid_minimum(name):
    obj = objectives.get(name).objective()
    zb, _ = BOUNDS[name]
    pts, steps = grid(zb)
    rng = np.random.default_rng(11)
    thetas = obj.contexts.from_unit(rng.random((20, obj.contexts.dim)))
    opt = obj.optimum(thetas)
    assert opt.shape == (20, len(zb))
    assert np.all(obj.variables.contains(opt))
    for t, z in zip(thetas, opt, strict=True):
        vals = ref_f(name, pts, t)
        k = int(np.argmin(vals))
        f_opt, f_grid = float(ref_f(name, z, t)), float(vals[k])
        scale = 1.0 + abs(f_grid)
        assert f_opt <= f_grid + 1e-9 * scale, (t, z, pts[k])  # never worse than the grid
        # the grid can only be off by its resolution: value and location
        grad_bound = np.abs(pts).max() * 100 + 100  # generous Lipschitz bound over the box
        assert f_grid - f_opt <= grad_bound * float(np.linalg.norm(steps)), (t, z, pts[k])
        near = np.all(np.abs(z - pts[k]) <= 2 * steps)
        tie = f_grid - f_opt <= 1e-3 * scale  # another basin as good as z (a jump point)
        assert near or tie, (t, z, pts[k], f_opt, f_grid)


@pytest.mark.parametrize("name", NAMES)
def test_worst_is_grid_maximum(name):
    """worst(θ) = max over the box, against a dense grid (which can only fall short of it)."""
    obj = objectives.get(name).objective()
    zb, _ = BOUNDS[name]
    pts, steps = grid(zb)
    rng = np.random.default_rng(5)
    thetas = obj.contexts.from_unit(rng.random((10, obj.contexts.dim)))
    worst = obj.worst(thetas)
    assert worst.shape == (10,)
    for t, w in zip(thetas, worst, strict=True):
        g = float(ref_f(name, pts, t).max())
        assert w >= g - 1e-9 * (1 + abs(g))
        assert w - g <= 1e-6 * (1 + abs(g)) + 1e-3 * float(np.linalg.norm(steps)) * (1 + abs(g))


def test_normalized_regret_against_grid():
    """0 at the optimum, 1 at the box's worst point, the grid ratio in between; 0 where flat."""
    from ctxcore.metrics import normalized_regret

    name = "synthetic.nonsmooth_reference"
    obj = objectives.get(name).objective()
    pts, _ = grid(BOUNDS[name][0])
    rng = np.random.default_rng(8)
    t = obj.contexts.from_unit(rng.random(2))
    vals = ref_f(name, pts, t)
    z = obj.variables.from_unit(rng.random(2))
    expected = (ref_f(name, z, t) - vals.min()) / (vals.max() - vals.min())
    np.testing.assert_allclose(normalized_regret(obj, z[None], t[None]), [expected], rtol=1e-4)
    np.testing.assert_allclose(normalized_regret(obj, obj.optimum(t)[None], t[None]), [0.0],
                               atol=1e-12)
    np.testing.assert_allclose(normalized_regret(obj, pts[np.argmax(vals)][None], t[None]),
                               [1.0], rtol=1e-9)
    # synthetic.nonsmooth where both weights underflow: f is flat to 1e-20, every z is optimal
    flat = Nonsmooth()
    t_flat = np.array([[-5.0, -10.0]])
    assert flat.worst(t_flat)[0] - flat.noiseless(flat.optimum(t_flat), t_flat)[0] < 1e-12
    assert normalized_regret(flat, np.array([[10.0, 15.0]]), t_flat)[0] == 0.0


def test_nonsmooth_reference_defaults():
    ref = objectives.get("synthetic.nonsmooth_reference").objective()
    assert ref.noise_sd == 0.01
    t = np.array([[-4.0, -9.0], [3.0, 2.0]])
    np.testing.assert_allclose(ref.optimum(t), Nonsmooth().optimum(t), atol=1e-12)


def test_optimum_single_context_shape():
    for name in NAMES:
        obj = objectives.get(name).objective()
        t = obj.contexts.from_unit(np.full(obj.contexts.dim, 0.3))
        single = obj.optimum(t)
        assert single.shape == (obj.variables.dim,)
        np.testing.assert_allclose(single, obj.optimum(t[None])[0])
    with pytest.raises(SpecError, match="theta"):
        Smooth().optimum([1.0, 2.0, 3.0])


def test_closed_form_optima():
    # the unconstrained optimum when it is feasible, clipping when not
    np.testing.assert_allclose(Smooth().optimum([1.0, 4.0]), [10.0, 0.0, 4.0])
    np.testing.assert_allclose(Smooth().optimum([10.0, 12.0]), [10.0, 15.0, 15.0])
    np.testing.assert_allclose(Quadratic1D().optimum(np.array([[0.0], [1.0]])),
                               [[0.5], [0.5 + 0.3 * np.sin(3.0)]])
    # context4: unconstrained solution of 2 z1 - z2 = a, 2 z2 - z1 = b
    t = np.array([1.0, 1.0, 2.0, 0.0])  # a = 5, b = 8
    np.testing.assert_allclose(Context4().optimum(t), [6.0, 7.0])
    # nonsmooth: w1 ~ 0, w2 ~ 1 -> z ~ t (clipped)
    np.testing.assert_allclose(Nonsmooth().optimum([-5.0, 10.0]), [-5.0, 10.0], atol=1e-10)
    # both weights underflow-small (w1 ~ e^-55, w2 ~ e^-95): still finite, z ~ (w2/w1) t ~ 0
    z = Nonsmooth().optimum(np.array([[-5.0, -10.0], [-4.0, 9.0]]))
    assert np.all(np.isfinite(z))
    np.testing.assert_allclose(z[0], [0.0, 0.0], atol=1e-12)


def test_discontinuous_is_fast_and_jumps():
    obj = Discontinuous()
    rng = np.random.default_rng(0)
    thetas = obj.contexts.from_unit(rng.random((200, 2)))
    t0 = time.perf_counter()
    opt = obj.optimum(thetas)
    assert time.perf_counter() - t0 < 2.0
    assert opt.shape == (200, 2)
    # along a line of contexts the minimizer jumps (that is the point of this benchmark)
    line = np.stack([np.linspace(-5, 10, 301), np.full(301, 2.0)], axis=1)
    path = obj.optimum(line)
    assert np.max(np.linalg.norm(np.diff(path, axis=0), axis=1)) > 1.0


# -- noise ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_noise_sd_and_determinism(name):
    sd = 0.5
    f = objectives.get(name, noise_sd=sd)
    obj = f.objective()
    z = obj.variables.from_unit(np.full(obj.variables.dim, 0.4))
    t = obj.contexts.from_unit(np.full(obj.contexts.dim, 0.6))
    outs = [obj(z, t, seed) for seed in range(2000)]
    noise = np.array([o["value"] - o["noiseless"] for o in outs])
    assert abs(noise.std(ddof=1) - sd) < 0.1 * sd
    assert abs(noise.mean()) < 4 * sd / np.sqrt(2000)
    assert all(o["noiseless"] == pytest.approx(float(ref_f(name, z, t)), abs=1e-12) for o in outs)
    assert obj(z, t, 7) == obj(z, t, 7) == f(z, t, 7)  # deterministic, handle and instance agree
    assert obj(z, t, 7)["value"] != obj(z, t, 8)["value"]
    assert len({round(v, 12) for v in noise}) == 2000


def test_zero_noise_and_default():
    obj = objectives.get("synthetic.smooth", noise_sd=0.0).objective()
    out = obj([0.0, 0.0, 0.0], [1.0, 5.0], seed=3)
    assert out["value"] == out["noiseless"] == pytest.approx(17**2 + 1 + 25)
    assert objectives.get("synthetic.smooth").objective().noise_sd == 0.1


# -- registry -------------------------------------------------------------------------------------
def test_registry_lookup_by_name():
    assert set(NAMES) <= set(objectives.names())
    f = objectives.get("synthetic.smooth")
    out = f([0.0, 0.0, 0.0], [1.0, 5.0], seed=0)
    assert set(out) == {"value", "noiseless"}
    assert out["noiseless"] == pytest.approx(17**2 + 1 + 25)
    g = pickle.loads(pickle.dumps(f))  # a handle crosses processes as (name, params)
    assert g(np.zeros(3), np.array([1.0, 5.0]), 0) == out
    obj = pickle.loads(pickle.dumps(f.objective()))  # and so does a built instance
    assert obj(np.zeros(3), np.array([1.0, 5.0]), 0) == out


@pytest.mark.parametrize("params, field", [({"noise_sd": -1}, "noise_sd"),
                                           ({"noise_sd": float("nan")}, "noise_sd"),
                                           ({"bogus": 1}, "bogus")])
def test_bad_params_raise_spec_error(params, field):
    with pytest.raises(SpecError, match=field):
        objectives.get("synthetic.smooth", **params)
    if field == "noise_sd":  # a factory called directly validates too
        with pytest.raises(SpecError, match=field):
            make_smooth(**params)


def test_wrong_point_shape():
    with pytest.raises(SpecError, match="z"):
        Smooth()([0.0, 0.0], [1.0, 5.0], 0)
    with pytest.raises(SpecError, match="theta"):
        Smooth()([0.0, 0.0, 0.0], [1.0], 0)


# -- policy_error ---------------------------------------------------------------------------------
@dataclass
class _Pred:
    mean: np.ndarray


class OraclePolicy:
    def __init__(self, obj, offset=0.0):
        self.obj, self.offset = obj, np.asarray(offset, float)

    def predict(self, theta):
        return _Pred(self.obj.optimum(theta) + self.offset)


@pytest.mark.parametrize("name", NAMES)
def test_policy_error_of_exact_optimum_is_zero(name):
    handle = objectives.get(name)
    for target in (handle, handle.objective()):
        res = policy_error(OraclePolicy(handle.objective()), target, n_test=50, seed=1)
        assert isinstance(res, PolicyError)
        assert res.n_test == 50
        assert res.mean_error == 0.0 and res.max_error == 0.0 and res.mean_regret == 0.0


def test_policy_error_of_shifted_policy_is_the_offset():
    obj = Smooth(noise_sd=0.0)
    offset = np.array([3.0, -2.5, 1.5])  # widths 30, 25, 15 -> (0.1, -0.1, 0.1) in box units
    res = policy_error(OraclePolicy(obj, offset), obj, n_test=100, seed=2)
    expected = float(np.sqrt(3 * 0.1**2))
    assert res.mean_error == pytest.approx(expected, rel=1e-12)
    assert res.max_error == pytest.approx(expected, rel=1e-12)
    assert res.mean_regret > 0.0

    # regret uses the clipped prediction: compare with a direct computation on the same contexts
    thetas = obj.contexts.from_unit(np.random.default_rng(2).random((100, 2)))
    z_star = obj.optimum(thetas)
    direct = np.array([float(ref_f("synthetic.smooth", obj.variables.clip(zs + offset), t)
                             - ref_f("synthetic.smooth", zs, t))
                       for zs, t in zip(z_star, thetas, strict=True)])
    assert res.mean_regret == pytest.approx(direct.mean(), rel=1e-10)


def test_policy_error_draws_its_contexts_from_the_distribution():
    """A policy exact where the first context's unit coordinate is below 0.4 and off by 0.2 box
    widths above it: its mean error is 0.2 * P(u1 > 0.4), the truncated normal's tail written
    with math.erf (not scipy's truncnorm, which ContextDistribution uses), against 0.2 * 0.6
    under the uniform default."""
    import math

    from ctxcore.space import Box, ContextDistribution

    obj = Smooth(noise_sd=0.0)
    box, w = obj.contexts, obj.variables.width

    class Split:
        def predict(self, theta):
            u1 = box.to_unit(theta)[:, 0]
            return _Pred(obj.optimum(theta) + np.outer(u1 > 0.4, [0.2 * w[0], 0.0, 0.0]))

    m, s = 0.25, 0.1  # unit coordinates of the first context; the second is wide
    dist = ContextDistribution(box, mean=box.low + np.array([m, 0.5]) * box.width,
                               std=np.array([s, 0.3]) * box.width)

    def cdf(x):
        return 0.5 * (1.0 + math.erf((x - m) / (s * math.sqrt(2.0))))

    p = (cdf(1.0) - cdf(0.4)) / (cdf(1.0) - cdf(0.0))  # 0.0668
    n = 20_000
    got = policy_error(Split(), obj, n_test=n, seed=3, distribution=dist).mean_error
    assert abs(got - 0.2 * p) < 4 * 0.2 * math.sqrt(p * (1 - p) / n)  # 4 sd of the MC mean
    uniform = policy_error(Split(), obj, n_test=n, seed=3).mean_error
    assert abs(uniform - 0.2 * 0.6) < 4 * 0.2 * math.sqrt(0.24 / n)

    other = ContextDistribution(Box.from_bounds([(0.0, 1.0), (0.0, 1.0)]))
    with pytest.raises(SpecError, match="context distribution is over the box"):
        policy_error(Split(), obj, distribution=other)


def test_policy_error_1d_mean_and_errors():
    obj = Quadratic1D()

    class Flat:  # returns (n,) rather than (n, 1)
        def predict(self, theta):
            return _Pred(obj.optimum(theta)[:, 0] + 0.3)

    res = policy_error(Flat(), obj, n_test=20)
    assert res.mean_error == pytest.approx(0.1)

    class Wrong:
        def predict(self, theta):
            return _Pred(np.zeros((len(theta), 2)))

    with pytest.raises(SpecError, match="shape"):
        policy_error(Wrong(), obj)
    with pytest.raises(SpecError, match="n_test"):
        policy_error(Flat(), obj, n_test=0)

    def plain(z, theta, seed):
        return float(np.sum(z))

    with pytest.raises(ObjectiveError, match="optimum"):
        policy_error(Flat(), plain)
    with pytest.raises(ObjectiveError, match="optimum"):
        policy_error(Flat(), objectives.get("operator:add"))  # an import-path objective


# -- synthetic.latency ----------------------------------------------------------------------------
def ref_latency(z, t):
    """The latency objective's formula written out again."""
    return (z[0] - (0.5 + 0.3 * np.sin(3 * t[0]))) ** 2 + (z[1] - t[0] * t[1] / 2) ** 2


def test_latency_values_optimum_and_determinism():
    f = objectives.get("synthetic.latency", latency=0.0, noise_sd=0.2)
    obj = f.objective()
    assert obj.latency == 0.0 and obj.noise_sd == 0.2
    rng = np.random.default_rng(0)
    for _ in range(20):
        z, t = rng.uniform(-1, 2, 2), rng.uniform(0, 2, 2)
        assert obj.noiseless(z, t) == pytest.approx(ref_latency(z, t), abs=1e-12)
        assert obj(z, t, 5) == f(z, t, 5)  # deterministic per seed
        assert obj(z, t, 5)["value"] != obj(z, t, 6)["value"]
    # the exact optimum is the minimum of a fine grid (the target lies inside the box)
    g = np.linspace(-1, 2, 601)
    zz = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    for t in ([0.3, 1.7], [2.0, 2.0], [1.1, 0.0]):
        best = zz[np.argmin(ref_latency(zz.T, t))]
        assert np.allclose(obj.optimum(t), best, atol=0.005 + 1e-9)
        assert float(obj.noiseless(obj.optimum(t), t)) == pytest.approx(0.0, abs=1e-12)
        worst = max(ref_latency(c, t) for c in ([-1, -1], [-1, 2], [2, -1], [2, 2]))
        assert float(obj.worst(t)) == pytest.approx(worst)
    assert objectives.get("synthetic.latency").objective().latency == 0.3  # the default


def test_latency_waits():
    obj = objectives.get("synthetic.latency", latency=0.05).objective()
    t0 = time.perf_counter()
    for seed in range(4):
        obj([0.0, 0.0], [1.0, 1.0], seed)
    assert time.perf_counter() - t0 >= 4 * 0.05  # a lower bound: sleep never returns early


@pytest.mark.parametrize("params, field", [({"latency": -0.1}, "latency"),
                                           ({"latency": 61}, "latency"),
                                           ({"latency": float("inf")}, "latency")])
def test_latency_bad_params(params, field):
    with pytest.raises(SpecError, match=field):
        objectives.get("synthetic.latency", **params)
    from ctxcore.objectives.synthetic import make_latency
    with pytest.raises(SpecError, match=field):
        make_latency(**params)


def test_latency_spread_draws_lognormal_waits_of_the_given_mean_per_seed():
    """``spread``: each run's wait is a lognormal draw from its seed, of mean ``latency`` and
    log-sd ``spread`` (checked on 20,000 seeds against those closed forms); the value of a
    run does not depend on it; ``spread`` 0 waits ``latency`` exactly."""
    obj = objectives.get("synthetic.latency", latency=0.3, spread=0.8).objective()
    waits = np.array([obj.wait(s) for s in range(20_000)])
    assert waits.mean() == pytest.approx(0.3, rel=0.03)  # se of the mean: 0.3·0.95/141 ≈ 0.7 %
    assert np.log(waits).std() == pytest.approx(0.8, rel=0.02)
    assert np.log(waits).mean() == pytest.approx(np.log(0.3) - 0.8 ** 2 / 2, abs=0.02)
    assert obj.wait(7) == obj.wait(7) and obj.wait(7) != obj.wait(8)
    flat = objectives.get("synthetic.latency", latency=0.0, spread=0.8).objective()
    plain = objectives.get("synthetic.latency", latency=0.0).objective()
    assert flat([0.2, 0.4], [1.0, 1.0], 3) == plain([0.2, 0.4], [1.0, 1.0], 3)
    assert objectives.get("synthetic.latency", latency=0.3).objective().wait(5) == 0.3
    with pytest.raises(SpecError, match="spread"):
        objectives.get("synthetic.latency", spread=-1.0)
