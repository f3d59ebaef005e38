"""Kernel builders shared by the surrogate and the solution model.

Inputs are always normalized to the unit cube before they reach a kernel; lengthscale priors are
BoTorch's dimension-scaled log-normal (Hvarfner et al. 2024), the default of ``SingleTaskGP``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel, MaternKernel, ProductKernel, RBFKernel, ScaleKernel
from gpytorch.priors import LogNormalPrior
from torch import nn

KERNEL_NAMES = ("matern32", "matern52", "rbf")


def _lengthscale_prior(total_dims: int) -> LogNormalPrior:
    return LogNormalPrior(loc=math.sqrt(2.0) + 0.5 * math.log(total_dims), scale=math.sqrt(3.0))


def base_kernel(
    name: str, dims: Sequence[int] | None, n_dims: int, total_dims: int | None = None,
    batch_shape: torch.Size = torch.Size(),
) -> Kernel:
    """An unscaled ARD kernel ``matern32 | matern52 | rbf`` over ``dims`` (all dims when None);
    ``batch_shape`` gives independent hyperparameters per batch member (one per output)."""
    total = total_dims or n_dims
    kwargs = {
        "ard_num_dims": n_dims, "batch_shape": batch_shape,
        "active_dims": None if dims is None else tuple(dims),
        "lengthscale_prior": _lengthscale_prior(total),
        "lengthscale_constraint": GreaterThan(2.5e-2, transform=None,
                                              initial_value=_lengthscale_prior(total).mode),
    }
    if name == "matern32":
        return MaternKernel(nu=1.5, **kwargs)
    if name == "matern52":
        return MaternKernel(nu=2.5, **kwargs)
    if name == "rbf":
        return RBFKernel(**kwargs)
    raise ValueError(f"unknown kernel {name!r}; choose one of {KERNEL_NAMES}")


def scaled(kernel: Kernel, batch_shape: torch.Size = torch.Size()) -> ScaleKernel:
    """``s² · kernel`` with ``s² ≥ 0.05`` (outputs are standardized, so ``s² ≈ 1`` is typical).

    Without a floor a fit on near-constant data drives ``s²`` to ~1e-11 through the softplus,
    where its gradient vanishes, and every warm-started fit after it stays stuck there.
    """
    return ScaleKernel(kernel, batch_shape=batch_shape,
                       outputscale_constraint=GreaterThan(0.05, transform=None,
                                                          initial_value=1.0))


def product_kernel(name: str, d_z: int, d_theta: int) -> ScaleKernel:
    """``s² · κ_z(z, z') · κ_θ(θ, θ')`` on inputs laid out ``[z, θ]`` (paper eq. 4)."""
    total = d_z + d_theta
    k_z = base_kernel(name, range(d_z), d_z, total)
    k_t = base_kernel(name, range(d_z, total), d_theta, total)
    return scaled(k_z * k_t)


class MLPFeatures(nn.Sequential):
    """The deep-kernel feature map ``π``: ``in → 64 → 64 → 64 → out`` with ReLU (paper §IV-A)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: Sequence[int] = (64, 64, 64)) -> None:
        layers: list[nn.Module] = []
        prev = in_dim
        for width in hidden:
            layers += [nn.Linear(prev, width), nn.ReLU()]
            prev = width
        layers.append(nn.Linear(prev, out_dim))
        super().__init__(*layers)


class DeepKernel(Kernel):
    """Deep kernel learning (Wilson et al. 2016): ``κ(π(x), π(x'))`` with an RBF base kernel.

    The network weights and the base kernel's lengthscales are trained jointly on the marginal
    likelihood.
    """

    has_lengthscale = False

    def __init__(self, in_dim: int, feature_dim: int | None = None) -> None:
        super().__init__()
        feature_dim = feature_dim or in_dim
        self.feature_extractor = MLPFeatures(in_dim, feature_dim).to(torch.float64)
        self.base = RBFKernel(ard_num_dims=feature_dim)

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, diag: bool = False,
                **params: object) -> torch.Tensor:
        f1 = self.feature_extractor(x1)
        f2 = f1 if x2 is x1 else self.feature_extractor(x2)
        return self.base.forward(f1, f2, diag=diag, **params)


# -- the training covariance with closed-form lengthscale gradients ------------------------------
#: Largest ``d · n²`` (float64 elements) for which a fit keeps the per-dimension squared
#: differences; larger fits (max_points up to 5,000) keep GPyTorch's own kernel evaluation.
MAX_SQ_DIFF_ELEMENTS = 25_000_000


def _radial(kind: str, r2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, float]:
    """``k(r)``, ``h`` and ``c`` with ``c · h = −k'(r)/r`` for a stationary kernel at squared
    scaled distance ``r2`` (overwritten), so that ``∂k/∂ℓ_d = c · h · Δ_d² / ℓ_d³``, finite at
    ``r = 0``. In-place where possible: each op is a pass over an n × n matrix."""
    if kind == "rbf":  # k = exp(−r²/2), k'(r) = −r k
        k = r2.mul_(-0.5).exp_()
        return k, k, 1.0
    r = r2.sqrt_()
    if kind == "matern32":  # k = (1 + √3 r) e^{−√3 r}, k'(r) = −3 r e^{−√3 r}
        e = torch.exp(r * -math.sqrt(3.0))
        return r.mul_(math.sqrt(3.0)).add_(1.0).mul_(e), e, 3.0
    # matern52: k = (1 + √5 r + 5r²/3) e^{−√5 r}, k'(r) = −(5/3) r (1 + √5 r) e^{−√5 r}
    e = torch.exp(r * -math.sqrt(5.0))
    h = (r * math.sqrt(5.0)).add_(1.0).mul_(e)
    return r.square_().mul_(e).mul_(5.0 / 3.0).add_(h), h, 5.0 / 3.0


class _ProductCovariance(torch.autograd.Function):
    """``s · Π_g k_g(r_g)``, ``r_g² = Σ_{d∈g} Δ_d² / ℓ_d²``, from fixed squared differences.

    Written by hand because GPyTorch differentiates an ARD kernel through its distance
    computation (centring, the quadratic expansion, the clamp, the square root) and through the
    product of the factors' lazy tensors: at n = 600 (the paper study's GP_o, a product of two
    Matérn-3/2 factors) that forward and backward took about 32 of the 56 ms of one likelihood
    evaluation. Within one fit the inputs are fixed, so the squared differences are computed
    once; the gradients are ``∂K/∂ℓ_d = s · Π_{h≠g} k_h · c_g h_g · Δ_d² / ℓ_d³`` (see
    :func:`_radial`) and ``∂K/∂s = Π_g k_g``. ``tests/test_models.py`` checks values and
    gradients against GPyTorch's.
    """

    @staticmethod
    def forward(ctx: Any, s: torch.Tensor, sq_diffs: tuple[torch.Tensor, ...],
                kinds: tuple[str, ...], *lengthscales: torch.Tensor) -> torch.Tensor:
        factors, slopes, scales = [], [], []
        for d2, kind, ls in zip(sq_diffs, kinds, lengthscales, strict=True):
            k, h, c = _radial(kind, torch.einsum("d,dij->ij", ls.pow(-2), d2))
            factors.append(k)
            slopes.append(h)
            scales.append(c)
        prod = factors[0]
        for k in factors[1:]:
            prod = prod * k
        ctx.sq_diffs, ctx.scales = sq_diffs, scales
        ctx.save_for_backward(s, prod, *factors, *slopes, *lengthscales)
        return s * prod

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        s, prod, *rest = ctx.saved_tensors
        m = len(ctx.sq_diffs)
        factors, slopes, lengthscales = rest[:m], rest[m:2 * m], rest[2 * m:]
        grad_s = torch.dot(grad.reshape(-1), prod.reshape(-1)).reshape(s.shape)
        grads = []
        for i, (d2, h, c, ls) in enumerate(zip(ctx.sq_diffs, slopes, ctx.scales, lengthscales,
                                                strict=True)):
            a = grad * h
            for j, k in enumerate(factors):  # the other factors, never a division by k_i
                if j != i:
                    a.mul_(k)
            grads.append(torch.einsum("dij,ij->d", d2, a) * (s * c) / ls.pow(3))
        return (grad_s, None, None, *grads)


def _kind(kernel: Kernel) -> str | None:
    if type(kernel) is RBFKernel:
        return "rbf"
    if type(kernel) is MaternKernel and kernel.nu in (1.5, 2.5):
        return "matern32" if kernel.nu == 1.5 else "matern52"
    return None


class TrainCovariance:
    """The dense training covariance ``K(X, X)`` of a supported kernel with the closed-form
    gradients of :class:`_ProductCovariance`, the squared differences cached across the
    likelihood evaluations of one fit.

    Supported: an unbatched RBF, Matérn-3/2 or Matérn-5/2 ARD kernel, a product of them, each
    over its own ``active_dims`` (the surrogate's ``κ_z · κ_θ``), either one optionally inside a
    ``ScaleKernel``. :meth:`__call__` returns ``None`` for anything else (deep kernels, batched
    outputs, multi-task kernels), which then keeps GPyTorch's own evaluation.
    """

    def __init__(self) -> None:
        self._x: torch.Tensor | None = None
        self._sq: dict[tuple[int, ...], torch.Tensor] = {}

    def _follow(self, x: torch.Tensor) -> None:
        """Drop the kept differences when the inputs are not those they were computed from."""
        if self._x is None or self._x.shape != x.shape or not torch.equal(self._x, x):
            self._x, self._sq = x.detach().clone(), {}

    def _sq_diffs(self, dims: tuple[int, ...]) -> torch.Tensor:
        assert self._x is not None
        if dims not in self._sq:
            xd = self._x[:, list(dims)]
            self._sq[dims] = (xd.T.unsqueeze(-1) - xd.T.unsqueeze(-2)).pow(2)  # d × n × n
        return self._sq[dims]

    def __call__(self, lazy: Any) -> torch.Tensor | None:
        from gpytorch.lazy import LazyEvaluatedKernelTensor

        if (not isinstance(lazy, LazyEvaluatedKernelTensor) or lazy.params
                or lazy.last_dim_is_batch):
            return None
        x, kernel = lazy.x1, lazy.kernel
        if x.dim() != 2 or not (lazy.x2 is x or torch.equal(lazy.x2, x)):
            return None
        s = torch.ones((), dtype=x.dtype)
        if type(kernel) is ScaleKernel:
            if kernel.batch_shape != torch.Size() or kernel.active_dims is not None:
                return None
            s, kernel = kernel.outputscale, kernel.base_kernel
        parts = list(kernel.kernels) if type(kernel) is ProductKernel else [kernel]
        if type(kernel) is ProductKernel and kernel.active_dims is not None:
            return None
        kinds, dims_of, lengthscales = [], [], []
        for part in parts:
            kind = _kind(part)
            if kind is None or part.batch_shape != torch.Size():
                return None
            dims = (tuple(range(x.shape[-1])) if part.active_dims is None
                    else tuple(int(d) for d in part.active_dims))
            if part.lengthscale.numel() != len(dims):
                return None
            kinds.append(kind)
            dims_of.append(dims)
            lengthscales.append(part.lengthscale.reshape(-1))
        if sum(len(d) for d in dims_of) * x.shape[0] ** 2 > MAX_SQ_DIFF_ELEMENTS:
            return None
        self._follow(x)
        sq = tuple(self._sq_diffs(d) for d in dims_of)
        return _ProductCovariance.apply(s, sq, tuple(kinds), *lengthscales)
