"""The simulated human driver: the one-step IRL model (Kuderer et al. 2015; paper §IV-A).

At each step the HDV picks the acceleration that minimizes its one-step cost, the HDV terms of
the MPC objective eq. (9)–(11) over a single step::

    f(a) = ω21 a² + ω22 (v + ΔT a − v_ref)² − ω12 log(p1'² + p2'² + ε),
    p2'  = p2 + ΔT v + ½ ΔT² a          (its own next position, eq. 6)
    p1'  = p1 + ΔT v1                    (the CAV's next position at constant speed)

**Admissible interval.** DESIGN §3 bounds the input of both cars, ``u_min ≤ a ≤ u_max``; the
speed bounds are enforced only in the CAV's MPC. A driver does not reverse at an intersection, so
the HDV's interval is the input bounds intersected with keeping its speed non-negative:
``a ∈ [max(u_min, −v/ΔT), u_max]`` (no upper speed bound: ``v_ref`` already pulls it to
``v_max``). A following HDV may further cap ``u_max`` to keep its gap (see ``sim.py``).

**Global minimum.** With ``q = p2 + ΔT v``, ``c = ½ΔT²``, ``A = p1'² + ε`` and
``D(a) = A + (q + c a)² > 0``,
``f'(a) = 2ω21 a + 2ω22 ΔT (v + ΔT a − v_ref) − 2 ω12 c (q + c a) / D(a)``; multiplying by
``D(a)`` gives a cubic whose real roots are all the stationary points. The minimizer is the best
of every real root inside the interval and both bounds — the cost is non-convex near the
conflict point (the log barrier has a peak there) so the cubic can have three real roots.
"""

from __future__ import annotations

import math

import numpy as np


def hdv_cost(a: np.ndarray | float, p2: float, v2: float, p1_next: float, w21: float, w22: float,
             w12: float, v_ref: float, eps: float, dt: float) -> np.ndarray | float:
    """The one-step IRL cost ``f(a)`` above (vectorized over ``a``)."""
    a = np.asarray(a, float)
    pn = p2 + dt * v2 + 0.5 * dt * dt * a
    vn = v2 + dt * a
    return w21 * a * a + w22 * (vn - v_ref) ** 2 - w12 * np.log(p1_next ** 2 + pn * pn + eps)


def hdv_cost_grad(a: np.ndarray | float, p2: float, v2: float, p1_next: float, w21: float,
                  w22: float, w12: float, v_ref: float, eps: float,
                  dt: float) -> np.ndarray | float:
    """``f'(a)``: the first-order optimality condition the IRL estimator fits."""
    a = np.asarray(a, float)
    c = 0.5 * dt * dt
    pn = p2 + dt * v2 + c * a
    return (2.0 * w21 * a + 2.0 * w22 * dt * (v2 + dt * a - v_ref)
            - 2.0 * w12 * c * pn / (p1_next ** 2 + pn * pn + eps))


def stationary_cubic(p2: float, v2: float, p1_next: float, w21: float, w22: float, w12: float,
                     v_ref: float, eps: float, dt: float) -> np.ndarray:
    """Coefficients (highest first) of ``f'(a)·D(a)``, whose real roots are ``f``'s stationary
    points."""
    c = 0.5 * dt * dt
    q = p2 + dt * v2
    big_a = p1_next ** 2 + eps
    alpha = 2.0 * w21 + 2.0 * w22 * dt * dt
    beta = 2.0 * w22 * dt * (v2 - v_ref)
    return np.array([
        alpha * c * c,
        2.0 * alpha * q * c + beta * c * c,
        alpha * (q * q + big_a) + 2.0 * beta * q * c - 2.0 * w12 * c * c,
        beta * (q * q + big_a) - 2.0 * w12 * c * q,
    ])


def admissible_interval(v2: float, u_min: float, u_max: float, dt: float) -> tuple[float, float]:
    """``[max(u_min, −v/ΔT), u_max]``: the input bounds intersected with ``v + ΔT a ≥ 0``."""
    lo = max(u_min, -v2 / dt)
    return (lo, max(lo, u_max))


def _real_roots(coeffs: np.ndarray) -> list[float]:
    """Real roots of a cubic (numpy companion-matrix roots, polished by two Newton steps)."""
    scale = float(np.max(np.abs(coeffs)))
    if scale == 0.0:
        return []
    c = coeffs / scale
    roots = np.roots(c)
    out = []
    dc = np.polyder(c)
    for z in roots:
        if abs(z.imag) > 1e-7 * max(1.0, abs(z.real)):
            continue
        x = float(z.real)
        for _ in range(2):  # polish: companion roots lose digits near double roots
            d = float(np.polyval(dc, x))
            if d == 0.0:
                break
            x -= float(np.polyval(c, x)) / d
        out.append(x)
    return out


def hdv_action(p2: float, v2: float, p1: float, v1: float, w21: float, w22: float,
               w12: float = 1.0, *, v_ref: float = 0.5, eps: float = 1e-6, dt: float = 0.2,
               u_min: float = -1.0, u_max: float = 0.8,
               interval: tuple[float, float] | None = None) -> float:
    """The HDV's acceleration: the global minimizer of the one-step IRL cost (module docstring).

    ``interval`` overrides the admissible interval (default :func:`admissible_interval`).
    Candidates are both bounds and every real stationary point inside; ties go to the first.
    """
    lo, hi = interval if interval is not None else admissible_interval(v2, u_min, u_max, dt)
    p1_next = p1 + dt * v1
    if hi <= lo:
        return float(lo)
    cands = [lo, hi]
    for x in _real_roots(stationary_cubic(p2, v2, p1_next, w21, w22, w12, v_ref, eps, dt)):
        if lo < x < hi:
            cands.append(x)
    vals = hdv_cost(np.array(cands), p2, v2, p1_next, w21, w22, w12, v_ref, eps, dt)
    best = int(np.argmin(vals))
    a = float(cands[best])
    return a if math.isfinite(a) else float(lo)
