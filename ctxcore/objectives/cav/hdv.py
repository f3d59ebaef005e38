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


def _monic_real_roots(b: float, c: float, d: float) -> list[float]:
    """Real roots of ``x³ + b x² + c x + d`` (Cardano for one real root, else trigonometric)."""
    shift = b / 3.0
    p = c - b * shift                                # depressed cubic t³ + p t + q, x = t − b/3
    q = (2.0 * shift * shift - c) * shift + d
    half_q = 0.5 * q
    disc = half_q * half_q + (p / 3.0) ** 3
    if disc > 0.0:                                   # one real root
        u = -half_q - math.copysign(math.sqrt(disc), half_q)
        u = math.copysign(abs(u) ** (1.0 / 3.0), u)
        return [u - p / (3.0 * u) - shift if u != 0.0 else -shift]
    if p == 0.0:                                     # triple root
        return [-shift]
    m = 2.0 * math.sqrt(-p / 3.0)                    # three real roots (maybe a double one)
    arg = max(-1.0, min(1.0, 3.0 * q / (p * m)))
    phi = math.acos(arg) / 3.0
    return [m * math.cos(phi - 2.0 * math.pi * k / 3.0) - shift for k in range(3)]


def cubic_real_roots(c3: float, c2: float, c1: float, c0: float) -> list[float]:
    """Real roots of ``c3 x³ + c2 x² + c1 x + c0`` in closed form, each polished by two Newton
    steps; roots beyond ``1e12`` in magnitude are dropped (far outside any input interval).

    Hand-written because ``np.roots`` (eigenvalues of the companion matrix) costs ~0.1 ms a
    call, most of an HDV step, and numpy has no scalar closed-form cubic solver. Guards for the
    degenerate cases: the all-zero polynomial has no roots; when ``|c3| < |c0|`` the reversed
    polynomial (roots ``1/x``) is solved instead, so a tiny or zero leading coefficient — the
    HDV's cubics have ``c3 ~ 1e-4`` of the others, one root far away — becomes a tiny root
    ``1/x`` of a well-scaled cubic rather than huge monic coefficients whose cancellation would
    pick the wrong branch; ``c0 = 0`` gives the root 0 and a quadratic. Checked against
    ``np.roots`` on 10⁵ cubics, degenerate ones included (``tests/test_cav_dynamics_hdv.py``).
    """
    scale = max(abs(c3), abs(c2), abs(c1), abs(c0))
    if scale == 0.0 or not math.isfinite(scale):
        return []
    c3, c2, c1, c0 = c3 / scale, c2 / scale, c1 / scale, c0 / scale
    if c3 == 0.0 and c0 == 0.0:                      # x (c2 x + c1) = 0
        roots = [0.0] + ([-c1 / c2] if c2 != 0.0 else [])
    elif abs(c3) >= abs(c0):
        roots = _monic_real_roots(c2 / c3, c1 / c3, c0 / c3)
    else:
        roots = [1.0 / y for y in _monic_real_roots(c1 / c0, c2 / c0, c3 / c0)
                 if abs(y) > 1e-12]
    out = []
    for x in roots:
        for _ in range(2):  # Newton: the closed form loses digits near double roots
            d = (3.0 * c3 * x + 2.0 * c2) * x + c1
            if d == 0.0:
                break
            x -= (((c3 * x + c2) * x + c1) * x + c0) / d
        out.append(x)
    return out


def _real_roots(coeffs: np.ndarray | list[float]) -> list[float]:
    """Real roots of a cubic given highest coefficient first (:func:`cubic_real_roots`)."""
    c3, c2, c1, c0 = (float(x) for x in coeffs)
    return cubic_real_roots(c3, c2, c1, c0)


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
    # scalar math throughout: this runs once per HDV and step, numpy's per-call cost dominates
    c = 0.5 * dt * dt
    q = p2 + dt * v2
    big_a = p1_next * p1_next + eps
    alpha = 2.0 * w21 + 2.0 * w22 * dt * dt
    beta = 2.0 * w22 * dt * (v2 - v_ref)
    roots = cubic_real_roots(alpha * c * c, 2.0 * alpha * q * c + beta * c * c,
                             alpha * (q * q + big_a) + 2.0 * beta * q * c - 2.0 * w12 * c * c,
                             beta * (q * q + big_a) - 2.0 * w12 * c * q)

    def cost(a: float) -> float:
        pn = q + c * a
        dv = v2 + dt * a - v_ref
        return w21 * a * a + w22 * dv * dv - w12 * math.log(big_a + pn * pn)

    best_a, best_f = lo, cost(lo)
    for x in (hi, *roots):
        if x == hi or lo < x < hi:
            f = cost(x)
            if f < best_f:  # strict: ties go to the first candidate (lo, hi, then the roots)
                best_a, best_f = x, f
    a = float(best_a)
    return a if math.isfinite(a) else float(lo)
