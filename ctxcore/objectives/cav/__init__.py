"""The paper's example as a built-in objective: a CAV meets an HDV at an intersection (§IV).

``cav_intersection``: ``f(z, theta, seed)`` runs one closed-loop simulation (``sim.py``) of the
potential-game MPC eq. (14) with CAV weights ``ω1 = 10^z`` against the IRL human driver with
weights ``ω2 = 10^θ`` and returns ``J̃`` of eq. (15) as ``value`` (to be minimized) plus the
run's metrics. Submodules: ``dynamics`` (eq. 6), ``hdv`` (the IRL driver), ``mpc`` (eq. 9–14),
``irl`` (the moving-horizon estimator), ``sim`` (runs and metrics), ``plot`` (Figs. 3–4).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ctxcore.objectives.cav.irl import HdvObservation, IrlEstimator
from ctxcore.objectives.cav.params import CavParams
from ctxcore.objectives.cav.sim import Trajectory, initial_state, run_metrics, simulate
from ctxcore.objectives.registry import register

__all__ = ["CavObjective", "CavParams", "HdvObservation", "IrlEstimator", "Trajectory",
           "initial_state", "make", "run_metrics", "simulate"]


class CavObjective:
    """``f(z, theta, seed) -> {"value": J̃ (eq. 15), travel_time, accel_integral, ...}``."""

    def __init__(self, params: CavParams) -> None:
        self.params = params

    def simulate(self, z: np.ndarray, theta: np.ndarray, seed: int, **kw: Any) -> Trajectory:
        """The run behind one evaluation (see :func:`simulate`)."""
        return simulate(self.params, z, theta, seed, **kw)

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
        z = np.asarray(z, float)
        theta = np.asarray(theta, float)
        if z.shape != (2,) or theta.shape != (2,):
            raise ValueError(f"cav_intersection takes z and theta of shape (2,), got {z.shape} "
                             f"and {theta.shape}")
        return run_metrics(simulate(self.params, z, theta, int(seed)), self.params)


@register("cav_intersection", params_model=CavParams,
          description="CAV meets HDV(s) at an intersection: MPC eq. (14), metric J̃ eq. (15)")
def make(**params: Any) -> CavObjective:
    """Build the ``cav_intersection`` objective from :class:`CavParams` fields."""
    return CavObjective(CavParams.model_validate(params))


# Registers ``cav_table2_run``, one run of ``ctx evaluate``'s Table II protocol (last: it
# imports this package's modules).
from ctxcore.objectives.cav.table2 import runner as _table2_runner  # noqa: E402, F401
