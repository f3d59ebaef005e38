"""Moving-horizon IRL estimate of the HDV's weights θ = log10 ω2 (paper §IV-A, Le et al. 2022).

The HDV is modelled as the one-step IRL driver of ``hdv.py``. Its observed action ``a`` is the
minimizer of ``f(a)``, so the first-order optimality condition holds: ``f'(a) = 0`` for an
interior action, ``f'(a) ≥ 0`` at the lower bound and ``f'(a) ≤ 0`` at the upper one. With
``ω12`` fixed (eq. 11 is scale-free, the paper fixes ``ω12 = 1``) the condition is *linear* in
``ω2 = [ω21, ω22]``::

    x·ω2 = y,   x = [2a, 2ΔT(v + ΔT a − v_ref)],   y = 2 ω12 c (q + c a) / (p1'² + (q + c a)² + ε)

with ``c = ½ΔT²``, ``q = p2 + ΔT v``, ``p1' = p1 + ΔT v1``. Over the last ``G`` observed HDV
steps the estimator solves the box-constrained least squares ``min ||X ω2 − y||²``,
``ω2 ∈ [10^lo, 10^hi]²``, exactly (a 2-variable convex QP: the unconstrained solution if it is in
the box, else the best of the box's edges), adds every violated bound inequality as an equality
(active set, at most a few rounds) and returns ``θ̂ = log10 ω2``. Being convex, the fit has a
unique answer, so warm-starting from the previous estimate would not change it; the previous
estimate is used instead as the fallback when ``hold_last`` is set.

**Uninformative windows.** Fewer than ``min_rows`` interior actions, or a column-normalized design
matrix whose condition number exceeds ``max_cond`` (a car at constant speed: ``a = 0`` gives no
information on ``ω21``; a car at ``v_ref``: none on ``ω22``), returns the prior (``[0, 0]`` by
default) — or the last informative estimate if ``hold_last``.

Actions of a following HDV that are capped by its gap rule look interior to this model; the
estimator is meant for the HDV the CAV considers (the leading one).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ctxcore.objectives.cav.hdv import admissible_interval


@dataclass(frozen=True)
class HdvObservation:
    """One observed step: both cars' states before it and the HDV's action."""

    p1: float
    v1: float
    p2: float
    v2: float
    a2: float


def _lsq_1d(x: np.ndarray, y: np.ndarray, lo: float, hi: float) -> float:
    d = float(x @ x)
    return float(np.clip((x @ y) / d, lo, hi)) if d > 0 else lo


def box_lsq(design: np.ndarray, y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Exact ``argmin ||X w − y||²`` over the box ``[lo, hi]²`` for a 2-column ``X``."""
    gram = design.T @ design
    rhs = design.T @ y
    det = gram[0, 0] * gram[1, 1] - gram[0, 1] * gram[1, 0]
    if det > 1e-14 * max(1.0, gram[0, 0] * gram[1, 1]):
        w = np.array([gram[1, 1] * rhs[0] - gram[0, 1] * rhs[1],
                      gram[0, 0] * rhs[1] - gram[1, 0] * rhs[0]]) / det
        if lo <= w[0] <= hi and lo <= w[1] <= hi:
            return w
    best = None
    best_val = math.inf
    for j in (0, 1):  # edges: coordinate j fixed at a bound, the other a clipped 1-D fit
        for fixed in (lo, hi):
            w = np.empty(2)
            w[j] = fixed
            o = 1 - j
            w[o] = _lsq_1d(design[:, o], y - design[:, j] * fixed, lo, hi)
            val = float(np.sum((design @ w - y) ** 2))
            if val < best_val:
                best, best_val = w, val
    assert best is not None
    return best


class IrlEstimator:
    """Moving-horizon IRL estimator of θ = log10 ω2 over the last ``window`` HDV steps."""

    def __init__(self, *, window: int = 20, prior: tuple[float, float] | np.ndarray = (0.0, 0.0),
                 theta_low: float = -2.0, theta_high: float = 2.0, w12: float = 1.0,
                 v_ref: float = 0.5, eps: float = 1e-6, dt: float = 0.2, u_min: float = -1.0,
                 u_max: float = 0.8, min_rows: int = 3, max_cond: float = 1e3,
                 bound_tol: float = 1e-7, hold_last: bool = False) -> None:
        self.window = int(window)
        self.prior = np.asarray(prior, float).copy()
        self.theta_low, self.theta_high = float(theta_low), float(theta_high)
        self.w12, self.v_ref, self.eps, self.dt = w12, v_ref, eps, dt
        self.u_min, self.u_max = u_min, u_max
        self.min_rows, self.max_cond, self.bound_tol = min_rows, max_cond, bound_tol
        self.hold_last = hold_last
        self._obs: deque[HdvObservation] = deque(maxlen=self.window)
        self.theta = self.prior.copy()
        self.informative = False

    def reset(self) -> None:
        """Empty the window and go back to the prior."""
        self._obs.clear()
        self.theta = self.prior.copy()
        self.informative = False

    def _rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dt = self.dt
        c = 0.5 * dt * dt
        n = len(self._obs)
        design = np.empty((n, 2))
        y = np.empty(n)
        kind = np.zeros(n, int)  # 0 interior, -1 at the lower bound, +1 at the upper bound
        for i, o in enumerate(self._obs):
            pn = o.p2 + dt * o.v2 + c * o.a2
            p1n = o.p1 + dt * o.v1
            design[i] = (2.0 * o.a2, 2.0 * dt * (o.v2 + dt * o.a2 - self.v_ref))
            y[i] = 2.0 * self.w12 * c * pn / (p1n * p1n + pn * pn + self.eps)
            lo, hi = admissible_interval(o.v2, self.u_min, self.u_max, dt)
            if o.a2 <= lo + self.bound_tol:
                kind[i] = -1
            elif o.a2 >= hi - self.bound_tol:
                kind[i] = 1
        return design, y, kind

    def estimate(self) -> tuple[np.ndarray, bool]:
        """``(θ̂, informative)`` from the current window (no state change)."""
        if len(self._obs) == 0:
            return self.prior.copy(), False
        design, y, kind = self._rows()
        interior = kind == 0
        if interior.sum() < self.min_rows:
            return self.prior.copy(), False
        xi = design[interior]
        norms = np.linalg.norm(xi, axis=0)
        if np.any(norms < 1e-9):
            return self.prior.copy(), False
        sv = np.linalg.svd(xi / norms, compute_uv=False)
        if sv[-1] <= 0 or sv[0] / sv[-1] > self.max_cond:
            return self.prior.copy(), False
        lo, hi = 10.0 ** self.theta_low, 10.0 ** self.theta_high
        active = interior.copy()
        w = box_lsq(design[active], y[active], lo, hi)
        for _ in range(5):  # bound actions: f'(a) >= 0 at the lower, <= 0 at the upper bound
            grad = design @ w - y
            viol = ~active & (((kind == -1) & (grad < 0)) | ((kind == 1) & (grad > 0)))
            if not viol.any():
                break
            active |= viol
            w = box_lsq(design[active], y[active], lo, hi)
        theta = np.clip(np.log10(np.maximum(w, lo)), self.theta_low, self.theta_high)
        return theta, True

    def make_step(self, observation: HdvObservation | tuple[float, float, float, float, float]
                  ) -> np.ndarray:
        """Add one observed HDV step ``(p1, v1, p2, v2, a2)`` and return the new θ̂ ``(2,)``."""
        if not isinstance(observation, HdvObservation):
            observation = HdvObservation(*(float(v) for v in observation))
        self._obs.append(observation)
        theta, ok = self.estimate()
        if ok:
            self.theta = theta
        elif not self.hold_last:
            self.theta = self.prior.copy()
        self.informative = ok
        return self.theta.copy()
