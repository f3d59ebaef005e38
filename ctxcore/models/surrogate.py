"""The surrogate ``GP_o(z, θ)`` of the performance metric, shared across contexts (paper §III-B).

A BoTorch ``SingleTaskGP`` on inputs ``[z, θ]`` normalized to the unit cube, with the product
kernel ``s² κ_z(z, z') κ_θ(θ, θ')`` (paper eq. 4), learned Gaussian noise and standardized
outcomes. Internally it models ``y = sign · J`` so that every acquisition *maximizes*.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from botorch.acquisition import (
    PosteriorMean,
    UpperConfidenceBound,
    qLogNoisyExpectedImprovement,
)
from botorch.acquisition.objective import GenericMCObjective
from botorch.exceptions.warnings import OptimizationWarning
from botorch.generation.gen import gen_candidates_scipy
from botorch.models import ModelListGP, SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from botorch.optim import optimize_acqf
from botorch.posteriors import GPyTorchPosterior
from botorch.sampling import SobolQMCNormalSampler
from gpytorch.distributions import MultitaskMultivariateNormal, MultivariateNormal
from linear_operator.operators import DenseLinearOperator
from linear_operator.utils.cholesky import psd_safe_cholesky

from ctxcore.errors import NotFittedError
from ctxcore.models.common import (
    DTYPE,
    HyperparameterBacked,
    Params,
    exact,
    float64,
    set_params,
)
from ctxcore.models.kernels import product_kernel
from ctxcore.seeding import sobol, torch_seed
from ctxcore.space import Box


def warp_values(warp: str, y: np.ndarray) -> np.ndarray:
    """The GP's targets: ``y`` itself, or ``bilog(y) = sign(y)·log(1 + |y|)``.

    ``bilog`` is monotone, so every argmax is unchanged, and it tames metrics spanning orders of
    magnitude (a collision penalty of 1e4 beside travel times of 10 s) that a stationary GP
    models badly.
    """
    if warp == "bilog":
        return np.sign(y) * np.log1p(np.abs(y))
    return y


def warp_variances(warp: str, y: np.ndarray, var: np.ndarray) -> np.ndarray:
    """Noise variances of the warped targets, to first order: ``g'(y)² var`` (delta method);
    ``bilog'(y) = 1 / (1 + |y|)``."""
    if warp == "bilog":
        return var / (1.0 + np.abs(y)) ** 2
    return var


class BaselineCachedLogNEI(qLogNoisyExpectedImprovement):
    """BoTorch's ``qLogNoisyExpectedImprovement`` with the joint posterior over
    ``[X_baseline, X]`` computed from the baseline's part cached once per acquisition.

    BoTorch asks the model for the posterior over the baseline and the candidates together
    at every evaluation (its own TODO, GPyTorch issue 567), and GPyTorch then evaluates the
    kernel between all ``n_b + q`` points and the ``n`` training points and solves with the
    training covariance for all of them. With the cached root only the candidates' rows of
    that posterior are used (``botorch.utils.low_rank.sample_cached_cholesky``), so all but
    ``q`` rows are recomputed for nothing: on the constrained CAV study (two GPs, ``n`` = 247,
    a pruned baseline of 102) one argmax took 6.2 s, 57 % of it scoring the 256 raw samples.
    Here the baseline's kernel rows, their solve with the Cholesky factor of the training
    covariance and their posterior block are computed at construction, and each evaluation
    computes only the candidates' ``q`` rows: the same formulas (``μ = m + k(X, T) α``,
    ``Σ = k − (L⁻¹k)ᵀ(L⁻¹k)`` with GPyTorch's ``α`` and training covariance, the outcome
    transform and the model list's assembly BoTorch's own), equal to BoTorch's posterior up to
    rounding (``tests/test_models.py``). Written by hand because neither library offers it.
    """

    def __init__(self, model: Any, X_baseline: torch.Tensor, **kwargs: Any) -> None:
        super().__init__(model, X_baseline=X_baseline, **kwargs)
        self._parts = None
        models = list(model.models) if isinstance(model, ModelListGP) else [model]
        if (self.posterior_transform is not None or not self._cache_root
                or not all(isinstance(m, SingleTaskGP) and m.num_outputs == 1
                           and getattr(m, "input_transform", None) is None for m in models)):
            return  # BoTorch's own path
        B = self.X_baseline
        parts = []
        with torch.no_grad():
            for m in models:
                m.posterior(B[:1])  # GPyTorch's prediction caches, as BoTorch's first call
                ps = m.prediction_strategy
                T = m.train_inputs[0]
                L = psd_safe_cholesky(ps.lik_train_train_covar.to_dense())
                kBT = m.covar_module(B, T).to_dense()
                A_B = torch.linalg.solve_triangular(L, kBT.transpose(-1, -2), upper=False)
                mean_B = m.mean_module(B) + kBT @ ps.mean_cache
                cov_B = m.covar_module(B, B).to_dense() - A_B.transpose(-1, -2) @ A_B
                parts.append((m, T, L, ps.mean_cache.detach(), A_B, mean_B, cov_B))
        self._parts = parts

    def _joint_posterior(self, X: torch.Tensor) -> GPyTorchPosterior:
        """The posterior over ``[X_baseline, X]`` (``batch x q x d`` candidates)."""
        B = self.X_baseline
        batch = X.shape[:-2]
        mvns = []
        for m, T, L, alpha, A_B, mean_B, cov_B in self._parts:
            kXT = m.covar_module(X, T).to_dense()  # batch x q x n
            A_X = torch.linalg.solve_triangular(L, kXT.transpose(-1, -2), upper=False)
            mean_X = m.mean_module(X) + (kXT @ alpha.unsqueeze(-1)).squeeze(-1)
            cov_XB = m.covar_module(X, B).to_dense() - A_X.transpose(-1, -2) @ A_B
            cov_XX = m.covar_module(X, X).to_dense() - A_X.transpose(-1, -2) @ A_X
            top = torch.cat([cov_B.expand(*batch, *cov_B.shape), cov_XB.transpose(-1, -2)], -1)
            cov = torch.cat([top, torch.cat([cov_XB, cov_XX], -1)], -2)
            mean = torch.cat([mean_B.expand(*batch, mean_B.shape[-1]), mean_X], -1)
            # an operator, as GPyTorch's posterior is: a dense tensor would be factorized
            post = GPyTorchPosterior(MultivariateNormal(mean, DenseLinearOperator(cov)))
            mvns.append(m.outcome_transform.untransform_posterior(post).distribution)
        if len(mvns) == 1:
            return GPyTorchPosterior(mvns[0])
        return GPyTorchPosterior(MultitaskMultivariateNormal.from_independent_mvns(mvns=mvns))

    def _get_samples_and_objectives(self, X: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self._parts is None:
            return super()._get_samples_and_objectives(X)
        # BoTorch's cached-root branch, with the posterior from _joint_posterior
        posterior = self._joint_posterior(X)
        q = X.shape[-2]
        n_w = posterior._extended_shape()[-2] // (self.X_baseline.shape[-2] + q)
        q_in = q * n_w
        self._set_sampler(q_in=q_in, posterior=posterior)
        samples = self._get_f_X_samples(posterior=posterior, q_in=q_in)
        return samples, self.objective(samples, X=X)


#: Known noise variances are floored at this fraction of the targets' variance: a batch of
#: identical runs (sd 0) would otherwise make the GP interpolate exactly and ill-condition it
#: (and below about 1e-6 standardized GPyTorch rounds the noise up with a warning per fit).
KNOWN_NOISE_FLOOR = 1e-5

#: Quasi-MC samples of the noisy expected improvement (``inner.acquisition: qlognei``).
NEI_SAMPLES = 128


@dataclass(frozen=True)
class AcqOptions:
    """Multi-start L-BFGS-B settings for acquisition maximization."""

    num_restarts: int = 8
    raw_samples: int = 256


def marginal_posterior(model: Any, X: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and variance ``(n,)`` at unit rows ``X (n, d)``, one point per t-batch
    (marginal variances without the n × n joint covariance), read inside ``no_grad`` (the
    posterior is lazy)."""
    with torch.no_grad(), exact():
        post = model.posterior(X.unsqueeze(-2))
        return post.mean.numpy()[:, 0, 0], post.variance.numpy()[:, 0, 0]


def _prediction_caches(model: Any, row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GPyTorch's exact prediction caches of a ``SingleTaskGP`` (built by one posterior at
    ``row``): ``α = (K + Σ)⁻¹(y − m)`` and a dense root ``R`` with ``R R^T = (K + Σ)⁻¹``."""
    model.posterior(row)
    strategy = model.prediction_strategy
    root = strategy.covar_cache
    return strategy.mean_cache, root.to_dense() if hasattr(root, "to_dense") else root


def _posterior_from_kernel_rows(model: Any, k: torch.Tensor, prior_mean: torch.Tensor,
                                prior_var: torch.Tensor, alpha: torch.Tensor,
                                root: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """GPyTorch's exact predictive mean ``m(x) + k(x, T) α`` and variance
    ``k(x, x) − ‖k(x, T) R‖²`` ``(r,)`` from the kernel rows ``k (r, n)`` against the training
    points, then BoTorch's outcome transform."""
    mu = (prior_mean + k @ alpha).unsqueeze(-1)
    # GPyTorch's floor on a float64 variance (settings.min_variance), as its
    # MultivariateNormal.variance applies before BoTorch's untransform
    var = (prior_var - ((k @ root) ** 2).sum(-1)).clamp_min(1e-10)
    mu, var = model.outcome_transform.untransform(mu, var.unsqueeze(-1))
    return mu[:, 0], var[:, 0]


def posterior_mean_variance(model: Any, X: torch.Tensor,
                            chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """:func:`marginal_posterior`'s mean and variance ``(n,)`` of a single-output
    ``SingleTaskGP``, by GPyTorch's exact predictive formulas on dense matrices
    (:func:`_posterior_from_kernel_rows`). Written out because the posterior of
    ``X.unsqueeze(-2)`` (one t-batch per point, the way to get marginal variances without the
    joint covariance) runs n small batched products: at 600 training points and 4,096 rows
    1.4–2.1 s against 0.28–0.42 s this way (the same to 2e-13 relative)."""
    with torch.no_grad(), exact():
        alpha, root = _prediction_caches(model, X[:1])
        T = model.train_inputs[0]
        means, variances = [], []
        for rows in X.split(chunk):
            mu, var = _posterior_from_kernel_rows(
                model, model.covar_module(rows, T).to_dense(), model.mean_module(rows),
                model.covar_module(rows, diag=True), alpha, root)
            means.append(mu)
            variances.append(var)
    return torch.cat(means).numpy(), torch.cat(variances).numpy()


class ProductPosterior:
    """The posterior of a ``GP_o``-shaped ``SingleTaskGP`` (kernel ``s² κ_z κ_θ`` on inputs
    ``[z, θ]``, constant mean) at every pair of ``m`` contexts ``T (m, d_θ)`` and ``c``
    candidates ``Z (c, d_z)``, unit rows, by the kernel's product structure: a pair's kernel
    row against the training points is ``s² κ_z(z_i, ·) ⊙ κ_θ(θ_m, ·)``, so the ``c × n`` and
    ``m × n`` factors are evaluated once instead of ``m c × n`` entries, and every pair's mean
    is one ``(m × n)(n × c)`` product. GPyTorch's exact predictive formulas otherwise
    (:func:`_posterior_from_kernel_rows`). Written out because no library evaluates a product
    kernel's posterior on a grid of pairs: at 128 contexts × 600 candidates × 600 training
    points the kernel entries were 70 % of a published policy's recommendation.
    """

    def __init__(self, model: Any, Z: torch.Tensor, T: torch.Tensor) -> None:
        cov = model.covar_module
        kernels = getattr(getattr(cov, "base_kernel", None), "kernels", ())
        if len(kernels) != 2:
            raise TypeError("ProductPosterior needs GP_o's kernel s² κ_z(z) κ_θ(θ)")
        dz, dt = Z.shape[-1], T.shape[-1]
        self.model = model
        with torch.no_grad(), exact():
            self.alpha, self.root = _prediction_caches(model, torch.cat([Z[:1], T[:1]], dim=-1))
            train = model.train_inputs[0]
            k_z, k_t = kernels  # active dims: z's, then θ's, of the full row
            Zf = torch.cat([Z, torch.zeros(len(Z), dt, dtype=Z.dtype)], dim=-1)
            Tf = torch.cat([torch.zeros(len(T), dz, dtype=T.dtype), T], dim=-1)
            self.s2 = cov.outputscale
            self.Kz = k_z(Zf, train).to_dense()  # (c, n)
            self.Kt = self.s2 * k_t(Tf, train).to_dense()  # (m, n), the scale folded in
            self.diag_z, self.diag_t = k_z(Zf, diag=True), k_t(Tf, diag=True)  # (c,), (m,)
            self.const = model.mean_module(train[:1])[0]

    def mean(self) -> np.ndarray:
        """The posterior mean ``(m, c)`` at every pair."""
        with torch.no_grad():
            mu = self.const + (self.Kt * self.alpha) @ self.Kz.T
            out = self.model.outcome_transform.untransform(mu.reshape(-1, 1))[0]
        return out.reshape(mu.shape).numpy()

    def mean_variance(self, ctx: np.ndarray, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The posterior mean and variance ``(r,)`` of the pairs ``(ctx[k], cand[k])``."""
        ci, zi = torch.as_tensor(ctx), torch.as_tensor(cand)
        with torch.no_grad():
            mu, var = _posterior_from_kernel_rows(
                self.model, self.Kt[ci] * self.Kz[zi], self.const,
                self.s2 * (self.diag_t[ci] * self.diag_z[zi]), self.alpha, self.root)
        return mu.numpy(), var.numpy()


def _best_feasible(mean: np.ndarray, log_probability: Callable[[np.ndarray, np.ndarray],
                                                               np.ndarray],
                   log_level: float, block: int = 32) -> np.ndarray:
    """Per row of ``mean (m, c)``: the index of the candidate with the best mean among those
    whose joint log probability of feasibility (``log_probability(contexts, candidates)`` of
    index pairs) is ``>= log_level``, else of the most probably feasible one. Exactly the
    brute-force rule, but the probabilities (a posterior variance each, ``O(n²)``) are
    computed in blocks of candidates in decreasing order of mean, each context dropping out at
    its first feasible candidate: usually one block, not all ``c``."""
    m, c = mean.shape
    order = np.argsort(-mean, axis=1, kind="stable")  # ties: the lower index first
    pick = np.full(m, -1)
    best_logp = np.full(m, -np.inf)
    best_idx = np.zeros(m, dtype=int)
    for start in range(0, c, block):
        todo = np.flatnonzero(pick < 0)
        if not len(todo):
            break
        idx = order[todo, start:start + block]  # (t, k)
        ctx = np.broadcast_to(todo[:, None], idx.shape)
        logp = log_probability(ctx.ravel(), idx.ravel()).reshape(idx.shape)
        ok = logp >= log_level
        has = ok.any(axis=1)
        pick[todo[has]] = idx[has, ok[has].argmax(axis=1)]
        j = logp.argmax(axis=1)  # the most probably feasible so far, for the fallback
        better = logp[np.arange(len(todo)), j] > best_logp[todo]
        best_logp[todo[better]] = logp[better, j[better]]
        best_idx[todo[better]] = idx[better, j[better]]
    return np.where(pick >= 0, pick, best_idx)


@dataclass(frozen=True)
class ConstraintModel:
    """A constraint ``g(z, θ) <= bound`` (or ``>=``) on an outcome modelled by its own GP."""

    surrogate: Surrogate
    op: str  # "<=" or ">="
    bound: float  # on the surrogate's scale (the outcome's transform)

    def slack(self, Y: torch.Tensor) -> torch.Tensor:
        """BoTorch's convention: feasible where the value is <= 0."""
        return Y - self.bound if self.op == "<=" else self.bound - Y

    def log_probability(self, X: torch.Tensor) -> np.ndarray:
        """``log P(g(x) op bound)`` under the GP's posterior of the outcome's mean at unit rows
        (logs, so that points far from feasible still rank by how far)."""
        return self.log_probability_of(*posterior_mean_variance(self.surrogate.model, X))

    def log_probability_of(self, mu: np.ndarray, var: np.ndarray) -> np.ndarray:
        """:meth:`log_probability` from the outcome GP's posterior mean and variance."""
        from scipy.stats import norm

        z = (self.bound - mu) / np.maximum(np.sqrt(var), 1e-12)
        return norm.logcdf(z if self.op == "<=" else -z)


class Surrogate(HyperparameterBacked):
    """Data and model of ``GP_o``, with a cap on its data and a replacement rule (Remark 1).

    Replacement rules when ``max_points`` is reached:

    * ``fifo``: drop the oldest point.
    * ``density``: drop from the most densely sampled context (the outer iteration holding the
      most points, the current one spared while another exists) its worst observed point, so that
      crowded contexts give up their least informative points first and the best of each survives.
    """

    def __init__(
        self, variables: Box, contexts: Box, *, kernel: str = "matern32", max_points: int = 600,
        replacement: str = "fifo", warp: str = "none", noise: str = "learned",
    ) -> None:
        self.variables = variables
        self.contexts = contexts
        self.kernel = kernel
        self.max_points = max_points
        self.replacement = replacement
        self.warp = warp
        self.noise = noise
        self.X: list[np.ndarray] = []  # unit-cube rows [z, θ]
        self.y: list[float] = []  # sign · J
        self.yvar: list[float | None] = []  # variance of each J (its mean over runs), if known
        self.outer: list[int] = []  # outer iteration of each point
        self.params: Params | None = None
        self._model: SingleTaskGP | None = None

    # -- data ------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.y)

    @property
    def dz(self) -> int:
        return self.variables.dim

    def add(self, z: np.ndarray, theta: np.ndarray, y: float, outer: int,
            yvar: float | None = None) -> int | None:
        """Add one observation (actual units) and, when known, the variance of ``y``; returns
        the index evicted to respect the cap."""
        if self.noise == "known" and yvar is None:
            raise ValueError("surrogate noise is 'known' but this observation has no variance")
        row = np.concatenate([self.variables.to_unit(z), self.contexts.to_unit(theta)])
        self.X.append(row)
        self.y.append(float(y))
        self.yvar.append(None if yvar is None else float(yvar))
        self.outer.append(int(outer))
        self._model = None
        if self.n > self.max_points:
            idx = self._eviction_index(current=int(outer))
            del self.X[idx], self.y[idx], self.yvar[idx], self.outer[idx]
            return idx
        return None

    def _eviction_index(self, current: int) -> int:
        if self.replacement == "fifo":
            return 0
        counts: dict[int, int] = {}
        for o in self.outer:
            counts[o] = counts.get(o, 0) + 1
        candidates = {o: c for o, c in counts.items() if o != current} or counts
        top = max(candidates.values())
        crowded = min(o for o, c in candidates.items() if c == top)  # oldest among the densest
        idxs = [i for i, o in enumerate(self.outer) if o == crowded]
        return min(idxs, key=lambda i: (self.y[i], i))  # worst value, then oldest

    def believing(self, pending: Sequence[tuple[np.ndarray, np.ndarray]]) -> Surrogate:
        """A copy with the same hyperparameters that believes each pending ``(z, θ)`` (actual
        units) observed at this model's posterior mean (kriging believer). Its mean is this
        model's; its variance shrinks at and near the pending points (GP-BUCB, Desautels et
        al. 2014), so a batch's next UCB point goes elsewhere. No refit; the copy has no cap."""
        other = Surrogate(self.variables, self.contexts, kernel=self.kernel,
                          max_points=self.n + len(pending) + 1, replacement="fifo",
                          warp=self.warp, noise=self.noise)
        other.X, other.y = list(self.X), list(self.y)
        other.yvar, other.outer = list(self.yvar), list(self.outer)
        other.params = self.params
        if not pending:
            return other
        zs = np.array([p[0] for p in pending], float)
        thetas = np.array([p[1] for p in pending], float)
        mean, _ = self.predict(zs, thetas)  # warped sign·J
        raw = np.sign(mean) * np.expm1(np.abs(mean)) if self.warp == "bilog" else mean
        known = [v for v in self.yvar if v is not None]
        yvar = float(np.median(known)) if known else None
        for z, t, y in zip(zs, thetas, raw, strict=True):
            other.add(z, t, float(y), -1, yvar=yvar if self.noise == "known" else None)
        return other

    # -- model -----------------------------------------------------------------------------
    def _build(self, init_seed: int | None = None) -> SingleTaskGP:
        if self.n == 0:
            raise NotFittedError("the surrogate has no data yet")
        X = torch.tensor(np.array(self.X), dtype=DTYPE)
        y = np.asarray(self.y)
        wy = warp_values(self.warp, y)
        Y = torch.tensor(wy, dtype=DTYPE).unsqueeze(-1)
        Yvar = None
        if self.noise == "known":
            var = warp_variances(self.warp, y, np.asarray(self.yvar, dtype=float))
            floor = KNOWN_NOISE_FLOOR * max(float(np.var(wy)), 1e-12)
            Yvar = torch.tensor(np.maximum(var, floor), dtype=DTYPE).unsqueeze(-1)
        with float64():
            model = SingleTaskGP(
                X, Y, train_Yvar=Yvar,
                covar_module=product_kernel(self.kernel, self.dz, self.contexts.dim),
                outcome_transform=Standardize(m=1),
            )
        if self.params is not None:
            set_params(model, self.params)
        model.eval()
        return model

    # -- queries ---------------------------------------------------------------------------
    def _argmax_at(self, acq: Any, theta: np.ndarray, seed: int, opts: AcqOptions) -> np.ndarray:
        d = self.dz + self.contexts.dim
        bounds = torch.stack([torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)])
        t_unit = self.contexts.to_unit(theta)
        fixed = {self.dz + i: float(t_unit[i]) for i in range(self.contexts.dim)}
        with torch_seed(seed), exact():
            cand, _ = optimize_acqf(acq, bounds=bounds, q=1, num_restarts=opts.num_restarts,
                                    raw_samples=opts.raw_samples, fixed_features=fixed)
        z_unit = cand.detach().numpy()[0, : self.dz]
        return self.variables.clip(self.variables.from_unit(z_unit))

    def ucb_argmax(self, theta: np.ndarray, beta: float, seed: int,
                   opts: AcqOptions = AcqOptions()) -> np.ndarray:
        """``argmax_z μ_o(z, θ) + β^½ σ_o(z, θ)`` with θ fixed (paper eq. 6, Alg. 1 line 4)."""
        return self._argmax_at(UpperConfidenceBound(self.model, beta=beta), theta, seed, opts)

    def nei_argmax(self, theta: np.ndarray, seed: int, opts: AcqOptions = AcqOptions(),
                   constraints: Sequence[ConstraintModel] = (),
                   pending: Sequence[tuple[np.ndarray, np.ndarray]] = ()) -> np.ndarray:
        """``argmax_z`` of BoTorch's log noisy expected improvement at θ (fixed), weighted by
        the probability of satisfying ``constraints`` (each outcome its own GP).

        The incumbent is uncertain, so NEI integrates over the joint posterior of the baseline:
        every z evaluated so far (in any context), placed at θ, pruned to those that may be the
        best there. With a surrogate shared across contexts, a new context starts from what the
        others taught about it instead of from no incumbent at all.
        """
        t_unit = self.contexts.to_unit(theta)
        zs = np.unique(np.array(self.X)[:, : self.dz], axis=0)
        baseline = np.hstack([zs, np.broadcast_to(t_unit, (len(zs), self.contexts.dim))])
        sampler = SobolQMCNormalSampler(sample_shape=torch.Size([NEI_SAMPLES]), seed=seed)
        with torch_seed(seed), exact():
            if constraints:
                model: Any = ModelListGP(self.model, *[c.surrogate.model for c in constraints])
                extra: dict[str, Any] = {
                    "objective": GenericMCObjective(lambda Y, X=None: Y[..., 0]),
                    "constraints": [
                        (lambda Y, i=i, c=c: c.slack(Y[..., i + 1]))
                        for i, c in enumerate(constraints)],
                }
            else:
                model, extra = self.model, {}
            if pending:
                extra["X_pending"] = torch.tensor(np.array(
                    [np.concatenate([self.variables.to_unit(z), self.contexts.to_unit(t)])
                     for z, t in pending]), dtype=DTYPE)
            acq = BaselineCachedLogNEI(
                model, X_baseline=torch.tensor(baseline, dtype=DTYPE), sampler=sampler,
                prune_baseline=True, **extra)
        return self._argmax_at(acq, theta, seed, opts)

    def mean_argmax(self, theta: np.ndarray, seed: int,
                    opts: AcqOptions = AcqOptions()) -> np.ndarray:
        """``argmax_z μ_o(z, θ)`` (Alg. 1 return; the adaptive #2 baseline of Char et al.)."""
        return self._argmax_at(PosteriorMean(self.model), theta, seed, opts)

    def mean_argmax_pso(self, theta: np.ndarray, seed: int, particles: int = 40,
                        iterations: int = 60) -> np.ndarray:
        """``argmax_z μ_o(z, θ)`` by particle swarm, as the paper timed adaptive #2.

        Written by hand (a standard global-best PSO, inertia 0.72, c1 = c2 = 1.49): it is a
        baseline to time, and none of our dependencies ships one.
        """
        rng = np.random.default_rng(seed)
        t_unit = self.contexts.to_unit(theta)
        pos = rng.random((particles, self.dz))
        vel = np.zeros_like(pos)

        def score(p: np.ndarray) -> np.ndarray:
            X = np.hstack([p, np.broadcast_to(t_unit, (len(p), self.contexts.dim))])
            with torch.no_grad(), exact():
                return self.model.posterior(torch.tensor(X, dtype=DTYPE)).mean.numpy()[:, 0]

        best_p, best_s = pos.copy(), score(pos)
        g = best_p[np.argmax(best_s)].copy()
        for _ in range(iterations):
            r1, r2 = rng.random(pos.shape), rng.random(pos.shape)
            vel = 0.72 * vel + 1.49 * r1 * (best_p - pos) + 1.49 * r2 * (g - pos)
            pos = np.clip(pos + vel, 0.0, 1.0)
            s = score(pos)
            better = s > best_s
            best_p[better], best_s[better] = pos[better], s[better]
            g = best_p[np.argmax(best_s)].copy()
        return self.variables.from_unit(g)

    def recommend_at(self, thetas: np.ndarray, rule: str, seed: int,
                     constraints: Sequence[ConstraintModel] = (), delta: float = 0.05,
                     scan: int = 1024) -> np.ndarray:
        """The surrogate's recommended z ``(m, d_z)`` at each context of ``thetas (m, d_θ)``,
        contexts never studied included (``solution_model.pseudo_contexts``), all at once.

        ``rule="posterior_mean"``: ``argmax_z μ_o(z, θ)``, from the best of ``scan`` Sobol
        points of the z box, then L-BFGS-B (BoTorch's ``gen_candidates_scipy``, one problem
        per context in one batch, θ fixed per problem). ``rule="best_evaluated_mean"``: among
        every distinct z evaluated so far (in any context), placed at θ, the one with the best
        posterior mean, among those feasible with probability ``>= 1 - delta`` under
        ``constraints``; when none is, the most probably feasible one (the rule of
        :meth:`best_evaluated_mean`, over all contexts' candidates since θ has none of its
        own).
        """
        thetas = np.atleast_2d(np.asarray(thetas, float))
        t_unit = torch.tensor(self.contexts.to_unit(thetas), dtype=DTYPE)  # (m, d_θ)
        if rule == "best_evaluated_mean":
            cands = np.unique(np.array(self.X)[:, : self.dz], axis=0)  # (c, d_z) unit
        elif rule == "posterior_mean":
            cands = sobol(self.dz, scan, seed)
        else:
            raise ValueError(f"no recommendation rule {rule!r} at unstudied contexts")
        z = torch.tensor(cands, dtype=DTYPE)
        mean = ProductPosterior(self.model, z, t_unit).mean()  # (m, c)
        if rule == "best_evaluated_mean":
            pick = mean.argmax(axis=1)
            if constraints:
                posts = [(con, ProductPosterior(con.surrogate.model, z, t_unit))
                         for con in constraints]

                def log_probability(ctx: np.ndarray, cand: np.ndarray) -> np.ndarray:
                    return np.sum([con.log_probability_of(*post.mean_variance(ctx, cand))
                                   for con, post in posts], axis=0)

                pick = _best_feasible(mean, log_probability, np.log1p(-delta))
            return self.variables.from_unit(cands[pick])
        # each context its own problem (BoTorch's batched L-BFGS-B), θ fixed per batch
        start = torch.cat([z[mean.argmax(axis=1)], t_unit], dim=-1).unsqueeze(1)  # (m, 1, d)
        fixed = {self.dz + i: t_unit[:, i] for i in range(t_unit.shape[1])}
        # an L-BFGS-B that stops "ABNORMAL" still returns its best point, kept only where it
        # beats the scan's (below); BoTorch forces that warning "always", so it is recorded
        # here and dropped, every other warning passed on
        with exact(), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            best, _ = gen_candidates_scipy(start, PosteriorMean(self.model), lower_bounds=0.0,
                                           upper_bounds=1.0, fixed_features=fixed)
        for w in caught:
            if not issubclass(w.category, OptimizationWarning):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        best = best.detach()[:, 0, :]
        polished = marginal_posterior(self.model, best)[0]
        keep = polished >= mean.max(axis=1)
        z_unit = np.where(keep[:, None], best.numpy()[:, : self.dz],
                          start.numpy()[:, 0, : self.dz])
        return self.variables.clip(self.variables.from_unit(z_unit))

    def best_observed(self, outer: int) -> np.ndarray:
        """The observed z with the best value among the points of outer iteration ``outer``."""
        idxs = [i for i, o in enumerate(self.outer) if o == outer]
        if not idxs:
            raise NotFittedError(f"no observation left for outer iteration {outer}")
        best = max(idxs, key=lambda i: self.y[i])
        return self.variables.from_unit(self.X[best][: self.dz])

    def best_evaluated_mean(self, outer: int, constraints: Sequence[ConstraintModel] = (),
                            delta: float = 0.05, tolerance: float = 0.0,
                            tie_break: str = "nearest_policy",
                            near: np.ndarray | None = None) -> np.ndarray:
        """The evaluated z of outer iteration ``outer`` with the best posterior mean there,
        among those feasible with probability ``>= 1 - delta`` when there are constraints.

        Under noise the best *observed* value is biased upward (the winner's curse) and the
        posterior-mean argmax is a point never evaluated; the best posterior mean among
        evaluated points (Ax's default recommendation) is neither. When no evaluated point of
        the context is feasible with that probability, the most probably feasible one.

        With ``tolerance > 0`` the feasible candidates whose posterior mean is within
        ``tolerance`` of the best one's are tied, and ``tie_break`` picks among them:
        ``nearest_policy`` the one nearest to ``near`` in the unit cube (a z in actual units,
        e.g. the current policy's at this context; without it the best), which keeps ``z*``
        from jumping between near-equal optima far apart from one context to the next;
        ``most_feasible`` the one most probably feasible. Ties of the tie-break: the better
        mean. When none is feasible, still the most probably feasible one.
        """
        ranked = self._ranked(outer, constraints, delta)
        if not ranked:
            raise NotFittedError(f"no observation left for outer iteration {outer}")
        if tolerance <= 0 or (tie_break == "nearest_policy" and near is None):
            return ranked[0][0]
        _, best_mean, best_ok, _ = ranked[0]
        tied = [i for i, (_, m, ok, _) in enumerate(ranked)
                if i == 0 or (best_ok and ok and m >= best_mean - tolerance)]
        if tie_break == "most_feasible":
            return ranked[min(tied, key=lambda i: (-ranked[i][3], i))][0]
        if tie_break != "nearest_policy":
            raise ValueError(f"unknown tie_break {tie_break!r}")
        target = self.variables.to_unit(np.asarray(near, float))
        return ranked[min(tied, key=lambda i: (
            float(np.sum((self.variables.to_unit(ranked[i][0]) - target) ** 2)), i))][0]

    def rank_evaluated(self, outer: int, constraints: Sequence[ConstraintModel] = (),
                       delta: float = 0.05) -> list[np.ndarray]:
        """The distinct evaluated z of outer iteration ``outer``, best first: by posterior
        mean, and with constraints the points feasible with probability ``>= 1 - delta`` first
        (by mean), then the others by their probability of being feasible."""
        return [z for z, _, _, _ in self._ranked(outer, constraints, delta)]

    def _ranked(self, outer: int, constraints: Sequence[ConstraintModel],
                delta: float) -> list[tuple[np.ndarray, float, bool, float]]:
        """:meth:`rank_evaluated` with each point's posterior mean, whether it counts as
        feasible (always, without constraints) and its log probability of being feasible
        (0 without constraints)."""
        idxs = [i for i, o in enumerate(self.outer) if o == outer]
        if not idxs:
            return []
        X = torch.tensor(np.array([self.X[i] for i in idxs]), dtype=DTYPE)
        with torch.no_grad(), exact():
            mean = self.model.posterior(X).mean.numpy()[:, 0]
        if constraints:
            logp = np.sum([c.log_probability(X) for c in constraints], axis=0)
            ok = logp >= np.log1p(-delta)
            key = [(0, -m) if f else (1, -lp) for m, lp, f in zip(mean, logp, ok, strict=True)]
        else:
            logp = np.zeros(len(idxs))
            ok = np.ones(len(idxs), dtype=bool)
            key = [(0, -m) for m in mean]
        out: list[tuple[np.ndarray, float, bool, float]] = []
        seen: list[np.ndarray] = []  # unit rows; a re-evaluated z is one candidate
        for i in sorted(range(len(idxs)), key=lambda i: (key[i], i)):
            u = self.X[idxs[i]][: self.dz]
            if not any(np.allclose(u, v, rtol=0.0, atol=1e-9) for v in seen):
                seen.append(u)
                out.append((self.variables.from_unit(u), float(mean[i]), bool(ok[i]),
                            float(logp[i])))
        return out

    def argmax_spread(self, theta: np.ndarray, outer: int, seed: int, samples: int = 64,
                      candidates: int = 256,
                      constraints: Sequence[ConstraintModel] = ()) -> np.ndarray:
        """How well the data pin down ``z*(θ)``: the variance, per variable in the unit cube,
        of ``argmax_z`` of ``samples`` joint posterior draws of ``GP_o(·, θ)`` over the
        evaluated z of outer iteration ``outer`` and ``candidates`` Sobol points.

        Near 0 where every draw peaks at the same z; of the order of 1/12 (a uniform argmax)
        where the objective is flat in z at θ and ``z*`` is not identifiable.

        With ``constraints`` each draw's argmax is taken over the candidates its draws of the
        constraint GPs (independent of the target's, as the models are) find feasible, and is
        the least infeasible candidate of the draw when none is: the spread of the constrained
        ``z*``, large where the feasible optimum jumps between distant z from draw to draw.
        """
        t_unit = self.contexts.to_unit(theta)
        own = [self.X[i][: self.dz] for i, o in enumerate(self.outer) if o == outer]
        cand = np.vstack([np.array(own).reshape(-1, self.dz),
                          sobol(self.dz, candidates, seed)])
        X = torch.tensor(np.hstack([cand, np.broadcast_to(t_unit, (len(cand),
                                                                   self.contexts.dim))]),
                         dtype=DTYPE)
        shape = torch.Size([samples])
        with torch.no_grad(), exact(), torch_seed(seed):
            draws = self.model.posterior(X).rsample(shape)[..., 0]  # samples x candidates
            # the largest slack of each (draw, candidate) over the constraints; <= 0: feasible
            slack = torch.stack([c.slack(c.surrogate.model.posterior(X).rsample(shape)[..., 0])
                                 for c in constraints]).amax(dim=0) if constraints else None
        if slack is None:
            pick = draws.argmax(dim=-1)
        else:
            feasible = slack <= 0
            masked = draws.masked_fill(~feasible, -torch.inf).argmax(dim=-1)
            pick = torch.where(feasible.any(dim=-1), masked, slack.argmin(dim=-1))
        best = cand[pick.numpy()]  # samples x d_z
        return best.var(axis=0)

    def predict(self, z: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of the (warped) ``sign·J``.

        ``z`` is ``(n, d_z)``, ``θ`` is ``(n, d_θ)`` or ``(d_θ,)``; both are ``(n,)`` arrays.
        """
        z = np.atleast_2d(z)
        theta = np.broadcast_to(np.atleast_2d(theta), (len(z), self.contexts.dim))
        X = np.hstack([self.variables.to_unit(z), self.contexts.to_unit(theta)])
        return marginal_posterior(self.model, torch.tensor(X, dtype=DTYPE))

    # -- persistence -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Data and hyperparameters: enough to rebuild the model (adaptive #2 at query time)."""
        return {
            "kernel": self.kernel, "max_points": self.max_points,
            "replacement": self.replacement, "warp": self.warp, "noise": self.noise,
            "variables": self.variables.to_list(),
            "contexts": self.contexts.to_list(), "X": [r.tolist() for r in self.X],
            "y": list(self.y), "yvar": list(self.yvar), "outer": list(self.outer),
            "params": self.params,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Surrogate:
        from ctxcore.space import Dim

        s = cls(Box([Dim(**v) for v in d["variables"]]), Box([Dim(**c) for c in d["contexts"]]),
                kernel=d["kernel"], max_points=d["max_points"], replacement=d["replacement"],
                warp=d.get("warp", "none"), noise=d.get("noise", "learned"))
        s.X = [np.asarray(r, float) for r in d["X"]]
        s.y = [float(v) for v in d["y"]]
        s.yvar = [None if v is None else float(v) for v in d.get("yvar", [None] * len(s.y))]
        s.outer = [int(o) for o in d["outer"]]
        s.params = d["params"]
        return s

