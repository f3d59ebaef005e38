"""``MeanArgmax.solve`` against the algorithm it replaced, kept here as the reference.

The reference is the solve of ``ctxcore.models.surrogate_mean`` before issue 12's speed-up
(commit 4eb10e6): the design's ``μ_o`` through a ``(n_design, N, d_z)`` difference array, its
own copy of the closed-form gradient, scipy L-BFGS-B from the same starts. The surrogate is the
study's real one (``docs/results/surrogate.json``): its first 100 training points for the 500-θ
comparison (a fast test), all 600 for a few θ.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ctxcore.models.surrogate import Surrogate
from ctxcore.models.surrogate_mean import MeanArgmax, _dk_over_d
from ctxcore.policy import kernel_values

SURROGATE = Path(__file__).resolve().parent.parent / "docs" / "results" / "surrogate.json"


def _surrogate(n: int) -> Surrogate:
    d = json.loads(SURROGATE.read_text())
    d.update(X=d["X"][:n], y=d["y"][:n], outer=d["outer"][:n])
    return Surrogate.from_dict(d)


def _reference_solve(solver: MeanArgmax, theta: np.ndarray,
                     warm: np.ndarray | None = None) -> np.ndarray:
    """The old ``MeanArgmax.solve``, verbatim but for its own value and gradient code."""
    from scipy.optimize import minimize

    m, design, variables = solver.mean, solver._design, solver.variables
    w = m.weights(theta)
    diff = (design[:, None, :] - m._Z[None]) / m._ls_z
    d = np.sqrt((diff * diff).sum(-1))
    scores = m._y_mean + m._y_std * (m._c + kernel_values(m.kernel, d) @ w)
    if warm is None:
        starts = [design[i] for i in np.argsort(-scores)[:3]]
    else:
        starts = [variables.to_unit(warm), design[int(np.argmax(scores))]]

    def fun(zu: np.ndarray) -> tuple[float, np.ndarray]:
        diff = (zu[None, :] - m._Z) / m._ls_z
        d = np.sqrt((diff * diff).sum(-1))
        f = m._y_mean + m._y_std * (m._c + kernel_values(m.kernel, d) @ w)
        g = m._y_std * ((_dk_over_d(m.kernel, d) * w) @ (diff / m._ls_z))
        return -float(f), -g

    best_f, best_z = -math.inf, starts[0]
    for s0 in starts:
        res = minimize(fun, np.clip(s0, 0.0, 1.0), jac=True, method="L-BFGS-B",
                       bounds=[(0.0, 1.0)] * len(s0), options={"maxiter": solver.maxiter})
        if -float(res.fun) > best_f:
            best_f, best_z = -float(res.fun), np.clip(res.x, 0.0, 1.0)
    return variables.clip(variables.from_unit(best_z))


def _compare(s: Surrogate, thetas: np.ndarray) -> dict[str, Any]:
    """New vs old at every θ: a global solve at even θ, a warm solve (from the previous θ's
    optimum, as a run re-solves) at odd θ."""
    solver = MeanArgmax(s)
    diffs, worse = [], []
    prev: np.ndarray | None = None
    for i, theta in enumerate(thetas):
        warm = None if i % 2 == 0 else prev
        new, old = solver.solve(theta, warm=warm), _reference_solve(solver, theta, warm=warm)
        diffs.append(float(np.max(np.abs(new - old))))
        if diffs[-1] > 1e-6:  # a tie of μ_o: the new z must be as good
            w = solver.mean.weights(theta)
            mu = solver.mean.value(s.variables.to_unit(np.array([new, old])), w)
            worse.append(float(mu[1] - mu[0]))
        prev = old
    return {"cases": len(diffs), "max_diff": max(diffs),
            "differing": sum(d > 1e-6 for d in diffs), "worse_by": max(worse, default=0.0)}


@pytest.mark.parametrize(("n", "count"), [(100, 500), (600, 20)])
def test_mean_argmax_equals_the_old_algorithm(n: int, count: int) -> None:
    from threadpoolctl import threadpool_limits

    s = _surrogate(n)
    thetas = np.random.default_rng(n).uniform(-2.0, 2.0, (count, 2))  # the context box
    with threadpool_limits(limits=1, user_api="blas"):  # as a run does (table2.controllers)
        got = _compare(s, thetas)
    assert got["cases"] == count
    assert got["worse_by"] <= 1e-9, got
    # the same starts and the same L-BFGS-B runs: the same z on every case
    assert got["differing"] == 0, got
