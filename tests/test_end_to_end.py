"""End to end on synthetic objectives with known optima, small budgets.

Thresholds are about twice what these exact specs measured on the development machine (the
runs are deterministic, so a regression, not noise, is what trips them); the figures are in the
README. For scale: a constant policy at the centre of the variable box is off by 0.064 box widths
on ``synthetic.quadratic1d`` and 0.448 on ``synthetic.nonsmooth``.
"""

from __future__ import annotations

import numpy as np
import pytest

import ctxcore
from ctxcore.metrics import policy_error
from ctxcore.objectives import get


def run(name: str, seed: int, sampling: str, outer: dict, inner: dict, **extra) -> float:
    obj = get(name).objective()
    spec = ctxcore.StudySpec.model_validate({
        "name": "e2e", "seed": seed,
        "objective": {"name": name, "simulations": 1, "batch_size": 1},
        "contexts": obj.contexts.to_list(), "variables": obj.variables.to_list(),
        "outer": {**outer, "sampling": sampling}, "inner": inner, **extra,
    })
    result = ctxcore.run_study(spec)
    return policy_error(result.policy, obj, n_test=200, seed=0).mean_error


class ConstantPolicy:
    def __init__(self, value: np.ndarray) -> None:
        self.value = value

    def predict(self, theta: np.ndarray):  # noqa: ANN201 - the Prediction protocol
        class P:
            mean = np.broadcast_to(self.value, (len(theta), len(self.value)))
        return P()


def _test_contexts(obj, n: int, seed: int) -> np.ndarray:
    """The held-out contexts ``policy_error`` documents: uniform on the box, ``default_rng``."""
    low, high = obj.contexts.low, obj.contexts.high
    return low + np.random.default_rng(seed).random((n, len(low))) * (high - low)


def test_constant_policy_reference_quadratic1d_closed_form():
    """z*(t) = 0.5 + 0.3 sin 3t lies inside [-1, 2], so the centre z = 0.5 is off by
    0.3 |sin 3t| / 3 box widths: E over t ~ U[0, 2] is 0.1 (3 + cos 6) / 6 = 0.0660."""
    obj = get("synthetic.quadratic1d").objective()
    centre = (obj.variables.low + obj.variables.high) / 2
    assert centre.tolist() == [0.5]
    t = _test_contexts(obj, 200, 0)[:, 0]
    got = policy_error(ConstantPolicy(centre), obj, 200, 0).mean_error
    assert got == pytest.approx(np.mean(0.1 * np.abs(np.sin(3 * t))), abs=1e-12)
    many = policy_error(ConstantPolicy(centre), obj, 200_000, 1).mean_error
    assert many == pytest.approx(0.1 * (3 + np.cos(6.0)) / 6, abs=5e-4)  # MC sd ~7e-5


def test_constant_policy_reference_nonsmooth_brute_force():
    """On ``synthetic.nonsmooth`` the minimizer of ``w1 |z|² + w2 |z - t|²`` over the box, by a
    dense grid per coordinate (separable) on the normalized cost (w1 + w2 = 1 per context:
    the minimizer is the same and stays identifiable where both weights are tiny)."""
    obj = get("synthetic.nonsmooth").objective()
    low, high = obj.variables.low, obj.variables.high
    centre, width = (low + high) / 2, high - low
    t = _test_contexts(obj, 200, 0)
    w1 = 1 / (1 + np.exp(-10 * (t[:, 0] - 0.5)))
    w2 = 1 / (1 + np.exp(-10 * (t[:, 1] + 0.5)))
    a = (w1 / (w1 + w2))[:, None]
    z_star = np.empty_like(t)
    for i in range(2):
        grid = np.linspace(low[i], high[i], 30_001)  # step 5e-4: 3.3e-5 box widths
        cost = a * grid[None, :] ** 2 + (1 - a) * (grid[None, :] - t[:, i:i + 1]) ** 2
        z_star[:, i] = grid[np.argmin(cost, axis=1)]
    expected = np.mean(np.linalg.norm((centre - z_star) / width, axis=1))
    got = policy_error(ConstantPolicy(centre), obj, 200, 0).mean_error
    assert got == pytest.approx(expected, abs=1e-4)
    assert got == pytest.approx(0.448, abs=0.01)  # the figure the module docstring quotes


Q1D = ({"iterations": 5, "initial": 1}, {"iterations": 3, "initial": 4})


def test_quadratic1d_logdet_beats_random_over_seeds():
    logdet = [run("synthetic.quadratic1d", s, "logdet", *Q1D) for s in range(3)]
    random = [run("synthetic.quadratic1d", s, "random", *Q1D) for s in range(3)]
    assert np.mean(logdet) < 0.045, logdet
    assert np.mean(logdet) < np.mean(random), (logdet, random)


def test_nonsmooth_small_budget():
    err = run("synthetic.nonsmooth", 0, "logdet", {"iterations": 10, "initial": 3},
              {"iterations": 8, "initial": 5}, surrogate={"warp": "bilog"})
    assert err < 0.25, err
