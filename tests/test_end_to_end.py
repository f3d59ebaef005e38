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


@pytest.mark.parametrize(("name", "error"), [("synthetic.quadratic1d", 0.064),
                                             ("synthetic.nonsmooth", 0.448)])
def test_constant_policy_reference(name, error):
    obj = get(name).objective()
    centre = (obj.variables.low + obj.variables.high) / 2
    assert policy_error(ConstantPolicy(centre), obj, 200, 0).mean_error == pytest.approx(error,
                                                                                         abs=0.01)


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
