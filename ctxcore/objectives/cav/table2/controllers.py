"""The rows of the table (controllers) and one closed-loop run of a controller on a scenario."""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from ctxcore.models.surrogate_mean import MeanArgmax
from ctxcore.objectives.cav.params import CavParams
from ctxcore.objectives.cav.sim import Trajectory, run_metrics, simulate
from ctxcore.objectives.cav.table2.scenarios import Scenario, scenario_at
from ctxcore.objectives.cav.table2.timing import histogram
from ctxcore.policy import Policy


@dataclass(frozen=True)
class Controller:
    """A row of the table. ``kind``: ``policy`` | ``policy_true`` | ``argmax`` | ``fixed``."""

    name: str
    kind: str
    label: str
    z: tuple[float, ...] | None = None

    @property
    def online(self) -> bool:
        """The CAV estimates θ online (every row but the true-θ one)."""
        return self.kind != "policy_true"


def default_controllers(with_surrogate: bool = True) -> list[Controller]:
    """The paper's five rows plus adaptive #1 fed the true θ; adaptive #2 needs a surrogate."""
    rows = [Controller("adaptive1", "policy", "adaptive #1 (policy μ_s(θ̂))")]
    if with_surrogate:
        rows.append(Controller("adaptive2", "argmax", "adaptive #2 (argmax_z μ_o(z, θ̂))"))
    rows += [
        Controller("fixed_safety", "fixed", "fixed log10 ω1 = [−1.0, 0.0] (safety)", (-1.0, 0.0)),
        Controller("fixed_time", "fixed", "fixed log10 ω1 = [−1.0, 0.5] (time)", (-1.0, 0.5)),
        Controller("fixed_accel", "fixed", "fixed log10 ω1 = [0.25, −0.25] (acceleration)",
                   (0.25, -0.25)),
        Controller("adaptive1_true", "policy_true", "adaptive #1 fed the true θ (no estimator)"),
    ]
    return rows


class _TimedPolicy:
    """``θ ↦ μ_s(θ)`` with the wall time of every query."""

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self.step_ms: list[float] = []

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        z = self.policy.mean(np.asarray(theta, float))
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        return np.asarray(z, float)


@dataclass
class Table2Setup:
    """Everything a run needs: the scenario seed and box, the CAV params, the models."""

    seed: int
    params: dict[str, Any]
    policy: dict[str, Any]
    surrogate: dict[str, Any] | None = None
    argmax_tol: float = 1e-3
    key: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not self.key:
            text = json.dumps([self.seed, self.params, self.policy, self.surrogate,
                               self.argmax_tol], sort_keys=True)
            self.key = hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def cav_params(self) -> CavParams:
        return CavParams.model_validate(self.params)

    def theta_box(self) -> tuple[list[float], list[float]]:
        ctx = self.policy["contexts"]
        return [float(c["low"]) for c in ctx], [float(c["high"]) for c in ctx]

    def scenario(self, index: int) -> Scenario:
        lo, hi = self.theta_box()
        return scenario_at(index, self.seed, self.cav_params, lo, hi)


_MODELS: dict[str, tuple[Policy, MeanArgmax | None]] = {}


def _models(setup: Table2Setup) -> tuple[Policy, MeanArgmax | None]:
    """The numpy policy and the adaptive #2 solver, built once per process."""
    got = _MODELS.get(setup.key)
    if got is None:
        argmax = None
        if setup.surrogate is not None:
            from ctxcore.models.surrogate import Surrogate

            argmax = MeanArgmax(Surrogate.from_dict(setup.surrogate), tol=setup.argmax_tol,
                                seed=setup.seed)
        got = _MODELS[setup.key] = (Policy(setup.policy), argmax)
    return got


@cache
def _blas_controller() -> ThreadpoolController:
    """The process's one ``threadpoolctl`` controller, built at its first run."""
    return ThreadpoolController()


def _one_blas_thread() -> Any:
    """One BLAS thread for a run: its matrices are tiny, and OpenBLAS threads spinning on a busy
    machine made the adaptive #2 argmax 30× slower. The ``threadpoolctl`` controller is built
    once per process (at its first run, once numpy, torch and CasADi are loaded): building one
    scans the loaded shared libraries, ~3 ms, which was 7 % of an average Table II run when
    ``threadpool_limits`` built one per run; ``limit`` on it only sets and restores the thread
    counts (~0.02 ms)."""
    return _blas_controller().limit(limits=1, user_api="blas")


def run_one(setup: Table2Setup, controller: Controller, scenario: Scenario
            ) -> tuple[Trajectory, dict[str, Any]]:
    """One closed-loop run of ``controller`` on ``scenario``: its trajectory and its record."""
    policy, argmax = _models(setup)
    params = setup.cav_params.model_copy(update={"estimate_online": controller.online})
    theta = np.asarray(scenario.theta, float)
    z = np.zeros(policy.variables.dim)
    fn: Callable[[np.ndarray], np.ndarray] | None = None
    timed: _TimedPolicy | MeanArgmax | None = None
    if controller.kind in ("policy", "policy_true"):
        fn = timed = _TimedPolicy(policy)
    elif controller.kind == "argmax":
        if argmax is None:
            raise ValueError("adaptive #2 needs the study's surrogate")
        argmax.reset()
        fn = timed = argmax
    elif controller.kind == "fixed":
        assert controller.z is not None
        z = np.asarray(controller.z, float)
    else:
        raise ValueError(f"unknown controller kind {controller.kind!r}")
    with _one_blas_thread():
        t0 = time.perf_counter()
        traj = simulate(params, z, theta, scenario.seed, state0=np.asarray(scenario.state0),
                        policy=fn)
        seconds = time.perf_counter() - t0
    m = run_metrics(traj, params)
    x0 = scenario.state0
    rec: dict[str, Any] = {
        "controller": controller.name, "index": scenario.index, "seed": scenario.seed,
        "p1": x0[0], "v1": x0[1], "p2": x0[2], "v2": x0[3],
        **{f"theta{k + 1}": t for k, t in enumerate(scenario.theta)},
        **{k: m[k] for k in ("value", "travel_time", "accel_integral", "mean_abs_accel",
                             "min_distance", "g_coll", "safe", "exited", "fallbacks")},
        "steps": int(traj.a.shape[1]),
        "argmax_solves": argmax.solves if controller.kind == "argmax" and argmax else 0,
        "argmax_full": argmax.full_solves if controller.kind == "argmax" and argmax else 0,
        "seconds": seconds,
    }
    hist = {"mpc": histogram(traj.mpc_ms), "irl": histogram(traj.irl_ms)}
    if isinstance(timed, _TimedPolicy):
        hist["policy"] = histogram(timed.step_ms)
    elif isinstance(timed, MeanArgmax):
        hist["argmax"] = histogram(timed.step_ms)
        hist["argmax_solve"] = histogram(timed.solve_ms)
    rec["hist"] = hist
    return traj, rec
