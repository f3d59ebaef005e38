"""The surrogate's posterior mean ``μ_o(z, θ)`` in closed form (numpy) and its argmax in ``z``.

:class:`SurrogateMean` evaluates the mean of a fitted :class:`~ctxcore.models.surrogate.Surrogate`
and its gradient in ``z`` with numpy alone (the kernel of :func:`ctxcore.policy.kernel_values`);
:class:`MeanArgmax` is the per-step ``θ̂ ↦ argmax_z μ_o(z, θ̂)`` of the Table II protocol's
adaptive #2 controller (``ctxcore.objectives.cav.table2``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from ctxcore.policy import kernel_values
from ctxcore.seeding import derive

_ROOT3, _ROOT5 = math.sqrt(3.0), math.sqrt(5.0)


def _dk_over_d(kind: str, d: np.ndarray) -> np.ndarray:
    """``k'(d) / d`` of :func:`~ctxcore.policy.kernel_values` (finite at 0), so that
    ``∂k/∂z = k'(d)/d · (z − z_i)/ℓ²``."""
    if kind == "matern32":
        return -3.0 * np.exp(-_ROOT3 * d)
    if kind == "matern52":
        return -(5.0 / 3.0) * (1.0 + _ROOT5 * d) * np.exp(-_ROOT5 * d)
    return -np.exp(-0.5 * d * d)


class SurrogateMean:
    """The posterior mean ``μ_o(z, θ)`` of a fitted :class:`~ctxcore.models.surrogate.Surrogate`
    in closed form, numpy only, with its gradient in ``z``.

    ``μ_o = m_y + s_y (c + Σ_i α_i s² κ_z(z, z_i) κ_θ(θ, θ_i))`` with ``α = (K + σ²I)⁻¹(y − c)``
    computed once from the model's hyperparameters (``m_y, s_y`` the outcome standardization;
    values are those of the warped ``sign·J`` the GP models). With θ fixed the ``κ_θ`` factor is
    one weight per training point, so a query costs one ``N``-term sum: microseconds, where a
    BoTorch posterior call with autograd costs milliseconds.
    """

    def __init__(self, surrogate: Any) -> None:
        import torch

        from ctxcore.models.common import exact

        model = surrogate.model
        self.surrogate = surrogate
        self.dz = surrogate.dz
        self.kernel = surrogate.kernel
        with torch.no_grad(), exact():
            X = model.train_inputs[0]
            K = model.covar_module(X).to_dense().numpy()
            # one learned variance, or one per point (surrogate.noise: known)
            noise = np.broadcast_to(model.likelihood.noise.reshape(-1).numpy(), X.shape[:1])
            y = model.train_targets.numpy()
            c = float(model.mean_module.constant)
            kz, kt = model.covar_module.base_kernel.kernels
            self._ls_z = kz.lengthscale.reshape(-1).numpy().copy()
            self._ls_t = kt.lengthscale.reshape(-1).numpy().copy()
            s2 = float(model.covar_module.outputscale)
            tf = model.outcome_transform
            self._y_mean = float(tf.means.reshape(-1)[0])
            self._y_std = float(tf.stdvs.reshape(-1)[0])
        L = np.linalg.cholesky(K + np.diag(noise))
        self._alpha = s2 * np.linalg.solve(L.T, np.linalg.solve(L, y - c))
        self._c = c
        self._Z = X.numpy()[:, : self.dz].copy()
        self._T = X.numpy()[:, self.dz:].copy()

    def weights(self, theta: np.ndarray) -> np.ndarray:
        """``α_i κ_θ(θ, θ_i)``: the θ-dependent factor of every training point (actual θ)."""
        tu = self.surrogate.contexts.to_unit(np.asarray(theta, float))
        d = np.sqrt((((self._T - tu) / self._ls_t) ** 2).sum(-1))
        return self._alpha * kernel_values(self.kernel, d)

    def kernel_z(self, zu: np.ndarray) -> np.ndarray:
        """``κ_z(z, z_i)`` ``(n, N)`` at unit-cube ``z`` rows ``(n, d_z)``: independent of θ, so
        a fixed design's matrix is computed once (:class:`MeanArgmax`)."""
        diff = (np.atleast_2d(zu)[:, None, :] - self._Z[None]) / self._ls_z
        d = np.sqrt((diff * diff).sum(-1))
        return kernel_values(self.kernel, d)

    def value_from_kernel(self, kz: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``μ_o`` at the rows of a :meth:`kernel_z` matrix for θ-weights ``w``."""
        return self._y_mean + self._y_std * (self._c + kz @ w)

    def value(self, zu: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``μ_o`` at unit-cube ``z`` rows ``(n, d_z)`` for θ-weights ``w``."""
        return self.value_from_kernel(self.kernel_z(zu), w)

    def value_grad(self, zu: np.ndarray, w: np.ndarray) -> tuple[float, np.ndarray]:
        """``μ_o`` and ``∂μ_o/∂z_unit`` at one unit-cube ``z``."""
        diff = (zu[None, :] - self._Z) / self._ls_z
        d = np.sqrt((diff * diff).sum(-1))
        f = self._y_mean + self._y_std * (self._c + kernel_values(self.kernel, d) @ w)
        g = self._y_std * ((_dk_over_d(self.kernel, d) * w) @ (diff / self._ls_z))
        return float(f), g


class MeanArgmax:
    """``θ̂ ↦ argmax_z μ_o(z, θ̂)`` per control step (adaptive #2), made tractable honestly.

    ``μ_o`` is evaluated in closed form (:class:`SurrogateMean`). Rule:

    1. the first call of a run solves globally: ``μ_o`` on a dense design of ``z`` (a 41 × 41
       grid of the unit square when ``d_z ≤ 2``, else 2048 Sobol points) by one
       matrix-vector product (the design's ``κ_z`` matrix does not depend on θ and is built
       once), then L-BFGS-B (analytic gradient) from the best 3 design points;
    2. a later call whose ``θ̂`` is within ``tol`` (max-norm, log10 units; default 1e-3) of the
       ``θ̂`` of the last solve returns the last ``z``. The IRL estimate of the simulated HDV is
       exact once its window is informative; after that it moves by < 1e-3 (floating-point
       noise of the least squares) on almost every step, so this rule re-solves 1–3 times a
       run; ``tol = 0`` re-solves on every change (~0.97 solves per step);
    3. otherwise it re-solves: L-BFGS-B warm-started from the previous ``z`` and from the best
       design point (so a jump of ``θ̂`` into another basin is still seen), keeping the better.

    ``μ_o`` models the (possibly warped, standardized) ``sign·J``; both maps are monotone, so
    its argmax is the argmax of the modelled performance. Tests compare with
    ``Surrogate.mean_argmax`` (BoTorch, multi-start L-BFGS-B).
    """

    def __init__(self, surrogate: Any, *, tol: float = 1e-3, seed: int = 0,
                 maxiter: int = 100) -> None:
        self.mean = SurrogateMean(surrogate)
        self.variables = surrogate.variables
        self.tol = float(tol)
        self.maxiter = int(maxiter)
        self.seed = int(seed)
        dz = surrogate.dz
        if dz <= 2:
            axes = np.meshgrid(*[np.linspace(0.0, 1.0, 41)] * dz, indexing="ij")
            self._design = np.stack([a.ravel() for a in axes], axis=-1)
        else:
            from scipy.stats import qmc

            self._design = qmc.Sobol(dz, scramble=True, seed=derive(seed, "a2-design")).random(
                2048)
        # κ_z of the design does not depend on θ: one (n_design, N) matrix, so a solve scores
        # the design by one matrix-vector product instead of rebuilding the distances
        self._design_k = self.mean.kernel_z(self._design)
        self.reset()

    def reset(self) -> None:
        """Forget the previous run (its warm start) and clear the step timings."""
        self._z: np.ndarray | None = None
        self._theta: np.ndarray | None = None
        self.step_ms: list[float] = []
        self.solve_ms: list[float] = []
        self.solves = 0
        self.full_solves = 0

    def solve(self, theta: np.ndarray, warm: np.ndarray | None = None) -> np.ndarray:
        """``argmax_z μ_o(z, θ)`` (actual units): global when ``warm`` is None, else warm."""
        from scipy.optimize import minimize

        w = self.mean.weights(theta)
        scores = self.mean.value_from_kernel(self._design_k, w)
        if warm is None:
            order = np.argsort(-scores)[:3]
            starts = [self._design[i] for i in order]
        else:
            starts = [self.variables.to_unit(warm), self._design[int(np.argmax(scores))]]

        def fun(zu: np.ndarray) -> tuple[float, np.ndarray]:
            f, g = self.mean.value_grad(zu, w)
            return -f, -g

        best_f, best_z = -math.inf, starts[0]
        for s0 in starts:
            res = minimize(fun, np.clip(s0, 0.0, 1.0), jac=True, method="L-BFGS-B",
                           bounds=[(0.0, 1.0)] * len(s0), options={"maxiter": self.maxiter})
            if -float(res.fun) > best_f:
                best_f, best_z = -float(res.fun), np.clip(res.x, 0.0, 1.0)
        return self.variables.clip(self.variables.from_unit(best_z))

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        theta = np.asarray(theta, float).reshape(-1)
        if self._z is None:
            self._z = self.solve(theta)
            self.full_solves += 1
            solved = True
        elif self._theta is not None and np.max(np.abs(theta - self._theta)) <= self.tol:
            solved = False
        else:
            self._z = self.solve(theta, warm=self._z)
            solved = True
        if solved:
            self._theta = theta.copy()
            self.solves += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.step_ms.append(ms)
        if solved:
            self.solve_ms.append(ms)
        return self._z.copy()
