"""Helpers shared by the GP models: hyperparameter state, fitting, dtype."""

from __future__ import annotations

import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from functools import partial
from typing import Any

import gpytorch
import torch
from botorch.exceptions.warnings import OptimizationWarning
from botorch.fit import fit_gpytorch_mll
from botorch.optim.fit import fit_gpytorch_mll_torch
from gpytorch.distributions import MultitaskMultivariateNormal, MultivariateNormal
from gpytorch.mlls import ExactMarginalLogLikelihood
from linear_operator.operators import DenseLinearOperator
from linear_operator.utils.cholesky import psd_safe_cholesky
from linear_operator.utils.warnings import NumericalWarning

from ctxcore.config import settings
from ctxcore.models.kernels import TrainCovariance
from ctxcore.seeding import TORCH_STATE_LOCK, torch_seed

DTYPE = torch.float64

#: JSON-able hyperparameters: raw parameter name → nested list of floats.
Params = dict[str, Any]


def torch_threads() -> int:
    """Intra-op threads for model work: ``CoreSettings.torch_threads`` (``CTX_TORCH_THREADS``)."""
    return max(1, settings().torch_threads)


@contextmanager
def exact() -> Iterator[None]:
    """Exact linear algebra (Cholesky) at every size, on :func:`torch_threads` threads.

    Our GPs hold at most a few thousand points, where Cholesky is fast, exact and deterministic;
    GPyTorch would otherwise switch to iterative solvers above 800 points.
    """
    with TORCH_STATE_LOCK:
        before = torch.get_num_threads()
        torch.set_num_threads(torch_threads())
        try:
            with float64(), gpytorch.settings.fast_computations(False, False, False), \
                    gpytorch.settings.max_cholesky_size(10**7), warnings.catch_warnings():
                # A multi-start restart that ends abnormally is retried by BoTorch itself; its
                # warnings would only break a progress bar.
                warnings.filterwarnings("ignore", category=OptimizationWarning)
                warnings.filterwarnings("ignore", message="Optimization failed",
                                        category=RuntimeWarning)
                # constrained NEI before any feasible point: it is still the acquisition we want
                warnings.filterwarnings("ignore",
                                        message="When all training points are infeasible")
                # qLogNEI's baseline (every evaluated z placed at θ: many close points) has a
                # joint posterior that is p.s.d. only to rounding, and linear_operator's first
                # jitter (1e-8) is the remedy; its warning, once per acquisition, broke `ctx
                # run`'s progress display (164 times in a cav.yaml study). Larger jitters,
                # a sign of a real conditioning problem, still warn.
                warnings.filterwarnings("ignore", category=NumericalWarning,
                                        message=r"A not p\.d\., added jitter of 1\.0e-08 ")
                yield
        finally:
            torch.set_num_threads(before)


@contextmanager
def float64() -> Iterator[None]:
    """torch's default dtype float64 for the block, whatever the caller's default.

    BoTorch and GPyTorch create tensors in the default dtype (raw samples, random initial
    factors); a caller at float32 would otherwise get other rounding, hence other requests.
    """
    with TORCH_STATE_LOCK:
        before = torch.get_default_dtype()
        torch.set_default_dtype(torch.float64)
        try:
            yield
        finally:
            torch.set_default_dtype(before)


def get_params(model: torch.nn.Module) -> Params:
    """Every raw parameter of ``model`` as nested lists (exact float64 round trip through JSON)."""
    return {name: p.detach().cpu().tolist() for name, p in model.named_parameters()}


def set_params(model: torch.nn.Module, params: Params) -> None:
    """Load :func:`get_params` output into a model of the same structure (the warm start)."""
    own = dict(model.named_parameters())
    missing = set(own) - set(params)
    if missing:
        raise ValueError(f"hyperparameter state lacks {sorted(missing)}")
    with torch.no_grad():
        for name, p in own.items():
            p.copy_(torch.as_tensor(params[name], dtype=p.dtype))


class _GaussianLogDensity(torch.autograd.Function):
    """``log N(r; 0, K)`` for dense ``K`` (batched over leading dims) with the closed-form
    gradients ``∂/∂K = ½(αα^T − K^{-1})`` and ``∂/∂r = −α``, ``α = K^{-1} r``.

    Written by hand because no library offers it: GPyTorch's exact path differentiates through
    ``torch.linalg.cholesky`` and the triangular solves, whose backward costs two more n × n
    triangular solves plus copies; at n = 600 (the paper study's GP_o) that made one
    likelihood evaluation 100 ms against 56 ms here (``tests/test_models.py`` checks the value
    and the gradients against GPyTorch's). The factorization is linear_operator's
    ``psd_safe_cholesky``, the one GPyTorch uses, jitter on failure included.
    """

    @staticmethod
    def forward(ctx: Any, r: torch.Tensor, K: torch.Tensor) -> torch.Tensor:  # noqa: N803
        L = psd_safe_cholesky(K)  # noqa: N806
        alpha = torch.cholesky_solve(r.unsqueeze(-1), L).squeeze(-1)
        ctx.save_for_backward(L, alpha)
        half_logdet = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
        return -0.5 * (r * alpha).sum(-1) - half_logdet - 0.5 * r.shape[-1] * math.log(2 * math.pi)

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        L, alpha = ctx.saved_tensors  # noqa: N806
        g_k = g[..., None, None]
        grad_K = 0.5 * g_k * (alpha.unsqueeze(-1) * alpha.unsqueeze(-2)  # noqa: N806
                              - torch.cholesky_inverse(L))
        return -g[..., None] * alpha, grad_K


class CholeskyMarginalLogLikelihood(ExactMarginalLogLikelihood):
    """GPyTorch's exact marginal likelihood, its Gaussian term by :class:`_GaussianLogDensity`.

    Same value, same priors and added terms; only the gradient's linear algebra differs. The
    kernel matrix of a supported kernel (:class:`~ctxcore.models.kernels.TrainCovariance`: the
    surrogate's product kernel, the solution model's scaled kernel) is computed with closed-form
    lengthscale gradients from squared differences kept for the whole fit.
    Multi-task outputs and NaN masking keep GPyTorch's own path.
    """

    def __init__(self, likelihood: Any, model: Any) -> None:
        super().__init__(likelihood, model)
        self._train_covariance = TrainCovariance()

    def forward(self, function_dist: Any, target: torch.Tensor, *params: Any,
                **kwargs: Any) -> torch.Tensor:
        if (not isinstance(function_dist, MultivariateNormal)
                or isinstance(function_dist, MultitaskMultivariateNormal)
                or gpytorch.settings.observation_nan_policy.value() != "ignore"):
            return super().forward(function_dist, target, *params, **kwargs)
        K = self._train_covariance(function_dist.lazy_covariance_matrix)  # noqa: N806
        if K is not None:  # as an operator: a plain tensor would be factorized on the spot
            function_dist = MultivariateNormal(function_dist.mean, DenseLinearOperator(K))
        output = self.likelihood(function_dist, *params, **kwargs)
        res = _GaussianLogDensity.apply(target - output.mean, output.covariance_matrix)
        res = self._add_other_terms(res, params)
        return res.div_(function_dist.event_shape.numel())


def fit_exact(model: torch.nn.Module, seed: int, maxiter: int = 200) -> None:
    """Fit hyperparameters by maximizing the exact marginal likelihood with L-BFGS-B.

    ``fit_gpytorch_mll`` starts from the model's current parameters (the warm start) and, when a
    fit fails, retries from prior samples drawn from torch's generator, which is seeded here.
    """
    mll = CholeskyMarginalLogLikelihood(model.likelihood, model)
    with torch_seed(seed), exact(), warnings.catch_warnings():
        warnings.simplefilter("ignore", OptimizationWarning)
        warnings.simplefilter("ignore", NumericalWarning)
        fit_gpytorch_mll(mll, optimizer_kwargs={"options": {"maxiter": maxiter}})
    model.eval()


def fit_adam(model: torch.nn.Module, seed: int, steps: int, lr: float) -> None:
    """Fit every parameter (network weights included) with Adam on the exact marginal likelihood.

    BoTorch's ``fit_gpytorch_mll_torch`` runs exactly ``steps`` Adam steps (no early stop: its
    default ``ExpMAStoppingCriterion`` would make the step count depend on the data) and
    clamps each constrained parameter into its bounds after every step, so a noise whose
    constraint has no transform cannot step below its floor.
    """
    mll = CholeskyMarginalLogLikelihood(model.likelihood, model)
    mll.train()
    with torch_seed(seed), exact():
        fit_gpytorch_mll_torch(mll, step_limit=steps, stopping_criterion=None,
                               optimizer=partial(torch.optim.Adam, lr=lr))
    model.eval()


class HyperparameterBacked(ABC):
    """Data plus JSON-able hyperparameters, the torch model rebuilt from them when needed.

    Queries always use a model rebuilt from the stored params, exactly as a resumed study does,
    so an uninterrupted and a resumed study compute the same numbers. Subclasses define
    :meth:`_build` (construct from data, load ``params`` when set) and may override
    :meth:`_train`.
    """

    params: Params | None = None
    _model: Any = None

    @abstractmethod
    def _build(self, init_seed: int | None = None) -> Any:
        """The torch model on the current data, with ``params`` loaded when set (else built
        from ``init_seed``)."""

    def _train(self, model: Any, seed: int) -> None:
        fit_exact(model, seed)

    def fit(self, seed: int) -> Params:
        """Refit, warm-started from the previous params when there are some; returns them."""
        params = self.prepare_fit(seed)()
        self.load(params)
        return params

    def prepare_fit(self, seed: int) -> Callable[[], Params]:
        """:meth:`fit` in two halves: the model is built now, on the data and warm start as
        they are; the returned call trains it and returns its params without adopting them
        (:meth:`load` does). The call may run later, on another thread: data added in between
        do not reach it."""
        model = self._build(init_seed=seed)

        def train() -> Params:
            self._train(model, seed)
            return get_params(model)
        return train

    def load(self, params: Params | None) -> None:
        """Adopt stored hyperparameters without fitting (resuming a study)."""
        self.params = params
        self._model = None

    @property
    def model(self) -> Any:
        if self._model is None:
            self._model = self._build()
        return self._model
