"""The solution model ``GP_s(θ) → z*`` and the context-sampling criteria (paper §III-C).

One output: a ``SingleTaskGP``. Several outputs, ``outputs="icm"`` (the paper's): BoTorch's
``KroneckerMultiTaskGP``, the ICM kernel ``B ⊗ K`` (paper eq. 2–3) with ``B = W Wᵀ + diag(v)``
of full rank, learned, and a learned noise variance per output (eq. 3 has one shared ``σ_n²``;
outputs of different precision are common, e.g. one controller weight pinned down and another
barely identifiable). ``outputs="independent"``: a batched ``SingleTaskGP``, one GP per output
with its own lengthscales, outputscale and noise (the ICM shares one data kernel ``K``, so one
output's lengthscale is forced on the others). ``outputs="lmc"``: the linear model of
coregionalization ``Σ_c B_c ⊗ K_c``, one component per output, each with its own lengthscales
and ``B_c = w_c w_cᵀ + diag(v_c)``: outputs correlated as in the ICM, each free to follow its
own lengthscales as independent GPs (both are special cases). The base kernel ``K`` is
Matérn 3/2, RBF, or a deep kernel (an MLP with three hidden layers of 64 units feeding an RBF,
trained jointly with Adam; ICM only).

Inputs are the contexts normalized to the unit cube; outputs are ``z*`` normalized to the unit
cube of the variables, then standardized per output.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models import KroneckerMultiTaskGP, SingleTaskGP
from botorch.models.gpytorch import GPyTorchModel
from botorch.models.model import Model
from botorch.models.transforms.outcome import Standardize
from botorch.optim import optimize_acqf
from botorch.utils.transforms import t_batch_mode_transform
from gpytorch.constraints import GreaterThan
from gpytorch.distributions import MultitaskMultivariateNormal
from gpytorch.kernels import Kernel, LCMKernel
from gpytorch.likelihoods import MultitaskGaussianLikelihood
from gpytorch.means import ConstantMean, MultitaskMean
from gpytorch.models import ExactGP
from gpytorch.priors import LogNormalPrior
from torch import Tensor

from ctxcore.errors import NotFittedError
from ctxcore.models.common import (
    DTYPE,
    HyperparameterBacked,
    Params,
    exact,
    fit_adam,
    fit_exact,
    float64,
    set_params,
)
from ctxcore.models.kernels import DeepKernel, base_kernel, scaled
from ctxcore.policy import FORMAT as POLICY_FORMAT
from ctxcore.policy import kernel_values, mlp_features, scaled_distances
from ctxcore.seeding import sobol, torch_seed
from ctxcore.space import Box, ContextDistribution

#: Jitter added to predictive covariances before taking their log-determinant.
LOGDET_JITTER = 1e-10

#: Floor of a solution's noise variance with ``noise="argmax_spread"`` (unit cube units²).
SOLUTION_NOISE_FLOOR = 1e-6

#: Sobol points over the context box that integrate the posterior variance (``ipv``).
IPV_MC_POINTS = 512


def is_independent(model: Model) -> bool:
    """A batched ``SingleTaskGP`` of several outputs: one independent GP per output."""
    return isinstance(model, SingleTaskGP) and model.num_outputs > 1


def joint_covariance(model: Model, X: Tensor) -> Tensor:
    """Predictive covariance across outputs at each of ``b`` single points.

    Args:
        model: a fitted solution model (one or several outputs).
        X: a ``b x 1 x d`` tensor of unit-cube contexts.

    Returns:
        A ``b x Q x Q`` tensor ``Σ_s(θ)`` of the latent outputs (paper eq. 3), in standardized
        units, ICM correlation included.
    """
    # GPyTorch's exact prediction of the latent f (not ``model.posterior``: the Kronecker
    # posterior of KroneckerMultiTaskGP drops the cross-output covariance at a test point).
    if is_independent(model):  # batch of Q GPs: X gets the output batch dim, cov is diagonal
        with exact():
            var = model(X.unsqueeze(-3)).variance  # b x Q x 1
        return torch.diag_embed(var.squeeze(-1))
    with exact():
        mvn = model(X)
    cov = mvn.covariance_matrix
    q = cov.shape[-1] // X.shape[-2]
    return cov.reshape(*X.shape[:-2], q, q)


def observation_noise(model: Model) -> Tensor:
    """The ``Q`` per-output noise variances of a new solution (standardized units): the
    learned ones, or the mean of the per-solution noises given to the model."""
    lik = model.likelihood
    noise = lik.task_noises if hasattr(lik, "task_noises") else lik.noise
    return noise.reshape(model.num_outputs, -1).mean(-1)


class LMCGP(ExactGP, GPyTorchModel):
    """Exact multi-output GP with the linear-model-of-coregionalization kernel
    ``K((θ, s), (θ', t)) = Σ_c B_c[s, t] k_c(θ, θ')`` (GPyTorch's ``LCMKernel``: one
    ``MultitaskKernel`` per component, ``B_c = w_c w_cᵀ + diag(v_c)``), a constant mean and a
    learned noise variance per output, outputs standardized.

    Written here because BoTorch has no exact LMC model: its ``KroneckerMultiTaskGP`` is the
    one-component case and relies on the Kronecker structure a sum of components breaks (and
    GPyTorch's ``LMCVariationalStrategy`` is variational). A solution model holds at most a
    few hundred ``N·Q`` values, where a dense Cholesky is cheap. ``self(X)`` in eval mode is
    GPyTorch's exact prediction of the latent outputs; ``posterior`` is BoTorch's.
    """

    def __init__(self, train_X: Tensor, train_Y: Tensor, kernels: list[Kernel],
                 likelihood: MultitaskGaussianLikelihood) -> None:
        q = train_Y.shape[-1]
        transform = Standardize(m=q)
        train_Y, _ = transform(train_Y)
        super().__init__(train_X, train_Y, likelihood)
        self._num_outputs = q
        self.mean_module = MultitaskMean(ConstantMean(), num_tasks=q)
        self.covar_module = LCMKernel(kernels, num_tasks=q, rank=1)
        self.outcome_transform = transform

    def forward(self, x: Tensor) -> MultitaskMultivariateNormal:
        return MultitaskMultivariateNormal(self.mean_module(x), self.covar_module(x))

    def components(self) -> tuple[Tensor, Tensor]:
        """``(C, d)`` lengthscales and ``(C, Q, Q)`` coregionalization matrices ``B_c``."""
        parts = self.covar_module.covar_module_list
        ls = torch.stack([m.data_covar_module.lengthscale.reshape(-1) for m in parts])
        B = torch.stack([m.task_covar_module.covar_matrix.to_dense() for m in parts])
        return ls, B


class PosteriorLogDet(AcquisitionFunction):
    """``log det (Σ_s(θ) + D)``: the conditional entropy of a new solution observed at θ (eq. 9).

    The entropy of the *observation* ``z*(θ) = f(θ) + ε`` includes its noise ``D``; then the
    criterion equals the information gain ``½ log det(I + D⁻¹ Σ_s(θ))`` plus a constant, the
    greedy entropy-maximizing design of Le et al. When ``Σ_s ≫ D`` it is ``log det Σ_s(θ)``.
    """

    @t_batch_mode_transform(expected_q=1)
    def forward(self, X: Tensor) -> Tensor:
        cov = joint_covariance(self.model, X)
        noise = observation_noise(self.model) + LOGDET_JITTER
        return torch.logdet(cov + torch.diag_embed(noise.expand(cov.shape[:-1])))


class PosteriorTrace(AcquisitionFunction):
    """``tr Σ_s(θ)``: the sum of the outputs' variances (the reference code's criterion)."""

    @t_batch_mode_transform(expected_q=1)
    def forward(self, X: Tensor) -> Tensor:
        return joint_covariance(self.model, X).diagonal(dim1=-2, dim2=-1).sum(-1)


class PosteriorIPV(AcquisitionFunction):
    """``−∫ tr Σ_s(θ' | data ∪ {θ}) dp(θ')``: the negative integrated posterior variance of
    ``GP_s`` once a solution at θ is added, the outputs' variances summed in standardized units,
    the integral a mean over ``mc_points`` (the context distribution).

    Unlike log-det and trace, it values a context by how much it teaches the policy *elsewhere*,
    so it does not chase the boundary. Written by hand rather than with BoTorch's
    ``qNegIntegratedPosteriorVariance``, which fantasizes a model per candidate and, for several
    outputs, evaluates the integration points one at a time (18 s per outer step measured
    here); a GP's variance after one more observation is the exact rank-one update
    ``v'(m) = v(m) − c(m, θ)² / (v(θ) + σ²)``, ``O(N·M)`` per candidate with
    ``L⁻¹ k(X, m)`` computed once. A test checks it against BoTorch's and a brute-force refit.
    """

    def __init__(self, model: Model, mc_points: Tensor) -> None:
        super().__init__(model=model)
        self.register_buffer("mc_points", mc_points)
        with exact():
            X = model.train_inputs[0]
            X = X if X.dim() == 3 else X.unsqueeze(0)  # Q x N x d, Q = 1 for one output
            self._Xtr = X
            q, n = X.shape[0], X.shape[-2]
            noise = model.likelihood.noise.reshape(q, -1).expand(q, n)  # learned or per point
            self._noise = noise.mean(-1).reshape(-1, 1, 1)  # a new solution's: the mean
            K = self._k(X, X) + torch.diag_embed(noise)
            self._L = torch.linalg.cholesky(K)
            mc = mc_points.unsqueeze(0).expand(X.shape[0], -1, -1)
            self._W = torch.linalg.solve_triangular(self._L, self._k(X, mc), upper=False)
            prior = self._k(mc, mc, diag=True)  # Q x M
            self._mean_var = (prior - (self._W**2).sum(-2)).mean(-1).sum()

    def _k(self, a: Tensor, b: Tensor, diag: bool = False) -> Tensor:
        """The latent kernel (standardized units) between ``Q x n x d`` and ``Q x m x d``."""
        k = self.model.covar_module(a, b, diag=diag)
        k = k if diag else k.to_dense()
        return k if k.dim() == (2 if diag else 3) else k.unsqueeze(0)

    @t_batch_mode_transform(expected_q=1)
    def forward(self, X: Tensor) -> Tensor:
        Q = self._Xtr.shape[0]
        x = X.unsqueeze(-3).expand(*X.shape[:-2], Q, 1, X.shape[-1])  # b x Q x 1 x d
        mc = self.mc_points.expand(*X.shape[:-2], Q, -1, -1)
        Xtr = self._Xtr.expand(*X.shape[:-2], -1, -1, -1)
        v = torch.linalg.solve_triangular(self._L, self._k_b(Xtr, x), upper=False)  # b Q N 1
        cov = self._k_b(x, mc) - v.transpose(-1, -2) @ self._W  # b x Q x 1 x M
        var_x = self._k_b(x, x) - v.transpose(-1, -2) @ v  # b x Q x 1 x 1
        reduction = (cov**2 / (var_x + self._noise)).mean(-1).squeeze(-1)  # b x Q
        return reduction.sum(-1) - self._mean_var

    def _k_b(self, a: Tensor, b: Tensor) -> Tensor:
        """``_k`` for batched ``b x Q x n x d`` inputs."""
        k = self.model.covar_module(a, b).to_dense()
        return k if k.dim() == a.dim() else k.unsqueeze(-3)


class SolutionModel(HyperparameterBacked):
    """Data ``(θ_j, z*_j)`` of the outer loop and the GP fitted to them."""

    def __init__(self, contexts: Box, variables: Box, *, kernel: str = "matern32",
                 outputs: str = "icm", noise: str = "learned", dkl_steps: int = 300,
                 dkl_lr: float = 0.01, distribution: ContextDistribution | None = None) -> None:
        if outputs in ("independent", "lmc") and kernel == "dkl":
            raise ValueError("a deep kernel is shared across outputs: use outputs='icm'")
        self.contexts = contexts
        self.variables = variables
        #: the context distribution ``ipv`` integrates over (uniform when None)
        self.distribution = distribution or ContextDistribution(contexts)
        self.kernel = kernel
        self.outputs = outputs
        self.noise = noise
        self.dkl_steps = dkl_steps
        self.dkl_lr = dkl_lr
        self.thetas: list[np.ndarray] = []  # unit cube
        self.zs: list[np.ndarray] = []  # unit cube of the variables
        self.zvars: list[np.ndarray] = []  # noise variance of each z* (unit cube), if known
        self.params: Params | None = None
        self._model: Model | None = None

    @property
    def n(self) -> int:
        return len(self.thetas)

    @property
    def q(self) -> int:
        return self.variables.dim

    def add(self, theta: np.ndarray, z_star: np.ndarray,
            z_var: np.ndarray | None = None) -> None:
        """Add one solution pair in actual units and, with ``noise="argmax_spread"``, the
        noise variance of ``z*`` per variable in the unit cube of the variables."""
        if self.noise == "argmax_spread" and z_var is None:
            raise ValueError("solution noise is 'argmax_spread' but this z* has no variance")
        self.thetas.append(self.contexts.to_unit(theta))
        self.zs.append(self.variables.to_unit(z_star))
        self.zvars.append(np.zeros(self.q) if z_var is None else np.asarray(z_var, float))
        self._model = None

    def believing(self, thetas: list[np.ndarray]) -> SolutionModel:
        """A copy with the same hyperparameters that believes a solution at each pending
        context (actual units) equal to this model's posterior mean there (kriging believer;
        each z* noise variance, with ``argmax_spread``, the mean of the known ones). A GP's
        variance does not depend on the values, so log-det, trace and ipv of the copy account
        for the pending contexts exactly. No refit."""
        other = self._copy()
        if thetas:
            mean, _ = self.posterior(np.array(thetas, float))
            z_var = np.mean(np.array(self.zvars), axis=0)
            for t, m in zip(thetas, mean, strict=True):
                other.add(np.asarray(t, float), self.variables.clip(m), z_var)
        return other

    def conditioned_on(self, thetas: np.ndarray, zs: np.ndarray) -> SolutionModel:
        """A copy with the same hyperparameters that also holds the solutions ``zs`` at
        ``thetas`` (actual units, no noise variance of their own;
        ``solution_model.pseudo_contexts``). No refit."""
        other = self._copy()
        for t, z in zip(thetas, zs, strict=True):
            other.add(np.asarray(t, float), np.asarray(z, float))
        return other

    def _copy(self) -> SolutionModel:
        """This model's settings, data and hyperparameters in a new one (no refit)."""
        other = SolutionModel(self.contexts, self.variables, kernel=self.kernel,
                              outputs=self.outputs, noise=self.noise, dkl_steps=self.dkl_steps,
                              dkl_lr=self.dkl_lr, distribution=self.distribution)
        other.thetas, other.zs, other.zvars = list(self.thetas), list(self.zs), list(self.zvars)
        other.params = self.params
        return other

    def _data_kernel(self) -> Kernel:
        d = self.contexts.dim
        if self.kernel == "dkl":
            return DeepKernel(d)
        return base_kernel(self.kernel, None, d)

    def _new_model(self, X: Tensor, Y: Tensor) -> Model:
        Yvar = None
        if self.noise == "argmax_spread":  # floored: a z* pinned exactly still gets jitter
            Yvar = torch.tensor(np.maximum(np.array(self.zvars), SOLUTION_NOISE_FLOOR),
                                dtype=DTYPE)
        if self.q > 1 and self.outputs == "independent":
            batch = torch.Size([self.q])
            kernel = scaled(base_kernel(self.kernel, None, self.contexts.dim, batch_shape=batch),
                            batch_shape=batch)
            return SingleTaskGP(X, Y, train_Yvar=Yvar, covar_module=kernel,
                                outcome_transform=Standardize(m=self.q))
        kernel = self._data_kernel()
        if self.q == 1:
            return SingleTaskGP(X, Y, train_Yvar=Yvar, covar_module=scaled(kernel),
                                outcome_transform=Standardize(m=1))
        noise_prior = LogNormalPrior(loc=-4.0, scale=1.0)
        likelihood = MultitaskGaussianLikelihood(
            num_tasks=self.q, rank=0, has_global_noise=False, noise_prior=noise_prior,
            noise_constraint=GreaterThan(1e-6, transform=None, initial_value=noise_prior.mode),
        )
        if self.outputs == "lmc":
            kernels = [base_kernel(self.kernel, None, self.contexts.dim) for _ in range(self.q)]
            return LMCGP(X, Y, kernels, likelihood)
        return KroneckerMultiTaskGP(X, Y, likelihood=likelihood, data_covar_module=kernel,
                                    rank=self.q, outcome_transform=Standardize(m=self.q))

    def _build(self, init_seed: int | None = None) -> Model:
        if self.n == 0:
            raise NotFittedError("the solution model has no data yet")
        X = torch.tensor(np.array(self.thetas), dtype=DTYPE)
        Y = torch.tensor(np.array(self.zs), dtype=DTYPE)
        # Construction is random (the DKL network's weights, the ICM factor W of B = WWᵀ + v):
        # seed all of it.
        with torch_seed(0 if init_seed is None else init_seed), float64():
            model = self._new_model(X, Y)
        model.to(DTYPE)
        if self.params is not None:
            set_params(model, self.params)
        model.eval()
        return model

    def _train(self, model: Model, seed: int) -> None:
        if self.kernel == "dkl":
            fit_adam(model, seed, steps=self.dkl_steps, lr=self.dkl_lr)
        else:
            fit_exact(model, seed)

    # -- queries ---------------------------------------------------------------------------
    def posterior(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Torch posterior of ``z*`` in actual units at contexts ``(n, d_θ)``: mean, cov.

        Returns ``(n, Q)`` means and ``(n, Q, Q)`` covariances (one context at a time; the
        covariance across contexts is not needed by the policy).
        """
        u = torch.tensor(self.contexts.to_unit(np.atleast_2d(theta)), dtype=DTYPE).unsqueeze(-2)
        with torch.no_grad(), exact():
            mean = self.model.posterior(u).mean.squeeze(-2).numpy()
            cov = joint_covariance(self.model, u).numpy()
        std = self.model.outcome_transform.stdvs.reshape(-1).numpy()
        w = self.variables.width
        return self.variables.low + mean * w, cov * np.outer(std * w, std * w)

    def _acquisition(self, sampling: str, seed: int) -> AcquisitionFunction:
        if sampling == "ipv":
            return self.ipv_acquisition(seed)
        return {"logdet": PosteriorLogDet, "trace": PosteriorTrace}[sampling](self.model)

    def ipv_acquisition(self, seed: int, n_points: int = IPV_MC_POINTS) -> PosteriorIPV:
        """``ipv`` over the context distribution, integrated on ``n_points`` scrambled Sobol
        points drawn from ``seed`` and mapped through its inverse CDF (see
        :class:`PosteriorIPV`)."""
        if self.q > 1 and self.outputs != "independent":
            raise ValueError(f"ipv needs independent outputs (not {self.outputs!r})")
        mc = torch.tensor(self.distribution.from_uniform(sobol(self.contexts.dim, n_points,
                                                               seed)), dtype=DTYPE)
        return PosteriorIPV(self.model, mc)

    def next_context(self, sampling: str, seed: int, num_restarts: int = 10,
                     raw_samples: int = 512) -> np.ndarray:
        """``argmax_θ log det Σ_s(θ)`` (eq. 9), ``tr Σ_s(θ)`` or the negative integrated
        variance (``ipv``), by multi-start L-BFGS-B."""
        d = self.contexts.dim
        bounds = torch.stack([torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)])
        with torch_seed(seed), exact():
            cand, _ = optimize_acqf(self._acquisition(sampling, seed), bounds=bounds, q=1,
                                    num_restarts=num_restarts, raw_samples=raw_samples)
        return self.contexts.clip(self.contexts.from_unit(cand.detach().numpy()[0]))

    def criterion(self, sampling: str, theta: np.ndarray, seed: int = 0) -> np.ndarray:
        """The sampling criterion at contexts ``(n, d_θ)`` in actual units (``seed``: the
        integration points of ``ipv``)."""
        acq = self._acquisition(sampling, seed)
        u = torch.tensor(self.contexts.to_unit(np.atleast_2d(theta)), dtype=DTYPE).unsqueeze(-2)
        with torch.no_grad(), exact():
            return acq(u).numpy()

    # -- export ----------------------------------------------------------------------------
    def export(self, *, version: int = 0, study_id: str | None = None) -> dict[str, Any]:
        """The artifact of the numpy :class:`~ctxcore.policy.Policy` of this fitted model.

        The weights are computed here in numpy from the fitted hyperparameters (not copied
        from torch's caches), with the kernel code the policy uses, so the torch/numpy
        agreement test checks two computations of eq. (3).
        """
        model = self.model
        if isinstance(model, SingleTaskGP) and (model.num_outputs > 1 or self.noise != "learned"):
            return self._export_independent(version=version, study_id=study_id)
        if isinstance(model, LMCGP):
            return self._export_lmc(version=version, study_id=study_id)
        with torch.no_grad():
            if isinstance(model, SingleTaskGP):
                data_k = model.covar_module.base_kernel
                B = model.covar_module.outputscale.reshape(1, 1).numpy()
                means = np.array([float(model.mean_module.constant)])
                Y = model.train_targets.numpy().reshape(-1, 1)
                noise = model.likelihood.noise.reshape(-1).numpy()
            else:
                data_k = model.covar_module.data_covar_module
                B = model.covar_module.task_covar_module.covar_matrix.to_dense().numpy()
                means = np.array([float(m.constant) for m in model.mean_module.base_means])
                Y = model.train_targets.numpy()
                noise = model.likelihood.task_noises.reshape(-1).numpy()
            X = model.train_inputs[0].numpy()
            if isinstance(data_k, DeepKernel):
                layers = [{"weight": m.weight.numpy().tolist(), "bias": m.bias.numpy().tolist()}
                          for m in data_k.feature_extractor if isinstance(m, torch.nn.Linear)]
                kernel = {"type": "dkl", "layers": layers,
                          "lengthscale": data_k.base.lengthscale.reshape(-1).numpy().tolist()}
            else:
                kernel = {"type": self.kernel,
                          "lengthscale": data_k.lengthscale.reshape(-1).numpy().tolist()}
            tf = model.outcome_transform
            y_mean = tf.means.reshape(-1).numpy()
            y_std = tf.stdvs.reshape(-1).numpy()
        art: dict[str, Any] = {
            "format": POLICY_FORMAT, "study_id": study_id, "version": version,
            "contexts": self.contexts.to_list(), "variables": self.variables.to_list(),
            "model": "single" if B.shape[0] == 1 else "icm", "kernel": kernel,
            "B": B.tolist(), "noise": noise.tolist(), "mean_constant": means.tolist(),
            "y_mean": y_mean.tolist(), "y_std": y_std.tolist(), "train_x": X.tolist(),
        }
        # K from the artifact's own numbers, as the policy computes it (a list round-trips)
        mlp = [(np.asarray(layer["weight"], float), np.asarray(layer["bias"], float))
               for layer in kernel.get("layers", [])]
        x = np.asarray(art["train_x"], float)
        f = mlp_features(mlp, x) * (1.0 / np.asarray(kernel["lengthscale"], float).reshape(-1))
        K = kernel_values("rbf" if kernel["type"] == "dkl" else kernel["type"],
                          scaled_distances(f, f))
        A = np.kron(K, B) + np.kron(np.eye(len(K)), np.diag(noise))
        L = np.linalg.cholesky(A)
        Linv = np.linalg.solve(L, np.eye(len(A)))
        alpha = Linv.T @ (Linv @ (Y - means).reshape(-1))
        art["weights"] = (alpha.reshape(len(X), -1) @ B).tolist()
        art["chol_inv"] = Linv.tolist()
        art["solutions"] = self.solution_pairs()
        return art

    def solution_pairs(self) -> dict[str, Any]:
        """The artifact's ``solutions``: the data ``(θ_j, z*_j)`` in actual units."""
        return {"contexts": self.contexts.from_unit(np.array(self.thetas)).tolist(),
                "variables": self.variables.from_unit(np.array(self.zs)).tolist()}

    def _export_independent(self, *, version: int, study_id: str | None) -> dict[str, Any]:
        """The artifact of independent outputs: per output ``q`` its lengthscales, outputscale
        ``s_q`` (the diagonal of ``B``), noise, weights ``(s_q K_q + σ_q² I)⁻¹ (y_q − m_q)``
        and the inverse Cholesky factor of that matrix, computed in numpy from the
        hyperparameters."""
        model = self.model
        with torch.no_grad():
            ls = model.covar_module.base_kernel.lengthscale.reshape(self.q, -1).numpy()
            s = model.covar_module.outputscale.reshape(-1).numpy()
            X = model.train_inputs[0]
            X = (X[0] if X.dim() == 3 else X).numpy()  # Q copies of the contexts, or one
            # learned (one per output) or given (one per solution and output)
            noise = np.broadcast_to(model.likelihood.noise.reshape(self.q, -1).numpy(),
                                    (self.q, len(X)))
            means = model.mean_module.constant.reshape(-1).numpy()
            Y = model.train_targets.reshape(self.q, -1).numpy()
            tf = model.outcome_transform
            y_mean = tf.means.reshape(-1).numpy()
            y_std = tf.stdvs.reshape(-1).numpy()
        f = X[None, :, :] / ls[:, None, :]
        K = kernel_values(self.kernel, scaled_distances(f, f)) * s[:, None, None]
        A = K + noise[:, :, None] * np.eye(len(X))
        Linv = np.linalg.inv(np.linalg.cholesky(A))
        alpha = np.einsum("qji,qjk,qk->qi", Linv, Linv, Y - means[:, None])
        return {
            "format": POLICY_FORMAT, "study_id": study_id, "version": version,
            "contexts": self.contexts.to_list(), "variables": self.variables.to_list(),
            "model": "independent", "kernel": {"type": self.kernel, "lengthscale": ls.tolist()},
            "B": np.diag(s).tolist(), "noise": noise.tolist(), "mean_constant": means.tolist(),
            "y_mean": y_mean.tolist(), "y_std": y_std.tolist(), "train_x": X.tolist(),
            "weights": alpha.T.tolist(), "chol_inv": Linv.tolist(),
            "solutions": self.solution_pairs(),
        }

    def _export_lmc(self, *, version: int, study_id: str | None) -> dict[str, Any]:
        """The artifact of the LMC: per component ``c`` its lengthscales and ``B_c``; weights
        ``α B_c`` per component with ``α = A⁻¹ (Y − m)``, ``A = Σ_c K_c ⊗ B_c + I ⊗ D``
        (data-major, GPyTorch's order), and the inverse Cholesky factor of ``A``, computed in
        numpy from the hyperparameters. ``B`` is ``Σ_c B_c``, the prior covariance."""
        model = self.model
        with torch.no_grad():
            ls_t, B_t = model.components()
            ls, Bc = ls_t.numpy(), B_t.numpy()
            noise = model.likelihood.task_noises.reshape(-1).numpy()
            means = np.array([float(m.constant) for m in model.mean_module.base_means])
            X = model.train_inputs[0].numpy()
            Y = model.train_targets.numpy()
            tf = model.outcome_transform
            y_mean = tf.means.reshape(-1).numpy()
            y_std = tf.stdvs.reshape(-1).numpy()
        f = X[None, :, :] / ls[:, None, :]
        K = kernel_values(self.kernel, scaled_distances(f, f))  # (C, N, N)
        A = sum(np.kron(K[c], Bc[c]) for c in range(len(Bc))) + np.kron(np.eye(len(X)),
                                                                         np.diag(noise))
        Linv = np.linalg.inv(np.linalg.cholesky(A))
        alpha = (Linv.T @ (Linv @ (Y - means).reshape(-1))).reshape(len(X), -1)
        return {
            "format": POLICY_FORMAT, "study_id": study_id, "version": version,
            "contexts": self.contexts.to_list(), "variables": self.variables.to_list(),
            "model": "lmc", "kernel": {"type": self.kernel, "lengthscale": ls.tolist()},
            "B": Bc.sum(0).tolist(), "B_components": Bc.tolist(), "noise": noise.tolist(),
            "mean_constant": means.tolist(), "y_mean": y_mean.tolist(),
            "y_std": y_std.tolist(), "train_x": X.tolist(),
            "weights": (alpha[None] @ Bc).tolist(), "chol_inv": Linv.tolist(),
            "solutions": self.solution_pairs(),
        }
