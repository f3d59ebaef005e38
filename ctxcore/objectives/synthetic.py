"""Synthetic contextual benchmark objectives with a known optimum ``z*(theta)``.

Every objective here is *minimized* and registered by name, for example
``ctxcore.objectives.get("synthetic.smooth", noise_sd=0.1)``. A built instance has

* ``__call__(z, theta, seed) -> {"value": f(z, theta) + eps, "noiseless": f(z, theta)}`` with
  ``eps ~ N(0, noise_sd**2)`` drawn from ``numpy.random.default_rng(seed)``;
* ``noiseless(z, theta)``: the true value, vectorized over rows;
* ``optimum(theta)``: the true minimizer over the variable box, for ``(d_t,)`` or ``(n, d_t)``;
* ``variables`` and ``contexts`` (:class:`~ctxcore.space.Box`) and ``sense = "minimize"``.

======================== ===== ===== ==========================================================
name                     d_z   d_t   f(z, theta)
======================== ===== ===== ==========================================================
synthetic.smooth         3     2     (z1-(2t1+3t2))^2 + (z2-(4t1-t2))^2 + (z3-t1 t2)^2
synthetic.nonsmooth      2     2     w1 |z|^2 + w2 |z-t|^2, w1=s(10(t1-0.5)), w2=s(10(t2+0.5))
synthetic.nonsmooth_ref  2     2     (w1 |z|^2 + w2 |z-t|^2) / (w1 + w2), noise sd 0.01 default
synthetic.discontinuous  2     2     z1^3 + t1 z1^2 + z2^3 + t2 z2^2 + 10 z1 z2
synthetic.context4       2     4     (z1-(2t1+3t2))^2 + (z2-(4t3-t4))^2 + (z1-z2)^2
synthetic.quadratic1d    1     1     (z - (0.5 + 0.3 sin 3t))^2
synthetic.latency        2     2     (z1-(0.5+0.3 sin 3t1))^2 + (z2-t1 t2/2)^2, waits ``latency`` s
======================== ===== ===== ==========================================================

(``s`` is the logistic sigmoid; ``synthetic.nonsmooth_ref`` is registered as
``synthetic.nonsmooth_reference``: the reference implementation's Example 2, normalized by
``w1 + w2``.) The optima are exact: clipping for the separable convex ones, the best of the box's
KKT candidates for the others (see each class). ``worst(theta)``, the maximum over the box that
normalizes the regret (:func:`ctxcore.metrics.policy_error`), is exact too: a convex function's
maximum over a box sits at a vertex, and the KKT candidates hold every local maximum as well.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Annotated, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ctxcore.errors import SpecError, validation_message
from ctxcore.objectives.registry import register
from ctxcore.space import Box

__all__ = [
    "Context4",
    "Discontinuous",
    "Latency",
    "NoiseParams",
    "Nonsmooth",
    "NonsmoothReference",
    "Quadratic1D",
    "Smooth",
    "SyntheticObjective",
]


class NoiseParams(BaseModel):
    """Params of every synthetic objective: the sd of the additive Gaussian observation noise."""

    model_config = ConfigDict(extra="forbid")

    noise_sd: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.1


def _check_params(**params: object) -> NoiseParams:
    """Validate params for a factory called directly (the registry validates them already)."""
    try:
        return NoiseParams.model_validate(params)
    except ValidationError as exc:
        raise SpecError(validation_message(exc, "objective.params")) from None


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)  # log(1 / (1 + exp(-x))) without underflow


class SyntheticObjective(ABC):
    """Base class: noise, shape handling and the evaluation of a known ``f(z, theta)``.

    Subclasses set ``variables``/``contexts`` and implement :meth:`_f` (noiseless values of
    broadcast rows) and :meth:`_optimum` (minimizers of ``(n, d_t)`` contexts).
    """

    name: ClassVar[str] = ""
    sense: ClassVar[str] = "minimize"
    variables: Box
    contexts: Box

    def __init__(self, noise_sd: float = 0.1) -> None:
        self.noise_sd = float(_check_params(noise_sd=noise_sd).noise_sd)

    # -- to implement -------------------------------------------------------------------------
    @abstractmethod
    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Noiseless values for ``z`` of shape ``(..., d_z)`` and ``t`` of ``(..., d_t)``."""

    @abstractmethod
    def _optimum(self, t: np.ndarray) -> np.ndarray:
        """Minimizers ``(n, d_z)`` over the variable box for contexts ``t`` of ``(n, d_t)``."""

    def _worst(self, t: np.ndarray) -> np.ndarray:
        """Maxima ``(n,)`` of ``f`` over the variable box: at a vertex for a function convex in
        ``z`` (every objective here but :class:`Discontinuous`, which overrides it)."""
        corners = self.variables.corners()  # (2^d_z, d_z)
        vals = self._f(corners[None, :, :], t[:, None, :])  # (n, 2^d_z)
        return vals.max(axis=1)

    # -- public API ---------------------------------------------------------------------------
    def _as_rows(self, x: np.ndarray | Sequence[float], box: Box, what: str) -> np.ndarray:
        arr = np.asarray(x, dtype=float)
        if arr.ndim == 0 and box.dim == 1:
            arr = arr.reshape(1)
        if arr.ndim == 0 or arr.shape[-1] != box.dim:
            raise SpecError(f"{what} must have shape (..., {box.dim}) ({', '.join(box.names)}),"
                            f" got {arr.shape}")
        return arr

    def noiseless(
        self, z: np.ndarray | Sequence[float], theta: np.ndarray | Sequence[float]
    ) -> np.ndarray:
        """The true (noise-free) objective value.

        Parameters
        ----------
        z : array_like, shape (..., d_z)
            Controller parameters, one per row.
        theta : array_like, shape (..., d_t)
            Contexts, broadcast against ``z``'s rows.

        Returns
        -------
        numpy.ndarray, shape (...)
            ``f(z, theta)`` per row (a 0-d array for a single point).
        """
        return self._f(self._as_rows(z, self.variables, "z"),
                       self._as_rows(theta, self.contexts, "theta"))

    def __call__(
        self, z: np.ndarray | Sequence[float], theta: np.ndarray | Sequence[float], seed: int
    ) -> dict[str, float]:
        """One noisy run.

        Parameters
        ----------
        z : array_like, shape (d_z,)
        theta : array_like, shape (d_t,)
        seed : int
            Seeds ``numpy.random.default_rng`` for the noise draw (same seed, same value).

        Returns
        -------
        dict
            ``{"value": f + noise_sd * N(0, 1), "noiseless": f}``.
        """
        z = self.variables.check_point(z, "z")
        theta = self.contexts.check_point(theta, "theta")
        f = float(self._f(z, theta))
        eps = float(np.random.default_rng(seed).standard_normal())
        return {"value": f + self.noise_sd * eps, "noiseless": f}

    def optimum(self, theta: np.ndarray | Sequence[float]) -> np.ndarray:
        """The true minimizer over the variable box.

        Parameters
        ----------
        theta : array_like, shape (d_t,) or (n, d_t)

        Returns
        -------
        numpy.ndarray, shape (d_z,) or (n, d_z)
        """
        t = self._as_rows(theta, self.contexts, "theta")
        if t.ndim > 2:
            raise SpecError(f"theta must have shape (d_t,) or (n, d_t), got {t.shape}")
        single = t.ndim == 1
        out = self._optimum(np.atleast_2d(t))
        return out[0] if single else out

    def worst(self, theta: np.ndarray | Sequence[float]) -> np.ndarray:
        """The true maximum of ``f`` over the variable box, for ``(d_t,)`` or ``(n, d_t)``
        contexts (a scalar array or ``(n,)``): ``worst - f(optimum)`` is the range that
        normalizes the regret."""
        t = self._as_rows(theta, self.contexts, "theta")
        single = t.ndim == 1
        out = self._worst(np.atleast_2d(t))
        return out[0] if single else out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(noise_sd={self.noise_sd:g})"


class Smooth(SyntheticObjective):
    """``(z1-(2t1+3t2))^2 + (z2-(4t1-t2))^2 + (z3-t1 t2)^2``; optimum: the target, clipped."""

    name = "synthetic.smooth"
    variables = Box.from_bounds([(-20.0, 10.0), (-10.0, 15.0), (0.0, 15.0)],
                                names=["z1", "z2", "z3"])
    contexts = Box.from_bounds([(0.0, 10.0), (4.0, 12.0)], names=["t1", "t2"])

    @staticmethod
    def _target(t: np.ndarray) -> np.ndarray:
        t1, t2 = t[..., 0], t[..., 1]
        return np.stack([2 * t1 + 3 * t2, 4 * t1 - t2, t1 * t2], axis=-1)

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.sum((z - self._target(t)) ** 2, axis=-1)

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        return self.variables.clip(self._target(t))  # separable: clipping is exact


class Nonsmooth(SyntheticObjective):
    """``w1 |z|^2 + w2 |z - t|^2`` with sigmoid weights of the context; optimum per coordinate
    ``clip(w2 t / (w1 + w2))`` (separable and convex, so clipping is exact)."""

    name = "synthetic.nonsmooth"
    variables = Box.from_bounds([(-5.0, 10.0), (0.0, 15.0)], names=["z1", "z2"])
    contexts = Box.from_bounds([(-5.0, 5.0), (-10.0, 10.0)], names=["t1", "t2"])

    @staticmethod
    def _log_weights(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (_log_sigmoid(10.0 * (t[..., 0] - 0.5)), _log_sigmoid(10.0 * (t[..., 1] + 0.5)))

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        lw1, lw2 = self._log_weights(t)
        return np.exp(lw1) * np.sum(z**2, axis=-1) + np.exp(lw2) * np.sum((z - t) ** 2, axis=-1)

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        # w2 / (w1 + w2) = sigmoid(log w2 - log w1): finite even where both weights underflow
        lw1, lw2 = self._log_weights(t)
        share = np.exp(_log_sigmoid(lw2 - lw1))
        return self.variables.clip(share[:, None] * t)


class NonsmoothReference(Nonsmooth):
    """The reference implementation's Example 2: ``(w1 |z|^2 + w2 |z - t|^2) / (w1 + w2)`` with
    the weights of :class:`Nonsmooth` and noise sd 0.01 by default.

    Dividing by ``w1 + w2`` keeps the range of ``f`` over ``z`` of order one where both weights
    vanish (``t1 < 0.5`` and ``t2 < -0.5``), so ``z*`` is identifiable in every context; the
    minimizer is that of :class:`Nonsmooth`.
    """

    name = "synthetic.nonsmooth_reference"

    def __init__(self, noise_sd: float = 0.01) -> None:
        super().__init__(noise_sd)

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        lw1, lw2 = self._log_weights(t)
        share = np.exp(_log_sigmoid(lw2 - lw1))  # w2 / (w1 + w2), finite where both underflow
        return (1.0 - share) * np.sum(z**2, axis=-1) + share * np.sum((z - t) ** 2, axis=-1)


class Discontinuous(SyntheticObjective):
    """``z1^3 + t1 z1^2 + z2^3 + t2 z2^2 + 10 z1 z2`` on ``[-5, 5]^2`` (non-convex; the
    minimizer jumps between basins as the context moves).

    The optimum is found exhaustively and exactly: the global minimum over the box is a KKT
    point, i.e. an interior stationary point (the real roots of a quartic in ``z1``), a
    stationary point of one edge (roots of a quadratic) or a corner. All of these, clipped into
    the box, are evaluated and the best is returned. Vectorized over contexts (batched companion
    matrix eigenvalues), so thousands of contexts take milliseconds.
    """

    name = "synthetic.discontinuous"
    variables = Box.from_bounds([(-5.0, 5.0), (-5.0, 5.0)], names=["z1", "z2"])
    contexts = Box.from_bounds([(-5.0, 10.0), (-8.0, 12.0)], names=["t1", "t2"])

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        z1, z2 = z[..., 0], z[..., 1]
        return z1**3 + t[..., 0] * z1**2 + z2**3 + t[..., 1] * z2**2 + 10.0 * z1 * z2

    def _candidates(self, t: np.ndarray) -> np.ndarray:
        """Every KKT candidate, clipped into the box: shape ``(n, 16, 2)``."""
        n = t.shape[0]
        t1, t2 = t[:, 0], t[:, 1]
        lo, hi = self.variables.low, self.variables.high
        cands = []
        # Interior: 3 z1^2 + 2 t1 z1 + 10 z2 = 0 gives z2 = -(3 z1^2 + 2 t1 z1) / 10; then
        # 3 z2^2 + 2 t2 z2 + 10 z1 = 0 is the quartic (z1 = 0 is always a root)
        # 0.27 z1^4 + 0.36 t1 z1^3 + (0.12 t1^2 - 0.6 t2) z1^2 + (10 - 0.4 t1 t2) z1 = 0.
        a3, a2, a1 = 0.36 * t1, 0.12 * t1**2 - 0.6 * t2, 10.0 - 0.4 * t1 * t2
        comp = np.zeros((n, 3, 3))  # companion matrix of the monic cubic z^3 + c2 z^2 + c1 z + c0
        comp[:, 0, :] = -np.stack([a3, a2, a1], axis=1) / 0.27
        comp[:, 1, 0] = comp[:, 2, 1] = 1.0
        roots = np.concatenate([np.linalg.eigvals(comp).real, np.zeros((n, 1))], axis=1)
        z1 = roots
        z2 = -(3.0 * z1**2 + 2.0 * t1[:, None] * z1) / 10.0
        cands.append(np.stack([z1, z2], axis=-1))
        # Edges: fix one coordinate at a bound c; the other solves 3 x^2 + 2 t x + 10 c = 0.
        for fixed in (0, 1):
            free = 1 - fixed
            tf = t[:, free]
            for c in (lo[fixed], hi[fixed]):
                disc = np.sqrt(np.maximum(4.0 * tf**2 - 120.0 * c, 0.0))  # real part if complex
                for sign in (-1.0, 1.0):
                    x = np.empty((n, 1, 2))
                    x[:, 0, fixed] = c
                    x[:, 0, free] = (-2.0 * tf + sign * disc) / 6.0
                    cands.append(x)
        corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        cands.append(np.broadcast_to(corners, (n, 4, 2)))
        return self.variables.clip(np.concatenate(cands, axis=1))

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        cands = self._candidates(t)
        vals = self._f(cands, t[:, None, :])
        return cands[np.arange(t.shape[0]), np.argmin(vals, axis=1)]

    def _worst(self, t: np.ndarray) -> np.ndarray:
        # the global maximum over the box is a KKT point of the same kind: one of the candidates
        return self._f(self._candidates(t), t[:, None, :]).max(axis=1)


class Context4(SyntheticObjective):
    """``(z1-(2t1+3t2))^2 + (z2-(4t3-t4))^2 + (z1-z2)^2``, a convex QP in ``z`` with 4 contexts.

    The box-constrained optimum is exact: the best of the clipped unconstrained minimizer and
    each edge's (clipped, hence exact) 1-D minimizer; for a strictly convex problem the
    minimizer is interior or on an edge, and every candidate is feasible.
    """

    name = "synthetic.context4"
    variables = Box.from_bounds([(-5.0, 10.0), (0.0, 15.0)], names=["z1", "z2"])
    contexts = Box.from_bounds([(-5.0, 5.0), (-3.0, 3.0), (-5.0, 5.0), (-3.0, 3.0)],
                               names=["t1", "t2", "t3", "t4"])

    @staticmethod
    def _ab(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return 2 * t[..., 0] + 3 * t[..., 1], 4 * t[..., 2] - t[..., 3]

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        a, b = self._ab(t)
        z1, z2 = z[..., 0], z[..., 1]
        return (z1 - a) ** 2 + (z2 - b) ** 2 + (z1 - z2) ** 2

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        a, b = self._ab(t)
        lo, hi = self.variables.low, self.variables.high
        full = lambda v: np.full_like(a, v)  # noqa: E731
        cands = [np.stack([(2 * a + b) / 3, (a + 2 * b) / 3], axis=-1)]  # unconstrained
        for c in (lo[0], hi[0]):  # z1 = c: argmin over z2 of (z2-b)^2 + (c-z2)^2
            cands.append(np.stack([full(c), (b + c) / 2], axis=-1))
        for c in (lo[1], hi[1]):  # z2 = c: argmin over z1 of (z1-a)^2 + (z1-c)^2
            cands.append(np.stack([(a + c) / 2, full(c)], axis=-1))
        cands_arr = self.variables.clip(np.stack(cands, axis=1))  # (n, 5, 2)
        vals = self._f(cands_arr, t[:, None, :])
        return cands_arr[np.arange(t.shape[0]), np.argmin(vals, axis=1)]


class Quadratic1D(SyntheticObjective):
    """``(z - (0.5 + 0.3 sin 3t))^2`` on ``z in [-1, 2]``, ``t in [0, 2]`` (for quick tests)."""

    name = "synthetic.quadratic1d"
    variables = Box.from_bounds([(-1.0, 2.0)], names=["z1"])
    contexts = Box.from_bounds([(0.0, 2.0)], names=["t1"])

    @staticmethod
    def _target(t: np.ndarray) -> np.ndarray:
        return 0.5 + 0.3 * np.sin(3.0 * t[..., 0])

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        return (z[..., 0] - self._target(t)) ** 2

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        return self.variables.clip(self._target(t)[:, None])


class Latency(SyntheticObjective):
    """``(z1 - (0.5 + 0.3 sin 3t1))^2 + (z2 - t1 t2 / 2)^2`` on ``z in [-1, 2]^2``, ``t in
    [0, 2]^2``, and every run first waits ``latency`` seconds (``time.sleep``): a stand-in for a
    remote simulator, latency-bound rather than CPU-bound, so that scaling over many workers can
    be measured on a machine with few cores. Separable and convex: the clipped target is the
    exact optimum. The value is deterministic per seed (the wait changes nothing but time).
    """

    name = "synthetic.latency"
    variables = Box.from_bounds([(-1.0, 2.0), (-1.0, 2.0)], names=["z1", "z2"])
    contexts = Box.from_bounds([(0.0, 2.0), (0.0, 2.0)], names=["t1", "t2"])

    def __init__(self, noise_sd: float = 0.1, latency: float = 0.3, spread: float = 0.0) -> None:
        super().__init__(noise_sd)
        try:
            params = LatencyParams(noise_sd=noise_sd, latency=latency, spread=spread)
        except ValidationError as exc:
            raise SpecError(validation_message(exc, "objective.params")) from None
        self.latency, self.spread = float(params.latency), float(params.spread)

    def wait(self, seed: int) -> float:
        """The seconds run ``seed`` waits: ``latency``, or with ``spread`` > 0 a lognormal
        draw of mean ``latency`` and log-sd ``spread`` from the run's seed (a stream of its
        own: the value does not depend on it), as a simulator's run times vary."""
        if self.spread == 0:
            return self.latency
        n = np.random.default_rng([seed, 0x1A7E]).standard_normal()
        return self.latency * math.exp(self.spread * n - self.spread ** 2 / 2)

    @staticmethod
    def _target(t: np.ndarray) -> np.ndarray:
        return np.stack([0.5 + 0.3 * np.sin(3.0 * t[..., 0]), 0.5 * t[..., 0] * t[..., 1]],
                        axis=-1)

    def _f(self, z: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.sum((z - self._target(t)) ** 2, axis=-1)

    def _optimum(self, t: np.ndarray) -> np.ndarray:
        return self.variables.clip(self._target(t))  # separable: clipping is exact

    def __call__(self, z: np.ndarray | Sequence[float], theta: np.ndarray | Sequence[float],
                 seed: int) -> dict[str, float]:
        """One noisy run after a wait of ``latency`` seconds (see :class:`SyntheticObjective`)."""
        if self.latency > 0:
            time.sleep(self.wait(seed))
        return super().__call__(z, theta, seed)

    def __repr__(self) -> str:
        return (f"Latency(noise_sd={self.noise_sd:g}, latency={self.latency:g}, "
                f"spread={self.spread:g})")


class LatencyParams(NoiseParams):
    """:class:`NoiseParams` plus the mean wait of every run, in seconds (at most a minute),
    and the log-sd of the waits (0: every run waits ``latency``)."""

    latency: Annotated[float, Field(ge=0.0, le=60.0, allow_inf_nan=False)] = 0.3
    spread: Annotated[float, Field(ge=0.0, le=2.0, allow_inf_nan=False)] = 0.0


_DESC = "Synthetic minimization benchmark with a known optimum: "


@register("synthetic.smooth", params_model=NoiseParams, description=_DESC + "3-D smooth, 2 ctx")
def make_smooth(noise_sd: float = 0.1) -> Smooth:
    """Build :class:`Smooth` with observation noise sd ``noise_sd``."""
    return Smooth(noise_sd)


@register("synthetic.nonsmooth", params_model=NoiseParams,
          description=_DESC + "2-D, sharp sigmoid weights of the context")
def make_nonsmooth(noise_sd: float = 0.1) -> Nonsmooth:
    """Build :class:`Nonsmooth` with observation noise sd ``noise_sd``."""
    return Nonsmooth(noise_sd)


class ReferenceNoiseParams(NoiseParams):
    """:class:`NoiseParams` with the reference implementation's noise sd 0.01."""

    noise_sd: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.01


@register("synthetic.nonsmooth_reference", params_model=ReferenceNoiseParams,
          description=_DESC + "the reference code's Example 2: nonsmooth normalized by w1 + w2")
def make_nonsmooth_reference(noise_sd: float = 0.01) -> NonsmoothReference:
    """Build :class:`NonsmoothReference` with observation noise sd ``noise_sd``."""
    return NonsmoothReference(noise_sd)


@register("synthetic.discontinuous", params_model=NoiseParams,
          description=_DESC + "2-D non-convex cubic, the optimum jumps with the context")
def make_discontinuous(noise_sd: float = 0.1) -> Discontinuous:
    """Build :class:`Discontinuous` with observation noise sd ``noise_sd``."""
    return Discontinuous(noise_sd)


@register("synthetic.context4", params_model=NoiseParams,
          description=_DESC + "2-D convex QP, 4 contexts")
def make_context4(noise_sd: float = 0.1) -> Context4:
    """Build :class:`Context4` with observation noise sd ``noise_sd``."""
    return Context4(noise_sd)


@register("synthetic.quadratic1d", params_model=NoiseParams,
          description=_DESC + "1-D quadratic, 1 context (quick tests)")
def make_quadratic1d(noise_sd: float = 0.1) -> Quadratic1D:
    """Build :class:`Quadratic1D` with observation noise sd ``noise_sd``."""
    return Quadratic1D(noise_sd)


@register("synthetic.latency", params_model=LatencyParams,
          description=_DESC + "2-D quadratic, 2 ctx; each run waits `latency` s (scaling tests)")
def make_latency(noise_sd: float = 0.1, latency: float = 0.3, spread: float = 0.0) -> Latency:
    """Build :class:`Latency`: noise sd ``noise_sd``, a wait of ``latency`` seconds a run on
    average, lognormal with log-sd ``spread``."""
    return Latency(noise_sd, latency, spread)
