"""The solution model ``GP_s(θ) → z*`` and the context-sampling criteria (paper §III-C).

One output: a ``SingleTaskGP``. Several outputs: BoTorch's ``KroneckerMultiTaskGP``, the ICM
kernel ``B ⊗ K`` (paper eq. 2–3) with ``B = W Wᵀ + diag(v)`` of full rank, learned, and a
learned noise variance per output (eq. 3 has one shared ``σ_n²``; outputs of different
precision are common, e.g. one controller weight pinned down and another barely identifiable).
The base kernel ``K`` is Matérn 3/2, RBF, or a deep kernel
(an MLP with three hidden layers of 64 units feeding an RBF, trained jointly with Adam).

Inputs are the contexts normalized to the unit cube; outputs are ``z*`` normalized to the unit
cube of the variables, then standardized per output.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from botorch.acquisition import AcquisitionFunction
from botorch.models import KroneckerMultiTaskGP, SingleTaskGP
from botorch.models.model import Model
from botorch.models.transforms.outcome import Standardize
from botorch.optim import optimize_acqf
from botorch.utils.transforms import t_batch_mode_transform
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import MultitaskGaussianLikelihood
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
from ctxcore.seeding import torch_seed
from ctxcore.space import Box

#: Jitter added to predictive covariances before taking their log-determinant.
LOGDET_JITTER = 1e-10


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
    with exact():
        mvn = model(X)
    cov = mvn.covariance_matrix
    q = cov.shape[-1] // X.shape[-2]
    return cov.reshape(*X.shape[:-2], q, q)


def observation_noise(model: Model) -> Tensor:
    """The ``Q`` per-output noise variances of a solution model (standardized units)."""
    lik = model.likelihood
    noise = lik.task_noises if hasattr(lik, "task_noises") else lik.noise
    return noise.reshape(-1)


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


class SolutionModel(HyperparameterBacked):
    """Data ``(θ_j, z*_j)`` of the outer loop and the GP fitted to them."""

    def __init__(self, contexts: Box, variables: Box, *, kernel: str = "matern32",
                 dkl_steps: int = 300, dkl_lr: float = 0.01) -> None:
        self.contexts = contexts
        self.variables = variables
        self.kernel = kernel
        self.dkl_steps = dkl_steps
        self.dkl_lr = dkl_lr
        self.thetas: list[np.ndarray] = []  # unit cube
        self.zs: list[np.ndarray] = []  # unit cube of the variables
        self.params: Params | None = None
        self._model: Model | None = None

    @property
    def n(self) -> int:
        return len(self.thetas)

    @property
    def q(self) -> int:
        return self.variables.dim

    def add(self, theta: np.ndarray, z_star: np.ndarray) -> None:
        """Add one solution pair in actual units."""
        self.thetas.append(self.contexts.to_unit(theta))
        self.zs.append(self.variables.to_unit(z_star))
        self._model = None

    def _data_kernel(self) -> Kernel:
        d = self.contexts.dim
        if self.kernel == "dkl":
            return DeepKernel(d)
        return base_kernel(self.kernel, None, d)

    def _new_model(self, X: Tensor, Y: Tensor) -> Model:
        kernel = self._data_kernel()
        if self.q == 1:
            return SingleTaskGP(X, Y, covar_module=scaled(kernel),
                                outcome_transform=Standardize(m=1))
        noise_prior = LogNormalPrior(loc=-4.0, scale=1.0)
        likelihood = MultitaskGaussianLikelihood(
            num_tasks=self.q, rank=0, has_global_noise=False, noise_prior=noise_prior,
            noise_constraint=GreaterThan(1e-6, transform=None, initial_value=noise_prior.mode),
        )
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

    def next_context(self, sampling: str, seed: int, num_restarts: int = 10,
                     raw_samples: int = 512) -> np.ndarray:
        """``argmax_θ log det Σ_s(θ)`` (eq. 9) or ``tr Σ_s(θ)``, multi-start L-BFGS-B."""
        acq_cls = {"logdet": PosteriorLogDet, "trace": PosteriorTrace}[sampling]
        d = self.contexts.dim
        bounds = torch.stack([torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)])
        with torch_seed(seed), exact():
            cand, _ = optimize_acqf(acq_cls(self.model), bounds=bounds, q=1,
                                    num_restarts=num_restarts, raw_samples=raw_samples)
        return self.contexts.clip(self.contexts.from_unit(cand.detach().numpy()[0]))

    def criterion(self, sampling: str, theta: np.ndarray) -> np.ndarray:
        """The sampling criterion at contexts ``(n, d_θ)`` in actual units."""
        acq = {"logdet": PosteriorLogDet, "trace": PosteriorTrace}[sampling](self.model)
        u = torch.tensor(self.contexts.to_unit(np.atleast_2d(theta)), dtype=DTYPE).unsqueeze(-2)
        with torch.no_grad(), exact():
            return acq(u).numpy()

    # -- export ----------------------------------------------------------------------------
    def export(self) -> dict[str, Any]:
        """The artifact of the numpy :class:`~ctxcore.policy.Policy` (version 0, no study id)."""
        from ctxcore.policy import export_solution_model

        return export_solution_model(self)
