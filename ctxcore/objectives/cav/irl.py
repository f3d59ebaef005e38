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


def _box_lsq_gram(g00: float, g01: float, g11: float, r0: float, r1: float, lo: float,
                  hi: float) -> tuple[float, float]:
    """Exact ``argmin wᵀGw − 2rᵀw`` over ``[lo, hi]²`` (``G = XᵀX``, ``r = Xᵀy``): the
    unconstrained solution if it is in the box, else the best of the box's four edges."""
    det = g00 * g11 - g01 * g01
    if det > 1e-14 * g00 * g11:  # scale-free: det / (g00 g11) = 1 − cos² of the columns
        w0, w1 = (g11 * r0 - g01 * r1) / det, (g00 * r1 - g01 * r0) / det
        if lo <= w0 <= hi and lo <= w1 <= hi:
            return w0, w1
    best = (lo, lo)
    best_val = math.inf
    for j in (0, 1):  # edges: coordinate j fixed at a bound, the other a clipped 1-D fit
        for fixed in (lo, hi):
            if j == 0:
                w0, w1 = fixed, (min(max((r1 - g01 * fixed) / g11, lo), hi) if g11 > 0 else lo)
            else:
                w0, w1 = (min(max((r0 - g01 * fixed) / g00, lo), hi) if g00 > 0 else lo), fixed
            val = g00 * w0 * w0 + 2.0 * g01 * w0 * w1 + g11 * w1 * w1 - 2.0 * (r0 * w0 + r1 * w1)
            if val < best_val:
                best, best_val = (w0, w1), val
    return best


def _gram(rows: list[tuple[float, float, float, int]]) -> tuple[float, ...]:
    g00 = g01 = g11 = r0 = r1 = 0.0
    for x0, x1, y, _ in rows:
        g00 += x0 * x0
        g01 += x0 * x1
        g11 += x1 * x1
        r0 += x0 * y
        r1 += x1 * y
    return g00, g01, g11, r0, r1


def box_lsq(design: np.ndarray, y: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Exact ``argmin ||X w − y||²`` over the box ``[lo, hi]²`` for a 2-column ``X``."""
    gram = design.T @ design
    rhs = design.T @ y
    return np.array(_box_lsq_gram(float(gram[0, 0]), float(gram[0, 1]), float(gram[1, 1]),
                                  float(rhs[0]), float(rhs[1]), lo, hi))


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
        self._row_buf: deque[tuple[float, float, float, int]] = deque(maxlen=self.window)
        self.theta = self.prior.copy()
        self.informative = False

    def reset(self) -> None:
        """Empty the window and go back to the prior."""
        self._obs.clear()
        self._row_buf.clear()
        self.theta = self.prior.copy()
        self.informative = False

    def _row(self, o: HdvObservation) -> tuple[float, float, float, int]:
        """``(x0, x1, y, kind)`` of one observation; kind 0 interior, ∓1 at the lower/upper
        bound. Computed once, when the observation enters the window."""
        dt = self.dt
        c = 0.5 * dt * dt
        pn = o.p2 + dt * o.v2 + c * o.a2
        p1n = o.p1 + dt * o.v1
        y = 2.0 * self.w12 * c * pn / (p1n * p1n + pn * pn + self.eps)
        lo, hi = admissible_interval(o.v2, self.u_min, self.u_max, dt)
        kind = -1 if o.a2 <= lo + self.bound_tol else 1 if o.a2 >= hi - self.bound_tol else 0
        return 2.0 * o.a2, 2.0 * dt * (o.v2 + dt * o.a2 - self.v_ref), y, kind

    def estimate(self) -> tuple[np.ndarray, bool]:
        """``(θ̂, informative)`` from the current window (no state change).

        Scalar Python over the ≤ ``window`` rows rather than numpy: with 2 unknowns every
        numpy call costs more than its arithmetic (0.06 ms a step before, ~0.01 ms now).
        """
        rows = list(self._row_buf)
        interior = [r for r in rows if r[3] == 0]
        if len(interior) < self.min_rows:
            return self.prior.copy(), False
        g00, g01, g11, r0, r1 = _gram(interior)
        if g00 < 1e-18 or g11 < 1e-18:  # a column of norm < 1e-9
            return self.prior.copy(), False
        # condition number of the column-normalized design: its Gram matrix is
        # [[1, c], [c, 1]], singular values sqrt(1 ± |c|)
        c = min(1.0, abs(g01) / math.sqrt(g00 * g11))
        if c >= 1.0 or (1.0 + c) / (1.0 - c) > self.max_cond ** 2:
            return self.prior.copy(), False
        lo, hi = 10.0 ** self.theta_low, 10.0 ** self.theta_high
        active = [r[3] == 0 for r in rows]
        w0, w1 = _box_lsq_gram(g00, g01, g11, r0, r1, lo, hi)
        for _ in range(5):  # bound actions: f'(a) >= 0 at the lower, <= 0 at the upper bound
            viol = False
            for i, (x0, x1, y, kind) in enumerate(rows):
                if not active[i] and kind != 0:
                    grad = x0 * w0 + x1 * w1 - y
                    if (kind == -1 and grad < 0) or (kind == 1 and grad > 0):
                        active[i] = viol = True
            if not viol:
                break
            w0, w1 = _box_lsq_gram(*_gram([r for r, a in zip(rows, active, strict=True) if a]),
                                   lo, hi)
        theta = np.clip(np.log10(np.maximum([w0, w1], lo)), self.theta_low, self.theta_high)
        return theta, True

    def make_step(self, observation: HdvObservation | tuple[float, float, float, float, float]
                  ) -> np.ndarray:
        """Add one observed HDV step ``(p1, v1, p2, v2, a2)`` and return the new θ̂ ``(2,)``."""
        if not isinstance(observation, HdvObservation):
            observation = HdvObservation(*(float(v) for v in observation))
        self._obs.append(observation)
        self._row_buf.append(self._row(observation))
        theta, ok = self.estimate()
        if ok:
            self.theta = theta
        elif not self.hold_last:
            self.theta = self.prior.copy()
        self.informative = ok
        return self.theta.copy()
