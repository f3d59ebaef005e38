"""GP models against the paper's equations computed by hand in numpy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ctxcore import Box, Policy
from ctxcore.errors import SpecError
from ctxcore.models.common import DTYPE, get_params
from ctxcore.models.solution import SolutionModel, joint_covariance
from ctxcore.models.surrogate import Surrogate


def matern32(x1: np.ndarray, x2: np.ndarray, ls: np.ndarray) -> np.ndarray:
    d = np.sqrt((((x1[:, None, :] - x2[None, :, :]) / ls) ** 2).sum(-1))
    return (1 + np.sqrt(3) * d) * np.exp(-np.sqrt(3) * d)


def fitted_surrogate(n: int = 25, seed: int = 0) -> Surrogate:
    variables = Box.from_bounds([(-1, 2), (0, 1)], names=["z1", "z2"])
    contexts = Box.from_bounds([(0, 2)], names=["t"])
    s = Surrogate(variables, contexts)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        z = variables.from_unit(rng.random(2))
        t = contexts.from_unit(rng.random(1))
        s.add(z, t, -float((z[0] - np.sin(2 * t[0])) ** 2 + 0.5 * z[1]) + 0.01 * rng.normal(), 0)
    s.fit(seed=1)
    return s


def test_surrogate_posterior_equals_eq1():
    """μ* = K*(K+σ²I)⁻¹Y and σ*² = K** − K*(K+σ²I)⁻¹K*ᵀ (eq. 1) from the fitted hyperparameters."""
    s = fitted_surrogate()
    m = s.model
    ls_z = m.covar_module.base_kernel.kernels[0].lengthscale.detach().numpy().ravel()
    ls_t = m.covar_module.base_kernel.kernels[1].lengthscale.detach().numpy().ravel()
    scale = float(m.covar_module.outputscale.detach())
    noise = float(m.likelihood.noise)
    const = float(m.mean_module.constant)
    X = np.array(s.X)
    y = np.asarray(s.y)
    y_mean, y_std = y.mean(), y.std(ddof=1)
    Y = (y - y_mean) / y_std

    def k(a, b):
        return scale * matern32(a[:, :2], b[:, :2], ls_z) * matern32(a[:, 2:], b[:, 2:], ls_t)

    Xs = np.random.default_rng(5).random((7, 3))
    A = k(X, X) + noise * np.eye(len(X))
    Ks = k(Xs, X)
    mu = const + Ks @ np.linalg.solve(A, Y - const)
    var = scale - np.einsum("ij,ji->i", Ks, np.linalg.solve(A, Ks.T))
    z = s.variables.from_unit(Xs[:, :2])
    t = s.contexts.from_unit(Xs[:, 2:])
    mean, variance = s.predict(z, t)
    np.testing.assert_allclose(mean, y_mean + y_std * mu, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(variance, y_std**2 * var, rtol=1e-7, atol=1e-12)


def _constrained_nei_models(n: int = 40):
    """A fitted target GP (learned noise) and a constraint GP with known noise on one box."""
    from ctxcore.models.surrogate import ConstraintModel

    target = fitted_surrogate(n=n, seed=3)
    g = Surrogate(target.variables, target.contexts, noise="known")
    rng = np.random.default_rng(4)
    for x in target.X:
        z, t = target.variables.from_unit(x[:2]), target.contexts.from_unit(x[2:])
        g.add(z, t, float(z[0] + 0.3 * t[0] + 0.05 * rng.normal()), 0, 0.05**2)
    g.fit(seed=2)
    return target, ConstraintModel(g, "<=", 0.8)


@pytest.mark.parametrize("constrained", [False, True])
def test_baseline_cached_nei_equals_botorchs(constrained, monkeypatch):
    """The qLogNEI whose baseline posterior is cached: BoTorch's joint posterior over
    [X_baseline, X] (mean and covariance), its acquisition values and gradients, and the
    argmax a study asks, all against BoTorch's own qLogNoisyExpectedImprovement."""
    from botorch.acquisition import qLogNoisyExpectedImprovement
    from botorch.acquisition.objective import GenericMCObjective
    from botorch.models import ModelListGP
    from botorch.sampling import SobolQMCNormalSampler

    import ctxcore.models.surrogate as surrogate_module
    from ctxcore.models.common import exact
    from ctxcore.models.surrogate import BaselineCachedLogNEI

    target, c = _constrained_nei_models()
    t = np.array([0.7])
    t_unit = target.contexts.to_unit(t)
    zs = np.unique(np.array(target.X)[:, :2], axis=0)
    base = torch.tensor(np.hstack([zs, np.broadcast_to(t_unit, (len(zs), 1))]), dtype=DTYPE)
    kwargs = {"X_pending": torch.tensor([[0.3, 0.6, t_unit[0]]], dtype=DTYPE)}
    model = target.model
    if constrained:
        model = ModelListGP(target.model, c.surrogate.model)
        kwargs |= {"objective": GenericMCObjective(lambda Y, X=None: Y[..., 0]),
                   "constraints": [lambda Y: c.slack(Y[..., 1])]}
    X = torch.rand(16, 1, 3, generator=torch.Generator().manual_seed(0), dtype=DTYPE)
    X[..., 2] = float(t_unit[0])
    out = []
    with exact():
        for cls in (qLogNoisyExpectedImprovement, BaselineCachedLogNEI):
            torch.manual_seed(5)  # the baseline's pruning draws from torch's generator
            acq = cls(model, X_baseline=base, prune_baseline=True,
                      sampler=SobolQMCNormalSampler(torch.Size([128]), seed=3), **kwargs)
            Xg = X.clone().requires_grad_(True)
            value = acq(Xg)
            value.sum().backward()
            out.append((acq, value.detach(), Xg.grad))
        (ref, v_ref, g_ref), (new, v_new, g_new) = out
        assert torch.equal(ref.X_baseline, new.X_baseline) and len(new.X_baseline) > 3
        assert new._parts is not None  # the cached path ran, not BoTorch's fallback
        Xq = torch.cat([X, kwargs["X_pending"].expand(16, 1, 3)], dim=-2)
        full = torch.cat([ref.X_baseline.expand(16, -1, -1), Xq], dim=-2)
        with torch.no_grad():
            want = model.posterior(full).distribution
            got = new._joint_posterior(Xq).distribution
        torch.testing.assert_close(got.mean, want.mean, rtol=1e-9, atol=1e-10)
        torch.testing.assert_close(got.covariance_matrix, want.covariance_matrix,
                                   rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(v_new, v_ref, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(g_new, g_ref, rtol=1e-6, atol=1e-8)
    cons = [c] if constrained else []
    z_new = target.nei_argmax(t, seed=7, constraints=cons)
    monkeypatch.setattr(surrogate_module, "BaselineCachedLogNEI", qLogNoisyExpectedImprovement)
    z_ref = target.nei_argmax(t, seed=7, constraints=cons)
    np.testing.assert_allclose(z_new, z_ref, atol=1e-6)


def test_surrogate_kernel_is_a_product():
    """κ((z,θ),(z',θ')) = κ_z(z,z')·κ_θ(θ,θ')·s²: pairs differing only in z, or only in θ."""
    s = fitted_surrogate()
    kern = s.model.covar_module
    a = torch.tensor([[0.2, 0.3, 0.1]], dtype=DTYPE)
    z_only = torch.tensor([[0.7, 0.9, 0.1]], dtype=DTYPE)
    t_only = torch.tensor([[0.2, 0.3, 0.8]], dtype=DTYPE)
    both = torch.tensor([[0.7, 0.9, 0.8]], dtype=DTYPE)
    with torch.no_grad():
        s2 = float(kern.outputscale)
        kz = float(kern(a, z_only).to_dense()) / s2
        kt = float(kern(a, t_only).to_dense()) / s2
        kb = float(kern(a, both).to_dense()) / s2
        ls_z = kern.base_kernel.kernels[0].lengthscale.numpy().ravel()
    assert kb == pytest.approx(kz * kt, rel=1e-12)
    assert kz == pytest.approx(matern32(a[:, :2].numpy(), z_only[:, :2].numpy(), ls_z)[0, 0],
                               rel=1e-10)
    assert 0 < kz < 1 and 0 < kt < 1


def test_surrogate_cap_fifo_and_density():
    v = Box.from_bounds([(0, 1)])
    c = Box.from_bounds([(0, 1)])
    fifo = Surrogate(v, c, max_points=10, replacement="fifo")
    for i in range(12):
        fifo.add(np.array([i / 12]), np.array([0.5]), float(i), outer=i // 4)
    assert fifo.n == 10 and fifo.y[0] == 2.0  # the two oldest went first

    dens = Surrogate(v, c, max_points=10, replacement="density")
    values = [5.0, 1.0, 3.0, 4.0, 2.0, 0.5, 6.0, 7.0, 8.0, 9.0]  # outer 0 has 6 points, 1 has 4
    outers = [0, 0, 0, 0, 0, 0, 1, 1, 1, 1]
    for val, o in zip(values, outers, strict=True):
        dens.add(np.array([val / 10]), np.array([o / 2]), val, outer=o)
    evicted = dens.add(np.array([0.3]), np.array([1.0]), 10.0, outer=2)
    assert evicted == 5 and 0.5 not in dens.y  # worst point of the densest context
    assert dens.outer.count(0) == 5 and dens.n == 10
    # The current context is spared while another exists.
    for _ in range(6):
        dens.add(np.array([0.9]), np.array([1.0]), -100.0, outer=2)
    assert dens.outer.count(2) == 7


def make_solution_model(kernel: str, q: int, n: int = 20, seed: int = 0,
                        fit: bool = True) -> SolutionModel:
    contexts = Box.from_bounds([(-2, 2), (0, 4)], names=["a", "b"])
    variables = Box.from_bounds([(-2, 2)] * q, prefix="w")
    sm = SolutionModel(contexts, variables, kernel=kernel, dkl_steps=60)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        t = contexts.from_unit(rng.random(2))
        z = np.array([np.sin(t[0]) + 0.3 * t[1] - 0.6, 0.8 * np.sin(t[0]) - 0.1 * t[1]])[:q]
        sm.add(t, np.clip(z + 0.02 * rng.normal(size=q), -2, 2))
    if fit:
        sm.fit(seed=3)
    return sm


def test_icm_covariance_equals_eq3_by_hand():
    """Σ* = B⊗K** − (B⊗K*)(B⊗K + D⊗I)⁻¹(B⊗K*)ᵀ (eq. 3, task-major order) from B and K."""
    sm = make_solution_model("matern32", 2)
    m = sm.model
    with torch.no_grad():
        B = m.covar_module.task_covar_module.covar_matrix.to_dense().numpy()
        ls = m.covar_module.data_covar_module.lengthscale.numpy().ravel()
        D = m.likelihood.task_noises.numpy().ravel()
    X = np.array(sm.thetas)
    n = len(X)
    assert np.linalg.matrix_rank(B) == 2  # full rank, learned
    Xs = np.random.default_rng(9).random((4, 2))
    with torch.no_grad():
        cov = joint_covariance(m, torch.tensor(Xs, dtype=DTYPE).unsqueeze(-2)).numpy()
    KM = np.kron(B, matern32(X, X, ls)) + np.kron(np.diag(D), np.eye(n))
    for i, x in enumerate(Xs):
        ks = np.kron(B, matern32(x[None], X, ls))  # Q x NQ
        sigma = B - ks @ np.linalg.solve(KM, ks.T)
        np.testing.assert_allclose(cov[i], sigma, rtol=1e-7, atol=1e-12)
        assert abs(sigma[0, 1]) > 1e-6  # the ICM correlation is in it


@pytest.mark.parametrize("kernel", ["matern32", "rbf", "dkl"])
@pytest.mark.parametrize("q", [1, 2])
def test_policy_numpy_equals_torch_posterior(kernel, q):
    sm = make_solution_model(kernel, q)
    policy = Policy(sm.export(version=3, study_id="abc"))
    thetas = np.random.default_rng(2).uniform([-2, 0], [2, 4], size=(25, 2))
    mean_t, cov_t = sm.posterior(thetas)
    pred = policy.predict(thetas, clip=False)
    np.testing.assert_allclose(pred.mean, mean_t, atol=1e-6)
    np.testing.assert_allclose(pred.cov, cov_t, atol=1e-6)
    np.testing.assert_allclose(pred.std, np.sqrt(np.diagonal(cov_t, axis1=1, axis2=2)), atol=1e-6)
    one = policy.predict(thetas[0], clip=False)
    assert one.mean.shape == (q,) and one.cov.shape == (q, q) and one.in_domain is True
    np.testing.assert_allclose(one.mean, mean_t[0], atol=1e-6)


@pytest.mark.parametrize("kernel,outputs", [("matern32", "icm"), ("dkl", "icm"),
                                            ("matern52", "independent"), ("rbf", "lmc")])
def test_policy_mean_is_predict_mean_bit_for_bit(kernel, outputs):
    """``Policy.mean`` (the controller's fast path) is ``predict(...).mean`` exactly, clipped or
    not, at one context and at many, including contexts outside the box (where the clip acts)."""
    contexts = Box.from_bounds([(-2, 2), (0, 4)], names=["a", "b"])
    variables = Box.from_bounds([(-2, 2)] * 2, prefix="w")
    sm = SolutionModel(contexts, variables, kernel=kernel, outputs=outputs, dkl_steps=60)
    rng = np.random.default_rng(5)
    for _ in range(15):
        t = contexts.from_unit(rng.random(2))
        sm.add(t, np.clip([2.5 * np.sin(t[0]) + 0.3 * t[1], -0.1 * t[1]], -2, 2))
    sm.fit(seed=1)
    policy = Policy(sm.export())
    thetas = rng.uniform([-4, -2], [4, 6], size=(40, 2))
    for clip in (True, False):
        full = policy.predict(thetas, clip=clip).mean
        np.testing.assert_array_equal(policy.mean(thetas, clip=clip), full)
        for t in thetas:  # one context (BLAS rounds a row apart from a batch: compare like)
            np.testing.assert_array_equal(policy.mean(t, clip=clip),
                                          policy.predict(t, clip=clip).mean)
    raw = policy.mean(thetas, clip=False)
    assert np.any(np.abs(raw) > 2)  # the clip is exercised
    assert policy.mean(thetas[0]).shape == (2,)
    with pytest.raises(SpecError, match="2 values"):
        policy.mean([1.0])
    with pytest.raises(SpecError, match="finite"):
        policy.mean([np.inf, 1.0])


def test_policy_json_round_trip_and_domain():
    sm = make_solution_model("matern32", 2)
    policy = Policy(sm.export(version=7, study_id="s1"))
    text = policy.to_json()
    back = Policy.from_json(text)
    assert json.loads(text)["format"] == "ctx-policy/1" and back.version == 7
    assert back.study_id == "s1"
    thetas = np.array([[0.3, 1.0], [5.0, 1.0], [-2.0, 4.0]])
    a, b = policy.predict(thetas), back.predict(thetas)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    assert b.in_domain.tolist() == [True, False, True]
    assert np.all(b.mean >= -2) and np.all(b.mean <= 2)  # clipped into the variable box
    ctx, sol = back.solutions
    assert ctx.shape == (20, 2) and sol.shape == (20, 2)


def test_policy_rejects_bad_contexts():
    from ctxcore.errors import SpecError

    policy = Policy(make_solution_model("matern32", 1).export())
    with pytest.raises(SpecError, match="2 values"):
        policy.predict([1.0, 2.0, 3.0])
    with pytest.raises(SpecError, match="finite"):
        policy.predict([np.nan, 1.0])
    with pytest.raises(SpecError, match="not a ctx policy"):
        Policy.from_json('{"format": "other"}')


def test_dkl_fit_is_seeded_and_warm_started():
    a = make_solution_model("dkl", 2, seed=4)
    b = make_solution_model("dkl", 2, seed=4)
    pa, pb = get_params(a.model), get_params(b.model)
    assert pa.keys() == pb.keys()
    for key in pa:
        np.testing.assert_array_equal(np.asarray(pa[key]), np.asarray(pb[key]))
    assert any("feature_extractor" in k for k in pa)
    # The network has 3 hidden layers of 64 units.
    widths = [np.asarray(v).shape for k, v in pa.items() if k.endswith("weight")]
    assert widths == [(64, 2), (64, 64), (64, 64), (2, 64)]

    # the warm start: a refit begins from the previous fit's parameters, exactly
    starts: list[dict] = []
    train = a._train

    def spy(model, seed):
        starts.append(get_params(model))
        train(model, seed)

    a._train = spy
    fresh = make_solution_model("dkl", 2, seed=4, fit=False)
    fresh._train = spy
    fresh.fit(seed=3)  # cold: from the seeded initialization
    cold_start, cold_end = starts[-1], fresh.params
    a.fit(seed=3)  # warm, on unchanged data
    warm_start, warm_end = starts[-1], a.params
    assert warm_start.keys() == pa.keys()
    for key in pa:
        np.testing.assert_array_equal(np.asarray(warm_start[key]), np.asarray(pa[key]))
    # the cold fit is the first fit again (same data, same seed); its start is not the
    # previous parameters
    for key in pa:
        np.testing.assert_array_equal(np.asarray(cold_end[key]), np.asarray(pa[key]))

    assert any(not np.array_equal(np.asarray(cold_start[k]), np.asarray(pa[k])) for k in pa)
    # and it goes on from there: 60 more Adam steps on the same likelihood change the params
    assert any(not np.array_equal(np.asarray(warm_end[k]), np.asarray(pa[k])) for k in pa)


def _mll_pair(model):
    """(value, gradients) of GPyTorch's exact MLL and of ours on one model in train mode."""
    import gpytorch
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from ctxcore.models.common import CholeskyMarginalLogLikelihood, exact

    out = []
    with exact(), gpytorch.settings.debug(False):
        model.train()
        for cls in (ExactMarginalLogLikelihood, CholeskyMarginalLogLikelihood):
            mll = cls(model.likelihood, model)
            model.zero_grad()
            X = model.train_inputs[0]
            value = mll(model(X), model.train_targets, X).sum()
            value.backward()
            out.append((value.item(), {k: p.grad.clone() for k, p in model.named_parameters()}))
    model.eval()
    return out


@pytest.mark.parametrize("case", ["learned", "known", "batched"])
def test_cholesky_mll_equals_gpytorch_and_closed_form(case):
    """Our likelihood's value is eq. (2) computed in numpy plus the priors, and its gradients
    are GPyTorch's autograd ones, for learned and known noise and for a batch of outputs."""
    from botorch.models import SingleTaskGP

    from ctxcore.models.common import float64

    rng = np.random.default_rng(3)
    n = 40
    X = torch.tensor(rng.random((n, 3)), dtype=DTYPE)
    f = torch.sin(4 * X[:, :1]) + X[:, 1:2] ** 2
    Y = f if case != "batched" else torch.cat([f, torch.cos(3 * X[:, 2:3])], -1)
    Y = Y + 0.05 * torch.tensor(rng.standard_normal(Y.shape), dtype=DTYPE)
    Yvar = torch.full_like(Y, 0.01) if case == "known" else None
    with float64():
        model = SingleTaskGP(X, Y, train_Yvar=Yvar)
    theirs, ours = _mll_pair(model)
    assert ours[0] == pytest.approx(theirs[0], rel=1e-12)
    for k in theirs[1]:
        np.testing.assert_allclose(ours[1][k].numpy(), theirs[1][k].numpy(),
                                   rtol=1e-9, atol=1e-12, err_msg=k)

    # the Gaussian term by hand: log N(y; m, K + σ²I) per output, mean over the n points
    with torch.no_grad(), float64():
        model.train()
        Xt = model.train_inputs[0]
        dist = model.likelihood(model(Xt), Xt)
        K = dist.covariance_matrix.numpy().reshape(-1, n, n)
        r = (model.train_targets - dist.mean).numpy().reshape(-1, n)
        model.eval()
    gauss = 0.0
    for Kb, rb in zip(K, r, strict=True):
        sign, logdet = np.linalg.slogdet(Kb)
        assert sign > 0
        gauss += -0.5 * rb @ np.linalg.solve(Kb, rb) - 0.5 * logdet - 0.5 * n * np.log(2 * np.pi)
    priors = sum(float(prior.log_prob(closure(module)).sum())
                 for _, module, prior, closure, _ in model.named_priors())
    # the priors are summed over the batch, as the outputs' likelihoods are
    assert ours[0] == pytest.approx((gauss + priors) / n, rel=1e-10)


def _numpy_kernel(kind: str, x: np.ndarray, ls: np.ndarray) -> np.ndarray:
    """The stationary kernels in their textbook form (Rasmussen & Williams eq. 4.9, 4.17)."""
    r = np.sqrt((((x[:, None, :] - x[None, :, :]) / ls) ** 2).sum(-1))
    if kind == "rbf":
        return np.exp(-0.5 * r**2)
    if kind == "matern32":
        return matern32(x, x, ls)
    return (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r)


@pytest.mark.parametrize("kind", ["matern32", "matern52", "rbf"])
@pytest.mark.parametrize("shape", ["product", "scaled", "bare"])
def test_train_covariance_equals_the_kernel_and_gpytorchs_gradients(kind, shape):
    """The fit's kernel matrix: the textbook kernel by hand, and GPyTorch's autograd gradients
    of a random functional of it, for the surrogate's product ``s² κ_z κ_θ``, a scaled kernel
    (the solution model's) and a bare one (BoTorch's default). Lengthscales span the floor 0.025
    (entries underflow to 0 there) to 2."""
    import gpytorch

    from ctxcore.models.common import exact
    from ctxcore.models.kernels import TrainCovariance, base_kernel, product_kernel, scaled

    rng = np.random.default_rng(5)
    n, d = 45, 4
    x = rng.random((n, d))
    x[7] = x[3]  # a repeated input: r = 0 off the diagonal
    kernel = {"product": lambda: product_kernel(kind, 2, 2),
              "scaled": lambda: scaled(base_kernel(kind, None, d)),
              "bare": lambda: base_kernel(kind, None, d)}[shape]().to(DTYPE)
    parts = (list(kernel.base_kernel.kernels) if shape == "product"
             else [kernel.base_kernel] if shape == "scaled" else [kernel])
    ls_all = np.array([0.025, 0.3, 2.0, 0.7])
    with torch.no_grad():
        for i, part in enumerate(parts):
            part.lengthscale = torch.tensor(ls_all[2 * i: 2 * i + 2] if shape == "product"
                                            else ls_all).reshape(1, -1)
        if shape != "bare":
            kernel.outputscale = torch.tensor(1.7, dtype=DTYPE)
    X = torch.tensor(x, dtype=DTYPE)
    G = torch.tensor(rng.standard_normal((n, n)), dtype=DTYPE)
    out = []
    with exact(), gpytorch.settings.debug(False):
        for ours in (False, True):
            kernel.zero_grad()
            lazy = kernel(X)
            K = TrainCovariance()(lazy) if ours else lazy.to_dense()
            assert K is not None
            (K * G).sum().backward()
            out.append((K.detach().numpy(), {k: p.grad.clone().numpy()
                                              for k, p in kernel.named_parameters()}))
    (K_theirs, g_theirs), (K_ours, g_ours) = out
    if shape == "product":
        by_hand = _numpy_kernel(kind, x[:, :2], ls_all[:2]) * _numpy_kernel(kind, x[:, 2:],
                                                                             ls_all[2:])
    else:
        by_hand = _numpy_kernel(kind, x, ls_all)
    by_hand *= 1.0 if shape == "bare" else 1.7
    np.testing.assert_allclose(K_ours, by_hand, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(K_ours, K_theirs, rtol=1e-12, atol=1e-14)
    assert g_ours.keys() == g_theirs.keys()
    for k in g_theirs:
        np.testing.assert_allclose(g_ours[k], g_theirs[k], rtol=1e-9, atol=1e-12, err_msg=k)


def test_train_covariance_leaves_other_kernels_to_gpytorch_and_follows_new_inputs():
    """Kernels it does not model are left to GPyTorch (``None``); a new X is not served the
    cached squared differences of the previous one."""
    import gpytorch

    from ctxcore.models.common import exact
    from ctxcore.models.kernels import DeepKernel, TrainCovariance, base_kernel, scaled

    X = torch.tensor(np.random.default_rng(0).random((12, 3)), dtype=DTYPE)
    tc = TrainCovariance()
    with exact(), gpytorch.settings.debug(False):
        per_output = torch.Size([2])  # one GP per output
        assert tc(scaled(base_kernel("matern32", None, 3, batch_shape=per_output),
                         batch_shape=per_output)(X)) is None
        assert tc(DeepKernel(3)(X)) is None
        assert tc(gpytorch.kernels.PeriodicKernel()(X)) is None
        assert tc(gpytorch.kernels.MaternKernel(nu=0.5, ard_num_dims=3)(X)) is None
        assert tc(gpytorch.kernels.RBFKernel()(X)) is None  # one lengthscale for 3 dims
        assert tc(base_kernel("rbf", None, 3)(X, X[:5])) is None  # not the training matrix
        k = base_kernel("matern32", None, 3)
        first = tc(k(X))
        X2 = X.clone()
        X2[4, 1] += 0.3
        np.testing.assert_allclose(tc(k(X2)).detach().numpy(), k(X2).to_dense().detach().numpy(),
                                   rtol=1e-12)
        np.testing.assert_allclose(first.detach().numpy(), k(X).to_dense().detach().numpy(),
                                   rtol=1e-12)


def test_surrogate_fit_differentiates_only_the_closed_forms():
    """The surrogate's likelihood graph holds our two closed-form backward nodes and no
    autograd through a factorization or GPyTorch's distance computation (a plain tensor handed
    to a ``MultivariateNormal`` would be factorized with autograd, silently doubling the cost)."""
    import gpytorch

    from ctxcore.models.common import CholeskyMarginalLogLikelihood, exact

    s = fitted_surrogate(n=30, seed=1)
    model = s._build()
    with exact(), gpytorch.settings.debug(False):
        model.train()
        X = model.train_inputs[0]
        value = CholeskyMarginalLogLikelihood(model.likelihood, model)(
            model(X), model.train_targets, X)
        names, stack, seen = set(), [value.grad_fn], set()
        while stack:
            node = stack.pop()
            if node is None or node in seen:
                continue
            seen.add(node)
            names.add(type(node).__name__)
            stack.extend(n for n, _ in node.next_functions)
        model.eval()
    assert {"_GaussianLogDensityBackward", "_ProductCovarianceBackward"} <= names
    assert not [n for n in names if "Cholesky" in n or "Sqrt" in n or "Cdist" in n
                or n.startswith("Mm") or "TriangularSolve" in n], sorted(names)


def test_fit_with_our_likelihood_reaches_gpytorchs_optimum():
    """Same data, same start: L-BFGS-B on our likelihood ends where it ends on GPyTorch's.

    The data have structure in every input, so the optimum is a point: on a ridge (a linear
    input whose lengthscale runs off) L-BFGS-B stops anywhere along it, and the last bits of
    the gradient decide where."""
    import warnings

    from botorch.fit import fit_gpytorch_mll
    from gpytorch.mlls import ExactMarginalLogLikelihood

    from ctxcore.models.common import exact, fit_exact, set_params

    variables = Box.from_bounds([(-1, 2), (0, 1)], names=["z1", "z2"])
    contexts = Box.from_bounds([(0, 2)], names=["t"])
    s = Surrogate(variables, contexts)
    rng = np.random.default_rng(0)
    for _ in range(60):
        z, t = variables.from_unit(rng.random(2)), contexts.from_unit(rng.random(1))
        s.add(z, t, float(np.sin(3 * z[0]) * np.cos(4 * z[1]) + np.sin(2 * t[0])
                          + 0.05 * rng.normal()), 0)
    ours = s._build(init_seed=0)
    theirs = s._build(init_seed=0)
    start = get_params(ours)
    set_params(theirs, start)
    fit_exact(ours, seed=0)
    with exact(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fit_gpytorch_mll(ExactMarginalLogLikelihood(theirs.likelihood, theirs),
                         optimizer_kwargs={"options": {"maxiter": 200}})
    a, b = get_params(ours), get_params(theirs)
    assert any(not np.allclose(a[k], start[k], rtol=1e-2) for k in a)  # it did move
    # equal up to L-BFGS-B's stopping tolerance (measured: 6e-4 relative at most), and so are
    # the likelihoods reached (5e-8)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=5e-3, atol=1e-6, err_msg=k)
    assert _mll_pair(ours)[0][0] == pytest.approx(_mll_pair(theirs)[0][0], rel=1e-6)


def test_exact_silences_only_the_first_cholesky_jitter():
    """Inside ``exact()`` the 1e-8 jitter linear_operator adds to a matrix that is p.s.d. only
    to rounding (qLogNEI's baseline posterior) is silent; the larger jitter a matrix with an
    eigenvalue of -5e-8 needs still warns, and both factorizations are the jittered ones."""
    import warnings

    from linear_operator.utils.cholesky import psd_safe_cholesky
    from linear_operator.utils.warnings import NumericalWarning

    from ctxcore.models.common import exact

    v = torch.tensor([[1.0], [2.0], [3.0]], dtype=DTYPE)
    rank_one = v @ v.T  # eigenvalues 14, 0, 0
    basis, _ = torch.linalg.qr(torch.cat([v, torch.eye(3, dtype=DTYPE)[:, :2]], dim=1))
    negative = rank_one - 5e-8 * basis[:, 1:] @ basis[:, 1:].T  # eigenvalues 14, -5e-8, -5e-8
    for matrix, added, expect in ((rank_one, 1e-8, []), (negative, 1e-7, ["1.0e-07"])):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with exact():
                L = psd_safe_cholesky(matrix)
        shown = [str(w.message) for w in caught if issubclass(w.category, NumericalWarning)]
        assert [s.split("jitter of ")[1].split(" ")[0] for s in shown] == expect
        torch.testing.assert_close(L @ L.T, matrix + added * torch.eye(3, dtype=DTYPE),
                                   atol=1e-12, rtol=0)
