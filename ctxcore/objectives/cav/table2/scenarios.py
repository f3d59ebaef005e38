"""The randomized scenarios of the Table II protocol (the package docstring says how)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ctxcore.objectives.cav.params import CavParams
from ctxcore.objectives.cav.sim import initial_state
from ctxcore.seeding import derive


@dataclass(frozen=True)
class Scenario:
    """One randomized run: initial state ``[p1, v1, p2, v2(, p3, v3)]`` and true HDV ``θ``."""

    index: int
    seed: int
    state0: tuple[float, ...]
    theta: tuple[float, ...]

    @classmethod
    def of_seed(cls, seed: int, theta: tuple[float, ...], params: CavParams,
                index: int = -1) -> Scenario:
        """The scenario of simulation seed ``seed`` and true θ: what a worker rebuilds from a
        run's ``(θ, seed)`` (the initial state is a function of the seed alone)."""
        x0 = initial_state(params.model_copy(update={"initial": "random"}), seed)
        return cls(int(index), int(seed), tuple(map(float, x0)), tuple(map(float, theta)))


def scenario_at(index: int, seed: int, params: CavParams,
                theta_low: Sequence[float] = (-2.0, -2.0),
                theta_high: Sequence[float] = (2.0, 2.0)) -> Scenario:
    """Scenario ``index`` of the evaluation seeded ``seed`` (package docstring)."""
    sim_seed = derive(seed, "evaluate-scenario", index)
    rng = np.random.default_rng(derive(seed, "evaluate-theta", index))
    theta = rng.uniform(np.asarray(theta_low, float), np.asarray(theta_high, float))
    return Scenario.of_seed(sim_seed, tuple(map(float, theta)), params, index)


def make_scenarios(n: int, seed: int, params: CavParams,
                   theta_low: Sequence[float] = (-2.0, -2.0),
                   theta_high: Sequence[float] = (2.0, 2.0)) -> list[Scenario]:
    """The first ``n`` scenarios of the evaluation seeded ``seed``."""
    return [scenario_at(i, seed, params, theta_low, theta_high) for i in range(n)]


def scenario_hash(scenarios: Iterable[Scenario]) -> str:
    """First 12 hex digits of the SHA-256 of the scenario list's JSON (floats round-trip)."""
    text = json.dumps([asdict(s) for s in scenarios], separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]
