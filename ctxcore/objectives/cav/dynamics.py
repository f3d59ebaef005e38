"""Double-integrator vehicle dynamics of paper eq. (6) and its closed-form rollout.

Every vehicle ``i`` moves along its lane with ``x_i = [p_i, v_i]``, where ``p_i`` is the signed
distance to the conflict point (negative before it)::

    p_{i,k+1} = p_{i,k} + ΔT v_{i,k} + ½ ΔT² a_{i,k}
    v_{i,k+1} = v_{i,k} + ΔT a_{i,k}
"""

from __future__ import annotations

import numpy as np


def step(p: float, v: float, a: float, dt: float) -> tuple[float, float]:
    """One step of paper eq. (6): the next ``(p, v)`` under constant acceleration ``a``."""
    return p + dt * v + 0.5 * dt * dt * a, v + dt * a


def rollout(p0: float, v0: float, accels: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and speeds ``(H+1,)`` from ``(p0, v0)`` under the inputs ``accels`` ``(H,)``.

    Uses the condensed (state-eliminated) form of eq. (6), the same substitution the MPC makes::

        v_k = v0 + ΔT Σ_{j<k} a_j,    p_k = p0 + k ΔT v0 + ΔT² Σ_{j<k} (k − j − ½) a_j
    """
    a = np.asarray(accels, float)
    h = a.size
    k = np.arange(1, h + 1)[:, None]
    j = np.arange(h)[None, :]
    coef = np.where(j < k, k - j - 0.5, 0.0)
    p = np.empty(h + 1)
    v = np.empty(h + 1)
    p[0], v[0] = p0, v0
    p[1:] = p0 + k[:, 0] * dt * v0 + dt * dt * (coef @ a)
    v[1:] = v0 + dt * np.cumsum(a)
    return p, v
