"""``solution_model.pseudo_contexts``: the served policy fitted on the surrogate's own
recommendation at contexts never studied, besides the studied contexts' z*."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ctxcore import Box, StudySpec
from ctxcore.driver import Observation, StudyDriver
from ctxcore.models.surrogate import ConstraintModel, Surrogate
from ctxcore.seeding import derive, sobol
from ctxcore.study import run_study

VARS = Box.from_bounds([(-1, 2)], names=["z"])
CTX = Box.from_bounds([(0, 2)], names=["t"])
THETAS = np.linspace(0.0, 2.0, 9)[:, None]


def fitted_surrogate(f, n: int = 40, seed: int = 0) -> Surrogate:
    """A surrogate of ``f(z, θ)`` on ``n`` Sobol points of the (z, θ) box, fitted."""
    s = Surrogate(VARS, CTX)
    for u in sobol(2, n, seed):
        z, t = VARS.from_unit(u[:1]), CTX.from_unit(u[1:])
        s.add(z, t, float(f(z[0], t[0])), 0)
    s.fit(seed=0)
    return s


def test_posterior_mean_recommendation_is_the_dense_grid_argmax():
    """Brute force: μ_o on 3,001 z per context; the recommendation is its argmax (to the
    grid's spacing) and no grid point has a higher mean."""
    s = fitted_surrogate(lambda z, t: -(z - (t - 0.5)) ** 2)
    rec = s.recommend_at(THETAS, "posterior_mean", seed=1)
    assert rec.shape == (len(THETAS), 1)
    grid = np.linspace(-1, 2, 3001)[:, None]
    for theta, z in zip(THETAS, rec, strict=True):
        mu_grid, _ = s.predict(grid, theta)
        mu_rec, _ = s.predict(z[None, :], theta)
        assert mu_rec[0] >= mu_grid.max() - 1e-9
        assert abs(z[0] - grid[np.argmax(mu_grid), 0]) <= 2e-3
    # the data's optimum z* = θ − 0.5 (clipped to the box), recovered by the surrogate
    assert np.abs(rec[:, 0] - np.clip(THETAS[:, 0] - 0.5, -1, 2)).max() < 0.1


def test_best_evaluated_mean_recommendation_is_feasible_and_the_brute_force_best():
    """f = −(z − θ)², g = z with g <= 0.3: at each context the recommendation is an evaluated
    z, feasible with probability >= 0.95, and the one with the best posterior mean among those
    (brute force over every candidate); where nothing is feasible, the most probably feasible
    candidate."""
    target = fitted_surrogate(lambda z, t: -(z - t) ** 2)
    g = Surrogate(VARS, CTX)
    for x in target.X:
        g.add(VARS.from_unit(x[:1]), CTX.from_unit(x[1:]), float(VARS.from_unit(x[:1])[0]), 0)
    g.fit(seed=0)
    con = ConstraintModel(g, "<=", 0.3)
    rec = target.recommend_at(THETAS, "best_evaluated_mean", seed=0, constraints=[con],
                              delta=0.05)
    cands = np.unique(np.array(target.X)[:, :1], axis=0)
    zs = VARS.from_unit(cands)
    for theta, z in zip(THETAS, rec, strict=True):
        X = torch.tensor(np.hstack([cands, np.broadcast_to(CTX.to_unit(theta), cands.shape)]))
        prob = np.exp(con.log_probability(X))
        mu, _ = target.predict(zs, theta)
        ok = prob >= 0.95
        assert ok.any()
        assert z[0] == zs[ok][np.argmax(mu[ok]), 0]
        assert z[0] <= 0.3 + 1e-9
    # g >= 5 holds nowhere: the most probably feasible candidate, the largest z
    far = ConstraintModel(g, ">=", 5.0)
    rec = target.recommend_at(THETAS[:2], "best_evaluated_mean", seed=0, constraints=[far])
    assert np.all(rec[:, 0] == zs.max())


def test_unknown_rule_is_refused():
    s = fitted_surrogate(lambda z, t: -(z - t) ** 2, n=10)
    with pytest.raises(ValueError, match="best_observed"):
        s.recommend_at(THETAS, "best_observed", seed=0)


def small_spec(pseudo: int, **over) -> StudySpec:
    d = {"name": "t", "seed": 3,
         "objective": {"name": "synthetic.nonsmooth_reference", "simulations": 1},
         "contexts": [{"name": "w1", "low": 1, "high": 4}, {"name": "w2", "low": 1, "high": 4}],
         "variables": [{"name": "x", "low": 0, "high": 1}, {"name": "y", "low": 0, "high": 1}],
         "outer": {"iterations": 3, "initial": 2}, "inner": {"iterations": 3, "initial": 3},
         "solution_model": {"outputs": "independent", "pseudo_contexts": pseudo}}
    for k, v in over.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and k in d else v
    return StudySpec.model_validate(d)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("returns,parallel", [
    ("posterior_mean", {}), ("best_evaluated_mean", {}),
    ("posterior_mean", {"contexts": 2, "inner_batch": 2, "mode": "asynchronous"})])
def test_pseudo_contexts_change_the_policy_not_the_study(returns, parallel):
    """Bit for bit the same requests and solutions with and without pseudo contexts (the
    sequential and an asynchronous parallel study); the served policy is GP_s conditioned on
    the studied z* plus the surrogate's recommendation at the pseudo contexts, and its
    artifact still lists the studied contexts alone."""
    inner = {"returns": returns}
    plain = run_study(small_spec(0, inner=inner, parallel=parallel))
    sp = small_spec(16, inner=inner, parallel=parallel)
    res = run_study(sp)
    assert [(e.request.z, e.request.theta) for e in res.evaluations] == \
        [(e.request.z, e.request.theta) for e in plain.evaluations]
    assert [(s.theta, s.z) for s in res.solutions] == [(s.theta, s.z) for s in plain.solutions]
    art = res.policy.artifact
    assert art["pseudo_contexts"] == 16 and "pseudo_contexts" not in plain.policy.artifact
    assert "pseudo_delta" not in art  # no constraint: no feasibility level
    assert len(art["train_x"]) == len(res.solutions) + 16
    np.testing.assert_array_equal(res.policy.solutions[0], plain.policy.solutions[0])
    # the pseudo contexts' targets are the surrogate's recommendation there
    box = sp.context_box
    pseudo = box.from_unit(sp.context_distribution.from_uniform(sobol(2, 16, _pseudo_seed(sp))))
    want = res.surrogate.recommend_at(pseudo, returns, seed=_z_seed(sp, res.policy.version))
    train = np.array(art["train_x"])
    np.testing.assert_allclose(train[len(res.solutions):], box.to_unit(pseudo), atol=1e-12)
    # the fitted policy follows its targets closely where there is no conflicting data
    # (measured 0.058, 0.001, 0.0005 in a box of width 1: GP_s's learned noise smooths them)
    assert np.abs(res.policy.predict(pseudo).mean - want).max() < 0.1
    assert res.policy.to_json() != plain.policy.to_json()


def _pseudo_seed(sp: StudySpec) -> int:
    return derive(sp.seed, "pseudo")


def _z_seed(sp: StudySpec, version: int) -> int:
    return derive(sp.seed, "pseudo-z", version)


@pytest.mark.timeout(300)
def test_pseudo_context_policy_restores_exactly():
    sp = small_spec(8)
    res = run_study(sp)
    obs = [Observation(e.request, e.value) for e in res.evaluations]
    assert StudyDriver.restore(sp, obs, res.checkpoint).policy.to_json() == res.policy.to_json()
    assert StudyDriver.restore(sp, obs).policy.to_json() == res.policy.to_json()


@pytest.mark.parametrize("noise", ["learned", "known"])
def test_dense_posterior_formulas_equal_the_posterior(noise):
    """The dense mean-and-variance formulas against BoTorch's posterior (learned and known
    noise, outcome standardized), on points off the data and on the training points themselves
    (the smallest variances)."""
    from ctxcore.models.surrogate import (
        marginal_posterior,
        posterior_mean_variance,
    )

    s = Surrogate(VARS, CTX, noise=noise)
    for i, u in enumerate(sobol(2, 25, 4)):
        z, t = VARS.from_unit(u[:1]), CTX.from_unit(u[1:])
        s.add(z, t, float(np.sin(3 * z[0]) * t[0]), 0, yvar=0.01 * (1 + i % 3))
    s.fit(seed=0)
    X = torch.cat([torch.tensor(sobol(2, 300, 9), dtype=torch.float64), s.model.train_inputs[0]])
    want_mean, want_var = marginal_posterior(s.model, X)
    mean, var = posterior_mean_variance(s.model, X, chunk=64)
    np.testing.assert_allclose(mean, want_mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(var, want_var, rtol=1e-8, atol=1e-14)
    assert var.min() > 0 and var[300:].max() < var[:300].max()


@pytest.mark.parametrize(("kernel", "noise"), [("matern32", "known"), ("matern52", "learned"),
                                               ("rbf", "known")])
def test_product_posterior_at_every_pair_equals_the_posterior(kernel, noise):
    """The product-structured posterior at every (context, candidate) pair against BoTorch's
    posterior of the full rows, two variables and two contexts (each with its own
    lengthscales), warped outcome; the pairs' variances also through ``mean_variance`` of
    scattered index pairs."""
    from ctxcore.models.surrogate import ProductPosterior, marginal_posterior

    Z2 = Box.from_bounds([(-1, 2), (0, 5)], names=["a", "b"])
    T2 = Box.from_bounds([(0, 2), (-3, 3)], names=["s", "t"])
    s = Surrogate(Z2, T2, kernel=kernel, noise=noise, warp="bilog")
    for i, u in enumerate(sobol(4, 40, 5)):
        y = float(np.sin(3 * u[0]) * u[2] + np.cos(5 * u[1] * u[3]) + 3 * u[0] ** 2)
        s.add(Z2.from_unit(u[:2]), T2.from_unit(u[2:]), y, 0, yvar=0.01 * (1 + i % 3))
    s.fit(seed=0)
    cands = torch.tensor(np.vstack([sobol(2, 30, 7), np.array(s.X)[:5, :2]]), dtype=torch.float64)
    thetas = torch.tensor(np.vstack([sobol(2, 9, 8), np.array(s.X)[:2, 2:]]), dtype=torch.float64)
    m, c = len(thetas), len(cands)
    rows = torch.cat([cands.expand(m, c, 2), thetas[:, None, :].expand(m, c, 2)],
                     dim=-1).reshape(m * c, 4)
    want_mean, want_var = marginal_posterior(s.model, rows)
    post = ProductPosterior(s.model, cands, thetas)
    np.testing.assert_allclose(post.mean().ravel(), want_mean, rtol=0, atol=1e-10)
    rng = np.random.default_rng(0)
    ctx, cand = rng.integers(0, m, 50), rng.integers(0, c, 50)
    mean, var = post.mean_variance(ctx, cand)
    np.testing.assert_allclose(mean, want_mean[ctx * c + cand], rtol=0, atol=1e-10)
    np.testing.assert_allclose(var, want_var[ctx * c + cand], rtol=1e-8, atol=1e-14)
    assert np.ptp(s.params["covar_module.base_kernel.kernels.0.raw_lengthscale"]) > 0


@pytest.mark.timeout(300)
def test_pseudo_delta_sets_the_pseudo_contexts_feasibility_level():
    """``solution_model.pseudo_delta``: the pseudo contexts' z is the surrogate's feasible
    recommendation at that level (not ``inner.delta``'s), the studied contexts' z* are the
    study's own, and, a policy-only setting, it restores from a study run without it. On
    ``g = z <= 0.3`` with the optimum ``min(θ, 0.3)``, a looser level never picks a smaller
    z where θ > 0.3 (the feasible set only grows and f falls away from θ)."""
    from reliability_objectives import constrained
    from test_parallel import constrained_spec

    from ctxcore.executors import summarize_runs

    def spec(pseudo_delta):
        d = constrained_spec().model_dump(mode="json")
        d["solution_model"].update(pseudo_contexts=16, pseudo_delta=pseudo_delta)
        return StudySpec.model_validate(d)

    res = run_study(spec(None), objective=constrained)
    obs = [Observation(e.request, e.value, e.variance, summarize_runs(e.runs))
           for e in res.evaluations]
    picks = {}
    for level in (0.05, 0.45):
        driver = StudyDriver.restore(spec(level), obs, res.checkpoint)
        art = driver.policy.artifact
        assert art["solutions"] == res.policy.artifact["solutions"]
        assert art["pseudo_delta"] == level  # the artifact says how it was made
        pseudo = driver._pseudo_thetas
        want = driver.surrogate.recommend_at(
            pseudo, "best_evaluated_mean", seed=_z_seed(spec(level), driver.policy.version),
            constraints=list(driver.constraints.values()), delta=level)
        model = driver.solution_model.conditioned_on(pseudo, want)
        assert model.export(version=driver.policy.version)["weights"] == art["weights"]
        picks[level] = want[:, 0]
        if level == 0.05:  # inner.delta's own level: the policy of the study run without it
            assert art["weights"] == res.policy.artifact["weights"]
    above = pseudo[:, 0] > 0.3
    assert np.all(picks[0.45][above] >= picks[0.05][above])
    assert np.any(picks[0.45][above] > picks[0.05][above])
