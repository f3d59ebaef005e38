"""Outer-loop context sampling: log-det of the solution model's covariance (paper eq. 9)."""

from __future__ import annotations

import numpy as np
import torch

from ctxcore import Box
from ctxcore.models.common import DTYPE, get_params
from ctxcore.models.solution import SolutionModel, joint_covariance


def test_logdet_picks_the_far_region():
    contexts = Box.from_bounds([(0, 1), (0, 1)], names=["a", "b"])
    variables = Box.from_bounds([(0, 1), (0, 1)], names=["x", "y"])
    sm = SolutionModel(contexts, variables)
    rng = np.random.default_rng(0)
    for _ in range(8):  # every sample in the corner [0, 0.2]²
        t = 0.2 * rng.random(2)
        sm.add(t, np.array([0.3 + t[0], 0.6 - t[1]]))
    sm.fit(seed=0)
    for sampling in ("logdet", "trace"):
        theta = sm.next_context(sampling, seed=1)
        assert np.linalg.norm(theta) > 0.9, (sampling, theta)  # the far side of the box


def correlated_model() -> SolutionModel:
    """Two almost perfectly correlated outputs (ρ = 0.999), three solutions, no fit."""
    contexts = Box.from_bounds([(0, 1)], names=["t"])
    variables = Box.from_bounds([(0, 1), (0, 1)], names=["x", "y"])
    sm = SolutionModel(contexts, variables)
    for t in [0.18, 0.74, 0.78]:
        z = 0.5 + 0.2 * np.sin(3 * t)
        sm.add(np.array([t]), np.array([z, z]))
    params = get_params(sm.model)
    rho = 0.999
    params["likelihood.raw_task_noises"] = [1.5e-5, 1.4e-5]
    params["covar_module.task_covar_module.covar_factor"] = [[1.0, 0.0],
                                                             [rho, np.sqrt(1 - rho**2)]]
    params["covar_module.task_covar_module.raw_var"] = [-12.0, -12.0]
    params["covar_module.data_covar_module.raw_lengthscale"] = [[0.6]]
    sm.load(params)
    return sm


def information_gain(sm: SolutionModel, theta: float) -> float:
    """I(z*(θ); f) = ½ log det(I + D⁻¹Σ(θ)) with Σ built by hand from eq. (3) in numpy."""
    m = sm.model
    with torch.no_grad():
        B = m.covar_module.task_covar_module.covar_matrix.to_dense().numpy()
        ls = float(m.covar_module.data_covar_module.lengthscale)
        D = m.likelihood.task_noises.numpy().ravel()
    X = np.array(sm.thetas)[:, 0]

    def k(a, b):
        r = np.abs(a[:, None] - b[None, :]) / ls
        return (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r)

    n = len(X)
    KM = np.kron(B, k(X, X)) + np.kron(np.diag(D), np.eye(n))
    ks = np.kron(B, k(np.array([theta]), X))
    sigma = B - ks @ np.linalg.solve(KM, ks.T)
    return 0.5 * np.linalg.slogdet(np.eye(2) + sigma / D[:, None])[1]


def test_logdet_and_trace_differ_and_logdet_is_right():
    sm = correlated_model()
    grid = np.linspace(0, 1, 201)[:, None]
    logdet = sm.criterion("logdet", grid)
    trace = sm.criterion("trace", grid)
    t_logdet, t_trace = grid[np.argmax(logdet), 0], grid[np.argmax(trace), 0]
    # Trace chases the largest variance, in a gap where the two outputs move as one; log-det
    # goes where the solution carries the most information jointly.
    assert abs(t_logdet - t_trace) > 0.3, (t_logdet, t_trace)
    ig_logdet, ig_trace = information_gain(sm, t_logdet), information_gain(sm, t_trace)
    assert ig_logdet > ig_trace + 0.01, (ig_logdet, ig_trace)
    # The continuous optimizer agrees with the grid.
    assert abs(sm.next_context("logdet", seed=0)[0] - t_logdet) < 0.02
    assert abs(sm.next_context("trace", seed=0)[0] - t_trace) < 0.02
    # And the criterion is the information gain up to a constant, at every grid point.
    ig = np.array([information_gain(sm, t) for t in grid[::20, 0]])
    const = 0.5 * logdet[::20] - ig
    np.testing.assert_allclose(const, const[0], atol=1e-6)


def test_joint_covariance_is_psd_with_correlation():
    sm = correlated_model()
    X = torch.tensor(np.linspace(0, 1, 11)[:, None, None], dtype=DTYPE)
    with torch.no_grad():
        cov = joint_covariance(sm.model, X).numpy()
    eig = np.linalg.eigvalsh(cov)
    assert np.all(eig > -1e-12)
    corr = cov[:, 0, 1] / np.sqrt(cov[:, 0, 0] * cov[:, 1, 1])
    assert corr.max() > 0.99 and np.all(np.abs(corr) <= 1 + 1e-9)
