"""The policy-quality options, each against an independent reference: known-noise GP posterior
against the closed form, ``best_evaluated_mean`` on a toy whose answer is known, independent
outputs on data built with different lengthscales, ``ipv`` against a brute-force integral,
CGP-UCB's β against its formula, and the spec errors of bad combinations."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch
from service_fixtures import db_url, pg_url  # noqa: F401
from test_parallel import constrained_spec

from ctxcore import Box, Policy, StudySpec
from ctxcore.driver import Observation, StudyDriver
from ctxcore.errors import SpecError, StudyStateError
from ctxcore.executors import aggregate, summarize_runs, value_variance
from ctxcore.models.solution import SolutionModel
from ctxcore.models.surrogate import Surrogate
from ctxcore.objectives import get
from ctxcore.seeding import sobol
from ctxcore.study import run_study


def matern32(x1: np.ndarray, x2: np.ndarray, ls: np.ndarray) -> np.ndarray:
    d = np.sqrt((((x1[:, None, :] - x2[None, :, :]) / ls) ** 2).sum(-1))
    return (1 + np.sqrt(3) * d) * np.exp(-np.sqrt(3) * d)


VARS = Box.from_bounds([(-1, 2)], names=["z"])
CTX = Box.from_bounds([(0, 2)], names=["t"])


def spec(**over) -> StudySpec:
    d = {"name": "t", "objective": {"name": "synthetic.quadratic1d", "simulations": 3,
                                    "batch_size": 3},
         "contexts": [{"name": "t", "low": 0, "high": 2}],
         "variables": [{"name": "z", "low": -1, "high": 2}],
         "outer": {"iterations": 3, "initial": 2}, "inner": {"iterations": 3, "initial": 3}}
    for k, v in over.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and k in d else v
    return StudySpec.model_validate(d)


# -- known noise ----------------------------------------------------------------------------
def closed_form_posterior(s: Surrogate, yvar: np.ndarray, Xs: np.ndarray):
    """Eq. (1) with the told variances on the diagonal, from the fitted hyperparameters of a
    1-z, 1-θ surrogate: ``μ = c + K*(K + diag σ²)⁻¹(Y − c)``, ``var = s² − K*(K + diag σ²)⁻¹K*ᵀ``
    in standardized units, returned in the units of ``s.y`` at unit-cube rows ``Xs``."""
    m = s.model
    ls_z = m.covar_module.base_kernel.kernels[0].lengthscale.detach().numpy().ravel()
    ls_t = m.covar_module.base_kernel.kernels[1].lengthscale.detach().numpy().ravel()
    scale = float(m.covar_module.outputscale.detach())
    const = float(m.mean_module.constant.detach())
    X, y = np.array(s.X), np.asarray(s.y)
    y_std = y.std(ddof=1)
    Y = (y - y.mean()) / y_std

    def k(a, b):
        return scale * matern32(a[:, :1], b[:, :1], ls_z) * matern32(a[:, 1:], b[:, 1:], ls_t)

    A = k(X, X) + np.diag(np.asarray(yvar) / y_std**2)  # the told variances, standardized
    Ks = k(Xs, X)
    mu = const + Ks @ np.linalg.solve(A, Y - const)
    var = scale - np.einsum("ij,ji->i", Ks, np.linalg.solve(A, Ks.T))
    return y.mean() + y_std * mu, y_std**2 * var


def test_known_noise_posterior_equals_closed_form():
    """μ = c + K*(K + diag(σ²_i))⁻¹(Y − c), var = s² − K*(K + diag σ²)⁻¹K*ᵀ with the told
    variances (standardized) on the diagonal, not a learned noise."""
    s = Surrogate(VARS, CTX, noise="known")
    rng = np.random.default_rng(0)
    yvar = rng.uniform(0.001, 0.3, 20)
    for v in yvar:
        z, t = VARS.from_unit(rng.random(1)), CTX.from_unit(rng.random(1))
        s.add(z, t, -float((z[0] - np.sin(t[0])) ** 2) + math.sqrt(v) * rng.normal(), 0, yvar=v)
    s.fit(seed=1)
    Xs = np.random.default_rng(5).random((7, 2))
    mu, var = closed_form_posterior(s, yvar, Xs)
    mean, variance = s.predict(VARS.from_unit(Xs[:, :1]), CTX.from_unit(Xs[:, 1:]))
    np.testing.assert_allclose(mean, mu, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(variance, var, rtol=1e-6, atol=1e-12)


def test_value_variance_is_sd_squared_over_n():
    runs = [{"value": 1.0}, {"value": 4.0}, {"value": 2.5}]
    assert value_variance(summarize_runs(runs), 3) == pytest.approx(np.var([1, 4, 2.5],
                                                                          ddof=1) / 3)
    assert value_variance(summarize_runs(runs[:1]), 1) is None
    assert value_variance(None, 3) is None


def test_known_noise_study_restores_and_refuses_a_missing_variance():
    sp = spec(surrogate={"noise": "known"})
    f = get("synthetic.quadratic1d").objective()
    driver, told = StudyDriver(sp), []
    while (req := driver.ask()) is not None:
        runs = [f(np.array(req.z), np.array(req.theta), s) for s in req.seeds]
        var = value_variance(summarize_runs(runs), len(runs))
        assert var is not None and var > 0
        with pytest.raises(StudyStateError, match="variance"):
            driver.tell(req, aggregate(runs))  # known noise needs it
        driver.tell(req, aggregate(runs), var)
        told.append(driver.history[-1])
        if len(told) == 5:
            cut = driver.checkpoint()
            mid = StudyDriver.restore(sp, list(told), cut)
            assert mid.ask() == driver.ask()  # the same next point as the uninterrupted study
    replayed = StudyDriver.restore(sp, told)
    assert replayed.policy.to_json() == driver.policy.to_json()
    # run_study computes the variances from its runs the same way
    assert run_study(sp).policy.to_json() == driver.policy.to_json()


# -- refit schedule -------------------------------------------------------------------------
def test_refit_every_fits_at_its_steps_and_conditions_on_every_value_between():
    """``surrogate.refit_every: 3``: the hyperparameters change only at the first fit, at every
    third inner step and at each context's last step; after every other tell they stay as they
    were and the posterior is still the closed form over all the data told so far (eq. 1)."""
    sp = spec(surrogate={"noise": "known", "refit_every": 3},
              outer={"iterations": 3, "initial": 2}, inner={"iterations": 5, "initial": 3})
    f = get("synthetic.quadratic1d").objective()
    driver, refits, steps = StudyDriver(sp), [], []
    Xs = np.random.default_rng(2).random((5, 2))
    while (req := driver.ask()) is not None:
        runs = [f(np.array(req.z), np.array(req.theta), s) for s in req.seeds]
        before = driver.surrogate.params
        driver.tell(req, aggregate(runs), value_variance(summarize_runs(runs), len(runs)))
        steps.append((req.outer, req.inner))
        refits.append(driver.surrogate.params is not before)
        s = driver.surrogate
        if s.n < 3:  # the closed form standardizes with the sample sd
            continue
        mu, var = closed_form_posterior(s, np.array(s.yvar), Xs)
        mean, variance = s.predict(VARS.from_unit(Xs[:, :1]), CTX.from_unit(Xs[:, 1:]))
        np.testing.assert_allclose(mean, mu, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(variance, var, rtol=1e-6, atol=1e-12)
    # context 0: 3 Sobol + 5 UCB steps (inner 0..7), the others 5 UCB steps (inner 0..4)
    expected = [(0, 0), (0, 2), (0, 5), (0, 7), (1, 2), (1, 4), (2, 2), (2, 4)]
    assert [p for p, r in zip(steps, refits, strict=True) if r] == expected
    assert len(steps) == 18


def test_refit_every_study_restores_exactly_sequential_and_batched():
    """Cut between two refits, a study restored by replay or from its checkpoint asks what the
    uninterrupted one asked, with one request at a time and with batches."""
    f = get("synthetic.quadratic1d").objective()
    for over in ({}, {"parallel": {"contexts": 2, "inner_batch": 2}}):
        sp = spec(surrogate={"refit_every": 2}, outer={"iterations": 4, "initial": 2},
                  inner={"iterations": 4, "initial": 3}, **over)
        full = StudyDriver(sp)
        told: list[Observation] = []
        cut = None
        while batch := full.ask_batch():
            for req in batch:
                value = aggregate([f(np.array(req.z), np.array(req.theta), s)
                                   for s in req.seeds])
                full.tell(req, value)
                told.append(Observation(req, value))
                if len(told) == 10:
                    cut = full.checkpoint()
        assert cut is not None
        for d in (StudyDriver.restore(sp, told[:10]), StudyDriver.restore(sp, told[:10], cut)):
            rest = []
            while d.ask_batch():
                for req in d.untold:  # a cut inside a batch leaves part of it to tell
                    rest.append(req)
                    d.tell(req, next(o.value for o in told if o.request == req))
            assert rest == [o.request for o in told[10:]]
            assert d.policy.to_json() == full.policy.to_json()


# -- recommendation rules -------------------------------------------------------------------
def test_best_evaluated_mean_avoids_the_lucky_outlier():
    """Evaluations of f(z) = −(z − 0.5)² whose runs agree (variance 1e-4), and one at z = 2
    whose runs disagreed (variance 1) and whose mean came out lucky, above the true maximum:
    the best observed is that outlier; the best posterior mean among evaluated points is the
    one nearest the optimum, and it is the argmax of the closed-form posterior mean there."""
    s = Surrogate(VARS, CTX, noise="known")
    zs = np.linspace(-1, 2, 10)
    rng = np.random.default_rng(3)
    for z in zs:
        lucky = bool(np.isclose(z, 2.0))
        y = 0.5 if lucky else -(z - 0.5) ** 2 + 0.01 * rng.normal()
        s.add(np.array([z]), np.array([1.0]), y, 0, yvar=1.0 if lucky else 1e-4)
    s.fit(seed=0)
    assert s.best_observed(0)[0] == pytest.approx(2.0)
    best = s.best_evaluated_mean(0)[0]
    assert best in zs
    assert abs(best - 0.5) == pytest.approx(np.abs(zs - 0.5).min())
    # the closed-form posterior mean at the evaluated points (told variances on the diagonal)
    mu, _ = closed_form_posterior(s, np.where(np.isclose(zs, 2.0), 1.0, 1e-4), np.array(s.X))
    assert best == zs[int(np.argmax(mu))]


def test_driver_returns_best_evaluated_mean_and_runs_qlognei_and_cgp_ucb():
    for over in ({"inner": {"returns": "best_evaluated_mean"}},
                 {"inner": {"acquisition": "qlognei", "returns": "best_evaluated_mean"}},
                 {"inner": {"beta_schedule": "cgp_ucb"}},
                 {"outer": {"sampling": "ipv"}}, {"outer": {"sampling": "regret"}}):
        sp = spec(objective={"simulations": 1, "batch_size": 1}, **over)
        res = run_study(sp)
        kinds = {e.request.kind for e in res.evaluations}
        assert kinds == {"sobol", sp.inner.acquisition}
        for sol in res.solutions:
            if sp.inner.returns == "best_evaluated_mean":  # z* is one of its context's points
                evaluated = [e.request.z for e in res.evaluations if e.outer == sol.outer]
                assert sol.z in evaluated


def test_cgp_ucb_beta_matches_krause_ong():
    sp = spec(inner={"beta_schedule": "cgp_ucb", "beta_delta": 0.05})
    d = StudyDriver(sp)
    for n in (0, 7):
        d.surrogate.X = [np.zeros(2)] * n
        d.surrogate.y = [0.0] * n
        t, dim = n + 1, 2
        assert d._beta(3) == pytest.approx(2 * math.log(t ** (dim / 2 + 2) * math.pi ** 2
                                                        / (3 * 0.05)))
    assert StudyDriver(spec(inner={"beta": 4.0, "beta_decay": 0.5}))._beta(3) == 0.5


# -- solution model -------------------------------------------------------------------------
C2 = Box.from_bounds([(0, 1), (0, 1)], names=["a", "b"])
V2 = Box.from_bounds([(0, 1), (0, 1)], names=["x", "y"])


def two_scale_data(n: int = 20, seed: int = 0):
    """Output 0 varies fast along θ_a, output 1 slowly along θ_b."""
    T = np.random.default_rng(seed).random((n, 2))
    return T, np.stack([0.5 + 0.4 * np.sin(8 * T[:, 0]), 0.5 + 0.1 * T[:, 1]], 1)


def test_independent_outputs_learn_their_own_lengthscales():
    T, Z = two_scale_data()
    sm = SolutionModel(C2, V2, outputs="independent")
    for t, z in zip(T, Z, strict=True):
        sm.add(t, z)
    sm.fit(0)
    ls = sm.model.covar_module.base_kernel.lengthscale.detach().numpy().reshape(2, 2)
    assert ls[0, 0] < 0.5  # the fast output's θ_a lengthscale is short ...
    assert ls[1, 0] > 5 * ls[0, 0]  # ... the slow output's is not forced to it
    # the numpy policy equals the torch posterior, mean and (diagonal) covariance
    policy = Policy(sm.export())
    Tt = np.random.default_rng(1).random((50, 2))
    pred = policy.predict(Tt, clip=False)
    mu, cov = sm.posterior(Tt)
    np.testing.assert_allclose(pred.mean, mu, atol=1e-9)
    np.testing.assert_allclose(pred.cov, cov, atol=1e-12)
    assert np.all(pred.cov[:, 0, 1] == 0)
    # and it predicts the fast output better than the ICM model on the same data
    icm = SolutionModel(C2, V2, outputs="icm")
    for t, z in zip(T, Z, strict=True):
        icm.add(t, z)
    icm.fit(0)
    truth = np.stack([0.5 + 0.4 * np.sin(8 * Tt[:, 0]), 0.5 + 0.1 * Tt[:, 1]], 1)
    err_ind = np.abs(pred.mean - truth).mean()
    err_icm = np.abs(Policy(icm.export()).predict(Tt, clip=False).mean - truth).mean()
    assert err_ind < err_icm


def test_lmc_posterior_equals_its_closed_form_and_learns_two_lengthscales():
    """LMC: mean and covariance (torch, and the numpy policy) equal
    ``m + K*ᵀ A⁻¹ (y − m)`` and ``Σ_c B_c − K*ᵀ A⁻¹ K*`` with ``A = Σ_c K_c ⊗ B_c + I ⊗ D``,
    built here from the fitted hyperparameters; on data with one fast and one slow output a
    component takes each lengthscale, and the fast output beats the ICM's."""
    from ctxcore.models.common import DTYPE
    from ctxcore.models.solution import joint_covariance

    T, Z = two_scale_data()
    sm = SolutionModel(C2, V2, outputs="lmc")
    for t, z in zip(T, Z, strict=True):
        sm.add(t, z)
    sm.fit(0)
    m = sm.model
    with torch.no_grad():
        ls, Bc = (a.numpy() for a in m.components())
        D = m.likelihood.task_noises.numpy().ravel()
        mc = np.array([float(c.constant) for c in m.mean_module.base_means])
        y_mean = m.outcome_transform.means.numpy().ravel()
        y_std = m.outcome_transform.stdvs.numpy().ravel()
    n, Q = len(T), 2
    Ys = (Z - y_mean) / y_std  # the standardized targets (V2 is the unit box)
    A = sum(np.kron(matern32(T, T, ls[c]), Bc[c]) for c in range(Q)) + np.kron(np.eye(n),
                                                                                 np.diag(D))
    Tt = np.random.default_rng(1).random((30, 2))
    policy = Policy(sm.export())
    pred = policy.predict(Tt, clip=False)
    mu, cov = sm.posterior(Tt)
    with torch.no_grad():
        cov_t = joint_covariance(m, torch.tensor(Tt, dtype=DTYPE).unsqueeze(-2)).numpy()
    for i, x in enumerate(Tt):
        ks = sum(np.kron(matern32(x[None], T, ls[c]), Bc[c]) for c in range(Q))  # Q x NQ
        mean_std = mc + ks @ np.linalg.solve(A, (Ys - mc).reshape(-1))
        sigma = Bc.sum(0) - ks @ np.linalg.solve(A, ks.T)
        np.testing.assert_allclose(cov_t[i], sigma, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(mu[i], y_mean + mean_std * y_std, atol=1e-9)
        np.testing.assert_allclose(pred.mean[i], y_mean + mean_std * y_std, atol=1e-9)
        np.testing.assert_allclose(pred.cov[i], sigma * np.outer(y_std, y_std), atol=1e-12)
    np.testing.assert_array_equal(policy.mean(Tt, clip=False), pred.mean)
    # one component carries the fast output (θ_a short, θ_b long), the other the slow one, whose
    # lengthscales are in the other order (θ_b shorter than θ_a; output 1 is linear in θ_b, so
    # its θ_b lengthscale need not be short, only shorter): ARD orders an ICM's single shared
    # kernel cannot have at once
    fast = int(np.argmax(Bc[:, 0, 0]))
    slow = 1 - fast
    assert Bc[slow, 1, 1] > Bc[fast, 1, 1]
    assert 5 * ls[fast, 0] < ls[fast, 1]  # fast component: θ_a matters, θ_b does not
    assert ls[slow, 1] < ls[slow, 0]  # slow component: the other order
    assert ls[slow, 0] > 5 * ls[fast, 0]
    icm = SolutionModel(C2, V2, outputs="icm")
    for t, z in zip(T, Z, strict=True):
        icm.add(t, z)
    icm.fit(0)
    truth = np.stack([0.5 + 0.4 * np.sin(8 * Tt[:, 0]), 0.5 + 0.1 * Tt[:, 1]], 1)
    err_icm = np.abs(Policy(icm.export()).predict(Tt, clip=False).mean - truth).mean(0)
    assert np.abs(pred.mean - truth).mean(0)[0] < err_icm[0]


def small_reference_spec(solution_model: dict) -> StudySpec:
    """A 4 × 2 study of the reference's Example 2 with the given solution model."""
    return StudySpec.model_validate({
        "name": "t", "objective": {"name": "synthetic.nonsmooth_reference", "simulations": 1,
                                   "batch_size": 1},
        "contexts": [{"name": "t1", "low": -5, "high": 5}, {"name": "t2", "low": -10,
                                                              "high": 10}],
        "variables": [{"name": "z1", "low": -5, "high": 10}, {"name": "z2", "low": 0,
                                                               "high": 15}],
        "outer": {"iterations": 4, "initial": 2}, "inner": {"iterations": 2, "initial": 3},
        "solution_model": solution_model})


def test_lmc_study_restores_exactly():
    sp = small_reference_spec({"outputs": "lmc"})
    res = run_study(sp)
    assert json.loads(res.policy.to_json())["model"] == "lmc" and len(res.solutions) == 4
    obs = [Observation(e.request, e.value) for e in res.evaluations]
    assert StudyDriver.restore(sp, obs, res.checkpoint).policy.to_json() == res.policy.to_json()
    assert StudyDriver.restore(sp, obs).policy.to_json() == res.policy.to_json()


def test_ipv_equals_brute_force_integral():
    """ipv(θ) = −mean over the Sobol points m of Var[f(m) | data ∪ {θ}] (noise at θ), from the
    fitted hyperparameters by a refit in numpy, for one output and, summed in standardized
    units, two; for one output also BoTorch's fantasy-based integrated variance."""
    T, Z = two_scale_data(12, seed=4)
    cands = np.random.default_rng(9).random((5, 2))
    for q in (1, 2):
        variables = V2 if q == 2 else Box.from_bounds([(0, 1)], names=["x"])
        sm = SolutionModel(C2, variables, outputs="independent")
        for t, z in zip(T, Z, strict=True):
            sm.add(t, z[:q])
        sm.fit(0)
        got = sm.criterion("ipv", cands, seed=7)
        mc = sobol(2, 512, 7)
        m = sm.model
        ls = m.covar_module.base_kernel.lengthscale.detach().numpy().reshape(q, 2)
        s2 = m.covar_module.outputscale.detach().numpy().reshape(q)
        noise = m.likelihood.noise.detach().numpy().reshape(q)
        X = np.array(sm.thetas)
        total = np.zeros(len(cands))
        for j in range(q):
            def k(a, b, scale=s2[j], lengths=ls[j]):
                return scale * matern32(a, b, lengths)
            for i, c in enumerate(cands):
                Xp = np.vstack([X, c])
                A = k(Xp, Xp) + noise[j] * np.eye(len(Xp))
                Km = k(mc, Xp)
                var = s2[j] - np.einsum("ij,ji->i", Km, np.linalg.solve(A, Km.T))
                total[i] += var.mean()  # standardized units, summed over outputs
        np.testing.assert_allclose(got, -total, rtol=1e-6)
        if q == 1:  # and BoTorch's fantasy-based qNegIntegratedPosteriorVariance agrees
            from botorch.acquisition import qNegIntegratedPosteriorVariance

            from ctxcore.models.common import DTYPE, exact

            with exact():
                ref = qNegIntegratedPosteriorVariance(
                    m, mc_points=torch.tensor(mc, dtype=DTYPE))(
                    torch.tensor(cands, dtype=DTYPE).unsqueeze(-2)).detach().numpy()
            sd = float(m.outcome_transform.stdvs.reshape(-1)[0])  # BoTorch: the outputs' units
            np.testing.assert_allclose(got, ref / sd**2, rtol=1e-6)
        assert C2.contains(sm.next_context("ipv", seed=7))


def _truncnorm_cdf(x: np.ndarray, m: float, s: float) -> np.ndarray:
    """The CDF of a normal (m, s) truncated to [0, 1], from math.erf (not scipy)."""
    def phi(v: float) -> float:
        return 0.5 * (1.0 + math.erf(v / math.sqrt(2.0)))
    lo, hi = phi(-m / s), phi((1.0 - m) / s)
    return np.array([(phi((v - m) / s) - lo) / (hi - lo) for v in np.ravel(x)])


def _truncnorm_pdf(x: np.ndarray, m: float, s: float) -> np.ndarray:
    def phi(v: float) -> float:
        return 0.5 * (1.0 + math.erf(v / math.sqrt(2.0)))
    z = phi((1.0 - m) / s) - phi(-m / s)
    return np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2.0 * math.pi)) / z


def test_context_distribution_is_the_truncated_normals_inverse_cdf():
    from ctxcore.space import ContextDistribution

    box = Box.from_bounds([(-5, 5), (0, 20)], names=["a", "b"])
    dist = ContextDistribution(box, mean=[-4.0, 12.0], std=[2.0, 30.0])
    u = np.linspace(0.01, 0.99, 25)
    pts = dist.from_uniform(np.stack([u, u[::-1]], 1))  # unit cube of the box
    np.testing.assert_allclose(_truncnorm_cdf(pts[:, 0], 0.1, 0.2), u, atol=1e-9)
    np.testing.assert_allclose(_truncnorm_cdf(pts[:, 1], 0.6, 1.5), u[::-1], atol=1e-9)
    x = dist.sample(np.random.default_rng(0), 1000)
    assert box.contains(x).all() and abs(np.median(x[:, 0]) - box.low[0] - 10 * pts[12, 0]) < 0.3
    uni = ContextDistribution(box)  # uniform: the identity on the unit cube
    np.testing.assert_array_equal(uni.from_uniform(np.stack([u, u], 1)), np.stack([u, u], 1))


def test_ipv_integrates_over_a_normal_context_distribution():
    """With ``context_distribution: normal``, ipv(θ) is the variance after θ integrated against
    the truncated normal density: equal (to the Sobol integration error) to a 40 × 40
    Gauss-Legendre quadrature weighted by the density, and far from the uniform integral."""
    from ctxcore.space import ContextDistribution

    mean, std = [0.3, 0.7], [0.15, 0.25]
    T, Z = two_scale_data(12, seed=4)
    cands = np.random.default_rng(9).random((5, 2))
    sm = SolutionModel(C2, V2, outputs="independent",
                       distribution=ContextDistribution(C2, mean, std))
    for t, z in zip(T, Z, strict=True):
        sm.add(t, z)
    sm.fit(0)
    got = sm.criterion("ipv", cands, seed=7)
    x, w = np.polynomial.legendre.leggauss(40)
    x, w = (x + 1) / 2, w / 2
    nodes = np.array([(a, b) for a in x for b in x])
    weights = np.outer(w * _truncnorm_pdf(x, mean[0], std[0]),
                       w * _truncnorm_pdf(x, mean[1], std[1])).ravel()
    assert abs(weights.sum() - 1) < 1e-9
    m = sm.model
    ls = m.covar_module.base_kernel.lengthscale.detach().numpy().reshape(2, 2)
    s2 = m.covar_module.outputscale.detach().numpy().reshape(2)
    noise = m.likelihood.noise.detach().numpy().reshape(2)
    X = np.array(sm.thetas)
    total = np.zeros(len(cands))
    for j in range(2):
        for i, c in enumerate(cands):
            Xp = np.vstack([X, c])
            A = s2[j] * matern32(Xp, Xp, ls[j]) + noise[j] * np.eye(len(Xp))
            Km = s2[j] * matern32(nodes, Xp, ls[j])
            total[i] += weights @ (s2[j] - np.einsum("ij,ji->i", Km, np.linalg.solve(A, Km.T)))
    np.testing.assert_allclose(got, -total, rtol=2e-3)  # measured: 3e-4
    sm.distribution = ContextDistribution(C2)
    assert np.abs(sm.criterion("ipv", cands, seed=7) / -total - 1).max() > 0.1


def test_random_contexts_follow_the_context_distribution():
    """``random`` sampling draws from the distribution; the uniform default draws what it did
    before there was one (the box's unit-cube map of the same uniform variates)."""
    from ctxcore.seeding import derive

    base = {"name": "t", "seed": 3,
            "objective": {"name": "synthetic.quadratic1d", "simulations": 1, "batch_size": 1},
            "contexts": [{"name": "t1", "low": 0, "high": 2}],
            "variables": [{"name": "z1", "low": -1, "high": 2}],
            "outer": {"iterations": 6, "initial": 1, "sampling": "random"},
            "inner": {"iterations": 2, "initial": 2}}
    uni = run_study(StudySpec.model_validate(base))
    expect = [2 * np.random.default_rng(derive(3, "random-context", j)).random(1)[0]
              for j in range(1, 6)]
    np.testing.assert_array_equal([s.theta[0] for s in uni.solutions[1:]], expect)
    base["outer"]["context_distribution"] = {"type": "normal", "mean": [1.8], "std": [0.05]}
    narrow = run_study(StudySpec.model_validate(base))
    thetas = np.array([s.theta[0] for s in narrow.solutions[1:]])
    assert np.all((thetas > 1.6) & (thetas <= 2.0))  # 4 sd: P(outside) < 1e-4 per context
    assert narrow.solutions[0].theta == uni.solutions[0].theta  # the Sobol one: over the box


def test_ipv_and_logdet_differ_from_trace_with_independent_outputs():
    """With one data kernel, log det and trace rank contexts alike (issue #11, cause 4); with
    independent outputs they do not."""
    T, Z = two_scale_data(10, seed=2)
    sm = SolutionModel(C2, V2, outputs="independent")
    for t, z in zip(T, Z, strict=True):
        sm.add(t, z)
    sm.fit(0)
    grid = np.random.default_rng(0).random((400, 2))
    from scipy.stats import spearmanr

    rho = spearmanr(sm.criterion("logdet", grid), sm.criterion("trace", grid)).statistic
    assert rho < 0.99


# -- spec validation ------------------------------------------------------------------------
@pytest.mark.parametrize("over, field", [
    ({"outer": {"sampling": "ipv"}, "variables": [{"name": "x", "low": 0, "high": 1},
                                                  {"name": "y", "low": 0, "high": 1}]},
     "outer.sampling"),
    ({"solution_model": {"kernel": "dkl", "outputs": "independent"}},
     "solution_model.outputs"),
    ({"surrogate": {"noise": "known"}, "objective": {"simulations": 1, "batch_size": 1}},
     "surrogate.noise"),
    ({"inner": {"beta_delta": 1.5}}, "inner.beta_delta"),
    ({"inner": {"returns": "best"}}, "inner.returns"),
    ({"objective": {"outcomes": {"g": {}}, "constraints": ["collision <= 0.001"]},
      "inner": {"acquisition": "qlognei", "returns": "best_evaluated_mean"}},
     "objective: constraints.0: 'collision' is not among outcomes"),
    ({"objective": {"outcomes": {"g": {}}, "constraints": ["g <= 0.3"]}},
     "objective.constraints need inner.acquisition 'qlognei'"),
    ({"objective": {"outcomes": {"safe": {"transform": "logit", "aggregate": "rate"}},
                    "constraints": ["safe >= 0.999"], "simulations": 20},
      "inner": {"acquisition": "qlognei", "returns": "best_evaluated_mean"}},
     "constraints.0: 'safe >= 0.999' cannot hold for any evaluation"),
    ({"inner": {"delta": 1.0}}, "inner.delta"),
    ({"inner": {"delta": 0.0}}, "inner.delta"),
    ({"objective": {"outcomes": {"g": {"transform": "sqrt"}}}}, "objective.outcomes.g"),
    ({"solution_model": {"outputs": "lmc2"}}, "solution_model.outputs"),
    ({"solution_model": {"kernel": "dkl", "outputs": "lmc"}}, "solution_model.outputs 'lmc'"),
    ({"outer": {"context_distribution": {"type": "normal", "mean": [0.5, 1], "std": [1]}}},
     "outer.context_distribution.mean has 2 values"),
    ({"outer": {"context_distribution": {"type": "normal", "mean": [99], "std": [1]}}},
     "outer.context_distribution.mean of"),
    ({"outer": {"context_distribution": {"type": "normal", "mean": [0.5], "std": [0]}}},
     "outer.context_distribution"),
    ({"outer": {"context_distribution": "beta"}}, "outer.context_distribution"),
    ({"solution_model": {"outputs": "lmc", "noise": "argmax_spread"},
      "variables": [{"name": "x", "low": 0, "high": 1}, {"name": "y", "low": 0, "high": 1}]},
     "solution_model.noise"),
    ({"outer": {"sampling": "ipv"}, "solution_model": {"outputs": "lmc"},
      "variables": [{"name": "x", "low": 0, "high": 1}, {"name": "y", "low": 0, "high": 1}]},
     "outer.sampling"),
    ({"solution_model": {"noise": "argmax_spread", "kernel": "dkl"}},
     "solution_model.noise"),
    ({"solution_model": {"pseudo_contexts": 8, "noise": "argmax_spread"}},
     "solution_model.pseudo_contexts"),
    ({"solution_model": {"pseudo_contexts": 8}, "inner": {"returns": "best_observed"}},
     "solution_model.pseudo_contexts"),
    ({"solution_model": {"pseudo_contexts": -1}}, "solution_model.pseudo_contexts"),
    ({"solution_model": {"pseudo_contexts": 1001}}, "solution_model.pseudo_contexts"),
    ({"solution_model": {"pseudo_delta": 0.2}}, "solution_model.pseudo_delta"),
    ({"solution_model": {"pseudo_contexts": 8, "pseudo_delta": 0.2}},
     "solution_model.pseudo_delta"),
    ({"solution_model": {"pseudo_contexts": 8, "pseudo_delta": 1.0}},
     "solution_model.pseudo_delta"),
    ({"surrogate": {"refit_every": 0}}, "surrogate.refit_every"),
    ({"surrogate": {"refit_every": 101}}, "surrogate.refit_every"),
])
def test_bad_option_combinations_name_the_field(over, field):
    d = {"name": "t", "objective": {"name": "synthetic.quadratic1d", "simulations": 3},
         "contexts": [{"name": "t", "low": 0, "high": 2}],
         "variables": [{"name": "z", "low": -1, "high": 2}]}
    for k, v in over.items():
        d[k] = {**d[k], **v} if isinstance(v, dict) and k in d else v
    with pytest.raises(SpecError, match=re.escape(field)):
        StudySpec.parse(d)



# -- the service path, on both stores ---------------------------------------------------------
def through_service(url: str, body: dict) -> tuple[dict, list[Observation], dict, dict]:
    """Run ``body`` to completion in a real app on the store ``url`` (orchestrator thread,
    batches in process); return the served policy, what the store restores from, and the
    study."""
    from fastapi.testclient import TestClient
    from service_fixtures import wait_status

    from services.api.db import Database
    from services.api.main import create_app
    from services.api.settings import Settings
    from services.api.store import Store

    settings = Settings(database_url=url, workers=0,
                        objective_modules="tests.reliability_objectives")
    with TestClient(create_app(settings)) as c:
        r = c.post("/studies", json=body)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        study = wait_status(c, sid, timeout=240)
        assert study["status"] == "completed", study
        served = c.get(f"/studies/{sid}/policy").json()
        summary = c.get(f"/studies/{sid}/summary")
        assert summary.status_code == 200, summary.text
        study["summary_best"] = summary.json()["best"]
    db = Database(url)
    try:
        obs, checkpoint = Store(db).told_observations(sid)
    finally:
        db.dispose()
    return served, obs, checkpoint, study


@pytest.mark.timeout(300)
def test_known_noise_through_the_service_equals_in_process(db_url):  # noqa: F811
    """The orchestrator tells each evaluation's variance from its runs and stores the run
    summary it came from; restoring from SQL tells exactly the same variances, and the served
    policy equals an in-process run of the same spec."""
    from service_fixtures import TINY_SPEC

    body = {**TINY_SPEC, "surrogate": {"noise": "known"},
            "inner": {**TINY_SPEC["inner"], "returns": "best_evaluated_mean", "confirm": 1}}
    served, obs, checkpoint, study = through_service(db_url, body)
    sp = StudySpec.model_validate(body)
    expected = run_study(sp)
    progress = study["progress"]  # confirmations counted in the totals
    assert progress["evaluations"] == progress["evaluations_total"] == sp.total_evaluations
    assert [o.request.kind for o in obs].count("confirm") == sp.outer.iterations
    assert [o.variance for o in obs] == [e.variance for e in expected.evaluations]
    assert all(v is not None and v > 0 for v in (o.variance for o in obs))
    restored = StudyDriver.restore(sp, obs, checkpoint)
    for art in (served, restored.policy.artifact):
        assert art["weights"] == expected.policy.artifact["weights"]
        assert art["solutions"] == expected.policy.artifact["solutions"]


@pytest.mark.timeout(300)
def test_constrained_study_through_the_service_equals_in_process(db_url):  # noqa: F811
    """The orchestrator tells the runs' summary; the constrained study it drives, and the one
    restored from SQL, equal an in-process run, and every z* is feasible."""
    sp = constrained_spec()
    served, obs, checkpoint, study = through_service(db_url, sp.model_dump(mode="json"))
    expected = run_study(sp)
    assert served["weights"] == expected.policy.artifact["weights"]
    # "best so far" is the best feasible value (g <= 0.3), not the best value
    feasible = [e.value for e in expected.evaluations if e.runs and
                max(r["g"] for r in e.runs) <= 0.3]
    assert study["best_value"] == expected.best.value == min(feasible)
    best = study["summary_best"]  # the summary's best evaluation is that one
    assert (best["outer"], best["inner"], best["value"]) == \
        (expected.best.outer, expected.best.inner, expected.best.value)
    assert StudyDriver.restore(sp, obs, checkpoint).policy.to_json() == \
        expected.policy.to_json()
    assert all(z <= 0.3 + 1e-9 for z in np.array(served["solutions"]["variables"]).ravel())


# -- the spread of z* as the solution model's noise ------------------------------------------
def test_argmax_spread_is_small_where_z_star_is_pinned_and_large_where_flat():
    """Data of f(z, θ) = −(z − 0.5)² at θ = 0.2 and of a flat f at θ = 1.8: posterior draws
    peak at one z in the first context and anywhere in the second."""
    s = Surrogate(VARS, CTX)
    rng = np.random.default_rng(1)
    for z in np.linspace(-1, 2, 12):
        s.add(np.array([z]), np.array([0.2]), -(z - 0.5) ** 2 + 0.01 * rng.normal(), 0)
        s.add(np.array([z]), np.array([1.8]), 0.01 * rng.normal(), 1)
    s.fit(seed=0)
    pinned = s.argmax_spread(np.array([0.2]), 0, seed=3)
    flat = s.argmax_spread(np.array([1.8]), 1, seed=3)
    assert pinned.shape == (1,) and pinned[0] < 1e-3
    assert flat[0] > 0.02  # a uniform argmax on the unit interval has variance 1/12
    np.testing.assert_array_equal(s.argmax_spread(np.array([1.8]), 1, seed=3), flat)


def test_constrained_argmax_spread_is_the_spread_of_the_feasible_optimum():
    """f(z) = −(z − 0.5)² in both contexts, with a constraint modelled by its own GP. At
    θ = 0.2 only z <= 0 is feasible: the feasible optimum is pinned at the boundary z = 0. At
    θ = 1.8 the feasible set is z <= −0.5 or z >= 1.5, where f is equal: the feasible optimum
    jumps between the two, unit coordinates 1/6 and 5/6, a variance near 1/9, while the
    unconstrained argmax stays pinned at the peak."""
    from ctxcore.models.surrogate import ConstraintModel

    s, g = Surrogate(VARS, CTX), Surrogate(VARS, CTX)
    rng = np.random.default_rng(2)
    for z in np.linspace(-1, 2, 16):
        for j, theta in enumerate((0.2, 1.8)):
            s.add(np.array([z]), np.array([theta]), -(z - 0.5) ** 2 + 0.01 * rng.normal(), j)
            slack = z if j == 0 else 1.0 - abs(z - 0.5)  # feasible where <= 0
            g.add(np.array([z]), np.array([theta]), slack + 0.01 * rng.normal(), j)
    s.fit(seed=0)
    g.fit(seed=0)
    c = [ConstraintModel(g, "<=", 0.0)]
    assert s.argmax_spread(np.array([1.8]), 1, seed=3)[0] < 1e-3
    assert s.argmax_spread(np.array([0.2]), 0, seed=3, constraints=c)[0] < 1e-3
    jumping = s.argmax_spread(np.array([1.8]), 1, seed=3, constraints=c)[0]
    assert 0.07 < jumping < 0.12  # both branches drawn (1/9 if half and half)
    np.testing.assert_array_equal(
        s.argmax_spread(np.array([1.8]), 1, seed=3, constraints=c), [jumping])


def test_solution_noise_discounts_an_unidentifiable_solution():
    """GP_s with per-solution noise: a z* given a large variance barely moves the policy, and
    the numpy policy equals the torch posterior."""
    T = np.linspace(0.05, 0.95, 9)[:, None] * np.ones((1, 2))
    Z = np.stack([0.2 + 0.6 * T[:, 0], 0.5 * np.ones(9)], 1)
    zvar = np.full((9, 2), 1e-5)
    Z[4] = [0.95, 0.05]  # an arbitrary z* where the objective was flat ...
    zvar[4] = [1 / 12, 1 / 12]  # ... and its spread says so
    fits = {}
    for noise in ("learned", "argmax_spread"):
        sm = SolutionModel(C2, V2, outputs="independent", noise=noise)
        for t, z, v in zip(T, Z, zvar, strict=True):
            sm.add(t, z, v if noise == "argmax_spread" else None)
        sm.fit(0)
        policy = Policy(sm.export())
        pred = policy.predict(T[4], clip=False)
        mu, cov = sm.posterior(T[4:5])
        np.testing.assert_allclose(pred.mean, mu[0], atol=1e-9)
        np.testing.assert_allclose(pred.cov, cov[0], atol=1e-12)
        fits[noise] = pred.mean
    truth = np.array([0.2 + 0.6 * T[4, 0], 0.5])
    assert np.abs(fits["argmax_spread"] - truth).max() < 0.05
    assert np.abs(fits["learned"] - truth).max() > np.abs(fits["argmax_spread"] - truth).max()


def test_argmax_spread_study_restores_exactly():
    sp = small_reference_spec({"outputs": "independent", "noise": "argmax_spread"})
    res = run_study(sp)
    assert all(s.z_var is not None and len(s.z_var) == 2 for s in res.solutions)
    obs = [Observation(e.request, e.value) for e in res.evaluations]
    assert StudyDriver.restore(sp, obs, res.checkpoint).policy.to_json() == res.policy.to_json()
    assert StudyDriver.restore(sp, obs).policy.to_json() == res.policy.to_json()


# -- outcomes and constraints -----------------------------------------------------------------
def test_outcome_aggregates_and_their_variances():
    from ctxcore.outcomes import bound, outcome
    from ctxcore.spec import Constraint, OutcomeSpec

    summary = summarize_runs([{"value": 1.0, "safe": 1.0, "t": 2.0},
                              {"value": 2.0, "safe": 0.0, "t": 8.0},
                              {"value": 3.0, "safe": 1.0, "t": 5.0},
                              {"value": 4.0, "safe": 1.0, "t": 5.0}])
    p = (3 + 0.5) / 5  # (k + ½) / (n + 1)
    y, var = outcome(summary, "safe", OutcomeSpec(transform="logit", aggregate="rate"), 4)
    assert y == pytest.approx(math.log(p / (1 - p)))
    assert var == pytest.approx(p * (1 - p) / 4 / (p * (1 - p)) ** 2)  # delta method
    y, var = outcome(summary, "t", OutcomeSpec(transform="log"), 4)
    assert y == pytest.approx(math.log(5.0))
    assert var == pytest.approx(np.var([2, 8, 5, 5], ddof=1) / 4 / 25.0)
    assert bound(Constraint("safe", ">=", 0.999), OutcomeSpec(transform="logit")) == \
        pytest.approx(math.log(0.999 / 0.001))
    assert outcome(summary, "t", OutcomeSpec(aggregate="min"), 4) == (2.0, None)
    y, var = outcome(summary, "t", OutcomeSpec(aggregate="max", transform="log"), 4)
    assert (y, var) == (pytest.approx(math.log(8.0)), None)
    with pytest.raises(StudyStateError, match="no metric 'collision'"):
        outcome(summary, "collision", OutcomeSpec(), 4)
    # with known noise, a min/max outcome's GP learns its noise; a mean's is given
    sp = constrained_spec()
    d = sp.model_dump(mode="json")
    d["surrogate"]["noise"] = "known"
    d["objective"]["outcomes"] = {"g": {"aggregate": "min"}}
    driver = StudyDriver(StudySpec.model_validate(d))
    assert driver.surrogate.noise == "known"
    assert driver.constraints["g"].surrogate.noise == "learned"


def test_constrained_recommendation_is_feasible_with_probability_1_minus_delta():
    """f = −(z − 0.5)² and g = z with g <= 0.3: the recommendation is the best evaluated point
    whose P(g <= 0.3) >= 0.95, never one below that; with no such point, the most probably
    feasible."""
    from ctxcore.models.surrogate import ConstraintModel

    zs = np.linspace(-1, 2, 13)
    target, g = Surrogate(VARS, CTX), Surrogate(VARS, CTX)
    for z in zs:
        target.add(np.array([z]), np.array([1.0]), -(z - 0.5) ** 2, 0)
        g.add(np.array([z]), np.array([1.0]), z, 0)
    target.fit(0)
    g.fit(0)
    c = ConstraintModel(g, "<=", 0.3)
    best = target.best_evaluated_mean(0, [c], delta=0.05)[0]
    X = torch.tensor(np.array(target.X))
    prob = np.exp(c.log_probability(X))
    assert prob[list(zs).index(best)] >= 0.95
    feasible = zs[prob >= 0.95]
    assert best == feasible.max()  # f increases towards 0.5 on the feasible side
    assert best <= 0.3 + 1e-9
    # nothing feasible: g >= 5 holds nowhere; the most probably feasible point is z = 2
    far = ConstraintModel(g, ">=", 5.0)
    assert target.best_evaluated_mean(0, [far], delta=0.05)[0] == pytest.approx(2.0)


def test_tied_candidates_nearest_the_policy_or_most_feasible():
    """Two near-equal optima far apart (f peaks 1.00 at z = −0.5 and 0.98 at z = 1.5): with a
    tolerance, the candidates within it of the best posterior mean are tied, by brute force
    over the closed-form posterior mean at the evaluated points. ``nearest_policy``: the tied
    one nearest ``near``; a tolerance below the gap, or no ``near``, keeps the best.
    ``most_feasible``: the tied one of highest P(feasible), by brute force over the constraint
    GP's probabilities; an infeasible candidate is never chosen however near."""
    from ctxcore.models.surrogate import ConstraintModel

    zs = np.linspace(-1, 2, 13)
    yvar = np.full(len(zs), 1e-4)
    s, g = Surrogate(VARS, CTX, noise="known"), Surrogate(VARS, CTX)
    for z in zs:
        s.add(np.array([z]), np.array([1.0]),
              max(1.0 - 4 * (z + 0.5) ** 2, 0.98 - 4 * (z - 1.5) ** 2), 0, yvar=1e-4)
        g.add(np.array([z]), np.array([1.0]), z, 0)
    s.fit(0)
    g.fit(0)
    mu, _ = closed_form_posterior(s, yvar, np.array(s.X))

    def tied(tol: float, ok=None) -> list[int]:
        ok = np.ones(len(zs), bool) if ok is None else ok
        top = mu[ok].max()
        return [i for i in range(len(zs)) if ok[i] and mu[i] >= top - tol]

    def nearest(near: float, tol: float) -> float:
        return zs[min(tied(tol), key=lambda i: (abs(zs[i] - near), -mu[i]))]

    assert s.best_evaluated_mean(0)[0] == pytest.approx(-0.5)
    for near, tol in [(1.4, 0.1), (1.4, 0.005), (0.4, 0.1), (1.9, 0.5), (-1.0, 0.1)]:
        got = s.best_evaluated_mean(0, tolerance=tol, near=np.array([near]))[0]
        assert got == pytest.approx(nearest(near, tol)), (near, tol)
    assert s.best_evaluated_mean(0, tolerance=0.1, near=np.array([1.4]))[0] == pytest.approx(1.5)
    assert s.best_evaluated_mean(0, tolerance=0.005, near=np.array([1.4]))[0] == \
        pytest.approx(-0.5)
    assert s.best_evaluated_mean(0, tolerance=0.1, near=None)[0] == pytest.approx(-0.5)
    # g = z <= 1: the peak at 1.5 is infeasible, so the feasible best stays
    c = ConstraintModel(g, "<=", 1.0)
    assert s.best_evaluated_mean(0, [c], tolerance=0.1, near=np.array([1.4]))[0] == \
        pytest.approx(-0.5)
    # g = z <= -0.4: of the tied feasible points the most probably feasible is the one
    # farthest below −0.4, whatever its mean
    c = ConstraintModel(g, "<=", -0.4)
    X = torch.tensor(np.array(s.X))
    logp = c.log_probability(X)
    ok = logp >= np.log1p(-0.05)
    for tol in (0.0001, 0.3, 0.8):
        want = zs[min(tied(tol, ok), key=lambda i: (-logp[i], -mu[i]))]
        got = s.best_evaluated_mean(0, [c], tolerance=tol, tie_break="most_feasible")[0]
        assert got == pytest.approx(want), tol
    assert s.best_evaluated_mean(0, [c], tolerance=0.3)[0] == pytest.approx(-0.5)  # no near
    assert s.best_evaluated_mean(0, [c], tolerance=0.3, tie_break="most_feasible")[0] == \
        pytest.approx(-0.75)  # μ 0.75, within 0.3 of the best (1.0), and farther from −0.4


def test_tolerance_needs_best_evaluated_mean_and_zero_changes_nothing():
    with pytest.raises(ValueError, match="inner.tolerance .* needs inner.returns "
                                         "'best_evaluated_mean'"):
        spec(inner={"tolerance": 0.1})
    with pytest.raises(ValueError, match="'most_feasible' needs objective.constraints"):
        spec(inner={"returns": "best_evaluated_mean", "tolerance": 0.1,
                    "tie_break": "most_feasible"})
    base = spec(inner={"returns": "best_evaluated_mean"})
    off = spec(inner={"returns": "best_evaluated_mean", "tolerance": 0.0})
    on = spec(inner={"returns": "best_evaluated_mean", "tolerance": 10.0})
    f = get("synthetic.quadratic1d")
    a, b, c = run_study(base, objective=f), run_study(off, objective=f), \
        run_study(on, objective=f)
    assert [e.value for e in a.evaluations] == [e.value for e in b.evaluations]
    assert a.solutions == b.solutions
    # a tolerance above every gap: each z* after the first policy is an evaluated point of its
    # context (the one nearest the policy's z there; the first has no policy to follow)
    for sol in c.solutions:
        assert sol.z[0] in [e.request.z[0] for e in c.evaluations if e.outer == sol.outer]
    assert c.solutions[0] == a.solutions[0]
    # replayed from its values alone (every fit and recommendation again), the same solutions
    obs = [Observation(e.request, e.value, e.variance) for e in c.evaluations]
    assert StudyDriver.restore(on, obs).solutions == c.solutions


def test_most_feasible_tie_break_runs_a_constrained_study():
    from reliability_objectives import constrained

    sp = constrained_spec(tolerance=0.5, tie_break="most_feasible")
    res = run_study(sp, objective=constrained)
    for sol in res.solutions:  # an evaluated point of its context, feasible (g = z <= 0.3)
        assert sol.z[0] in [e.request.z[0] for e in res.evaluations if e.outer == sol.outer]
        assert sol.z[0] <= 0.3 + 1e-9


def test_quantile_aggregate_matches_normal_theory_and_bounds_the_tail():
    """The normal quantile ``mean + Φ⁻¹(p)·sd`` and its delta-method variance, against
    scipy's quantile and a Monte Carlo of the estimator over 20,000 evaluations of 20 runs."""
    from scipy import stats

    from ctxcore.outcomes import outcome
    from ctxcore.spec import OutcomeSpec

    rng = np.random.default_rng(5)
    spec = OutcomeSpec(aggregate="quantile", level=0.001)
    mu, sigma, n = 1.2, 0.3, 20
    c4 = math.sqrt(2 / (n - 1)) * math.gamma(n / 2) / math.gamma((n - 1) / 2)
    x = rng.normal(mu, sigma, n)
    y, var = outcome(summarize_runs([{"d": float(v)} for v in x]), "d", spec, n)
    assert y == pytest.approx(x.mean() + stats.norm.ppf(0.001) * x.std(ddof=1) / c4, rel=1e-12)
    draws = rng.normal(mu, sigma, (20000, n))
    est = draws.mean(1) + stats.norm.ppf(0.001) * draws.std(1, ddof=1) / c4
    # unbiased for the true 0.1 % quantile (the plain sample sd would be 0.012 too high)
    assert est.mean() == pytest.approx(stats.norm.ppf(0.001, mu, sigma), abs=0.004)
    assert var == pytest.approx(x.var(ddof=1) / c4 ** 2 / sigma ** 2 * est.var(), rel=0.1)
    with pytest.raises(StudyStateError, match="at least two runs"):
        outcome(summarize_runs([{"d": 1.0}]), "d", spec, 1)


@pytest.mark.parametrize("outcome_spec, simulations, match", [
    ({"aggregate": "quantile"}, 20, "needs a level"),
    ({"aggregate": "quantile", "level": 0.01, "transform": "log"}, 20, "transform 'none'"),
    ({"aggregate": "min", "level": 0.01}, 20, "only read with aggregate 'quantile'"),
    ({"aggregate": "quantile", "level": 1.5}, 20, "level"),
    ({"aggregate": "quantile", "level": 0.01}, 1, "simulations >= 2"),
])
def test_bad_quantile_outcomes_name_the_field(outcome_spec, simulations, match):
    d = constrained_spec().model_dump(mode="json")
    d["objective"].update(simulations=simulations, batch_size=1,
                          outcomes={"g": outcome_spec})
    with pytest.raises(SpecError, match=match) as err:
        StudySpec.parse(d)
    assert "objective" in str(err.value)


def test_quantile_constraint_uses_known_noise():
    d = constrained_spec().model_dump(mode="json")
    d["surrogate"]["noise"] = "known"
    d["objective"]["outcomes"] = {"g": {"aggregate": "quantile", "level": 0.05}}
    driver = StudyDriver(StudySpec.model_validate(d))
    assert driver.constraints["g"].surrogate.noise == "known"


def test_score_is_the_feasible_target_and_drives_best_so_far():
    """``score``: the value for an unconstrained study; the target's aggregate when every
    constraint holds on the evaluation's own aggregates, else None (hand-made summaries)."""
    from types import SimpleNamespace

    from ctxcore.outcomes import score

    d = constrained_spec().model_dump(mode="json")
    d["objective"].update(simulations=4, batch_size=2, target="t",
                          outcomes={"t": {"transform": "log"}, "g": {"aggregate": "max"}},
                          constraints=["g <= 0.3"])
    sp = StudySpec.model_validate(d)

    def summary(t: list[float], g: list[float]) -> dict:
        return summarize_runs([{"value": 0.0, "t": a, "g": b} for a, b in zip(t, g, strict=True)])

    fast_unsafe = summary([1.0, 1.0, 2.0, 2.0], [0.1, 0.2, 0.5, 0.1])   # t 1.5, max g 0.5
    slow_safe = summary([3.0, 3.0, 3.0, 3.0], [0.1, 0.2, 0.3, 0.0])     # t 3.0, max g 0.3
    assert score(sp, 0.0, fast_unsafe, 4) is None
    assert score(sp, 0.0, slow_safe, 4) == pytest.approx(3.0)  # untransformed mean, not log
    assert score(sp, None, slow_safe, 4) is None
    no_g = summarize_runs([{"value": 0.0, "t": 1.0}] * 4)  # the runs lack the metric
    assert score(sp, 0.0, no_g, 4) is None
    evals = [SimpleNamespace(value=0.0, s=fast_unsafe), SimpleNamespace(value=0.0, s=slow_safe)]
    assert sp.best(evals, key=lambda e: score(sp, e.value, e.s, 4)) is evals[1]
    plain = constrained_spec().model_copy(update={"objective": constrained_spec().objective
                                                  .model_copy(update={"constraints": []})})
    assert score(plain, 0.7, None, 4) == 0.7


def test_constrained_study_finds_feasible_solutions_and_restores():
    from reliability_objectives import constrained

    sp = constrained_spec()
    res = run_study(sp, objective=constrained)
    for sol in res.solutions:  # feasible, and no worse than the best feasible point evaluated
        assert sol.z[0] <= 0.3 + 1e-9
        evaluated = [e.request.z[0] for e in res.evaluations
                     if e.outer == sol.outer and e.request.z[0] <= 0.3]
        best_feasible = min(evaluated, key=lambda z: (z - sol.theta[0]) ** 2)
        assert (sol.z[0] - sol.theta[0]) ** 2 <= (best_feasible - sol.theta[0]) ** 2 + 0.05
    obs = [Observation(e.request, e.value, e.variance, summarize_runs(e.runs))
           for e in res.evaluations]
    assert StudyDriver.restore(sp, obs, res.checkpoint).ask() is None
    replayed = StudyDriver.restore(sp, obs)
    assert replayed.policy.to_json() == res.policy.to_json()
    assert StudyDriver.restore(sp, obs, res.checkpoint).policy.to_json() == res.policy.to_json()


# -- confirmations ----------------------------------------------------------------------------
def test_confirm_reevaluates_the_best_candidates_on_fresh_seeds():
    sp = spec(objective={"simulations": 2, "batch_size": 2},
              inner={"returns": "best_evaluated_mean", "confirm": 2})
    driver = StudyDriver(sp)
    f = get("synthetic.quadratic1d").objective()
    told = []
    while (req := driver.ask()) is not None:
        if req.kind == "confirm":
            prior = [o for o in driver.history if o.request.outer == req.outer
                     and o.request.kind == "confirm"]
            # the best-ranked evaluated point of this context not confirmed yet
            ranked = driver.surrogate.rank_evaluated(req.outer)
            done = [o.request.z for o in prior]
            expected = next(z for z in ranked
                            if not any(np.allclose(z, d, atol=1e-9) for d in done))
            np.testing.assert_allclose(req.z, expected, atol=1e-12)
            assert any(np.allclose(req.z, o.request.z, atol=1e-9) for o in driver.history
                       if o.request.outer == req.outer and o.request.kind != "confirm")
        runs = [f(np.array(req.z), np.array(req.theta), s) for s in req.seeds]
        driver.tell(req, aggregate(runs))
        told.append(Observation(req, aggregate(runs)))
    assert len(told) == sp.total_evaluations == 3 + 3 * (3 + 2)
    confirms = [o.request for o in told if o.request.kind == "confirm"]
    assert len(confirms) == 3 * 2
    other_seeds = {s for o in told if o.request.kind != "confirm" for s in o.request.seeds}
    all_confirm_seeds = [s for r in confirms for s in r.seeds]
    assert len(set(all_confirm_seeds)) == len(all_confirm_seeds)  # fresh each time
    assert not set(all_confirm_seeds) & other_seeds
    # the two confirmations of one context are two different points
    for j in range(3):
        a, b = [r.z for r in confirms if r.outer == j]
        assert not np.allclose(a, b)
    assert StudyDriver.restore(sp, told).policy.to_json() == driver.policy.to_json()
    assert StudyDriver.restore(sp, told, driver.checkpoint()).policy.to_json() == \
        driver.policy.to_json()


# -- value-aware context sampling ------------------------------------------------------------
def test_regret_sampling_goes_where_the_policy_loses_value():
    """f = −(z − (1.5 − θ))² for θ < 1, flat for θ > 1, densely observed; the policy says
    z = 0.5 everywhere. Its regret max_z f − f(0.5) = (1 − θ)² is largest at θ = 0 and 0 where
    f is flat, however uncertain the solution model is there: regret sampling picks θ near 0."""
    driver = StudyDriver(spec(outer={"sampling": "regret"}))
    rng = np.random.default_rng(0)
    for t in np.linspace(0, 2, 21):
        for z in np.linspace(-1, 2, 11):
            y = -(z - (1.5 - t)) ** 2 if t < 1 else 0.0
            driver.surrogate.add(np.array([z]), np.array([t]), y + 1e-3 * rng.normal(), 0)
    driver.surrogate.fit(seed=0)
    for t in (0.0, 0.5, 0.6, 1.9):
        driver.solution_model.add(np.array([t]), np.array([0.5]))
    driver.solution_model.fit(seed=0)
    driver._publish()
    theta = driver._regret_context(3)
    assert theta[0] < 0.2
    # log-det, blind to the objective, goes where the solutions are sparsest: into the flat
    # region, where no z is better than another (a solution already sits at θ = 0)
    assert driver.solution_model.next_context("logdet", seed=0)[0] > 1.0
