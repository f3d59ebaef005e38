"""Kernel builders shared by the surrogate and the solution model.

Inputs are always normalized to the unit cube before they reach a kernel; lengthscale priors are
BoTorch's dimension-scaled log-normal (Hvarfner et al. 2024), the default of ``SingleTaskGP``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from gpytorch.constraints import GreaterThan
from gpytorch.kernels import Kernel, MaternKernel, RBFKernel, ScaleKernel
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
