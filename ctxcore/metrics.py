"""Quality metrics of a learned policy ``theta -> z*`` on objectives with a known optimum."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ctxcore.errors import ObjectiveError, SpecError
from ctxcore.objectives.registry import ObjectiveHandle
from ctxcore.space import Box, ContextDistribution

__all__ = ["KnownOptimumObjective", "PolicyLike", "PolicyError", "PolicyPrediction",
           "normalized_regret", "policy_error"]


class PolicyPrediction(Protocol):
    """What ``PolicyLike.predict`` returns: anything with a ``mean`` of shape ``(n, d_z)``."""

    @property
    def mean(self) -> Any:  # numpy array, or a tensor convertible to one
        ...


class PolicyLike(Protocol):
    """A learned policy: ``predict(theta)`` for contexts ``(n, d_t)``."""

    def predict(self, theta: np.ndarray) -> PolicyPrediction:
        ...


@runtime_checkable
class KnownOptimumObjective(Protocol):
    """An objective whose true minimizer and noise-free values are known (the synthetic ones)."""

    variables: Box
    contexts: Box

    def optimum(self, theta: np.ndarray) -> np.ndarray:
        ...

    def noiseless(self, z: np.ndarray, theta: np.ndarray) -> np.ndarray:
        ...


#: Contexts where ``max_z f - f*`` is below this are flat: every z is optimal, regret 0.
FLAT_RANGE = 1e-12


@dataclass(frozen=True)
class PolicyError:
    """How far a policy is from the true optimum on held-out contexts.

    Attributes
    ----------
    mean_error, max_error : float
        Mean and max over contexts of ``|(mu - z*) / width|_2``, the Euclidean distance in units
        of the variable box (each coordinate divided by its box width).
    mean_regret : float
        Mean over contexts of ``f(clip(mu), theta) - f(z*, theta)`` (noise-free; >= 0 up to
        rounding for a minimized objective).
    mean_normalized_regret, median_normalized_regret : float or None
        Mean and median over contexts of ``(f(clip(mu)) - f*) / (max_z f - f*)``: 0 at the
        optimum, 1 at the worst z of the box, so contexts where ``f`` barely depends on ``z``
        weigh no more than others (0 where the range is below :data:`FLAT_RANGE`). ``None``
        when the objective has no ``worst(theta)``.
    n_test : int
        Number of held-out contexts.
    """

    mean_error: float
    max_error: float
    mean_regret: float
    n_test: int
    mean_normalized_regret: float | None = None
    median_normalized_regret: float | None = None


def normalized_regret(objective: KnownOptimumObjective, z: np.ndarray,
                      theta: np.ndarray) -> np.ndarray:
    """``(f(z, θ) - f*(θ)) / (max_z f(·, θ) - f*(θ))`` per row, noise-free, ``(n,)``.

    ``objective`` needs ``worst(theta)`` (the maximum over the box) besides ``optimum`` and
    ``noiseless``; ``z`` is clipped into the box first. Rows whose range is below
    :data:`FLAT_RANGE` get 0 (every z is optimal there).
    """
    z = objective.variables.clip(np.atleast_2d(z))
    theta = np.atleast_2d(theta)
    f = np.asarray(objective.noiseless(z, theta), dtype=float)
    best = np.asarray(objective.noiseless(objective.optimum(theta), theta), dtype=float)
    span = np.asarray(objective.worst(theta), dtype=float) - best  # type: ignore[attr-defined]
    flat = span < FLAT_RANGE
    return np.where(flat, 0.0, (f - best) / np.where(flat, 1.0, span))


def _resolve(objective: object) -> KnownOptimumObjective:
    obj = objective.objective() if isinstance(objective, ObjectiveHandle) else objective
    label = objective.name if isinstance(objective, ObjectiveHandle) else type(obj).__name__
    if not callable(getattr(obj, "optimum", None)):
        raise ObjectiveError(
            f"policy_error needs an objective with a known optimum: {label!r} has no "
            "'optimum(theta)' method (use a synthetic objective, e.g. 'synthetic.smooth')")
    missing = [a for a in ("noiseless", "variables", "contexts") if not hasattr(obj, a)]
    if missing:
        raise ObjectiveError(
            f"policy_error needs 'noiseless', 'variables' and 'contexts' on the objective; "
            f"{label!r} lacks {', '.join(missing)}")
    return obj  # type: ignore[return-value]


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=float)


def policy_error(
    policy: PolicyLike, objective: KnownOptimumObjective | ObjectiveHandle, n_test: int = 200,
    seed: int = 0, distribution: ContextDistribution | None = None,
) -> PolicyError:
    """Distance and regret of a policy's mean prediction against the true optimum.

    Parameters
    ----------
    policy : PolicyLike
        Anything with ``predict(theta)`` returning an object whose ``.mean`` has shape
        ``(n, d_z)`` for ``theta`` of shape ``(n, d_t)``.
    objective : objective instance or ObjectiveHandle
        An objective with ``optimum``, ``noiseless``, ``variables`` and ``contexts`` (the
        synthetic ones), or a handle from :func:`ctxcore.objectives.get` building one.
    n_test : int
        Number of held-out contexts, drawn from ``distribution``.
    seed : int
        Seed of ``numpy.random.default_rng`` for those contexts.
    distribution : ContextDistribution, optional
        Where the contexts occur (a study's ``StudySpec.context_distribution``, over the
        objective's context box); uniform over ``objective.contexts`` when omitted.

    Returns
    -------
    PolicyError

    Raises
    ------
    ObjectiveError
        If the objective has no known optimum (or no noise-free evaluation).
    SpecError
        If ``n_test < 1``, the distribution is over another box than the objective's contexts,
        or the policy's prediction has the wrong shape.
    """
    if int(n_test) < 1:
        raise SpecError(f"n_test must be >= 1, got {n_test}")
    n_test = int(n_test)
    obj = _resolve(objective)
    d_z = obj.variables.dim
    if distribution is None:
        distribution = ContextDistribution(obj.contexts)
    # the bounds, not Box.__eq__: a study may name the objective's contexts its own way
    elif (distribution.box.dim != obj.contexts.dim
          or not np.allclose(distribution.box.bounds, obj.contexts.bounds, rtol=1e-12)):
        raise SpecError(f"the context distribution is over the box {distribution.box}, the "
                        f"objective's contexts are {obj.contexts}: build it from the study's "
                        "spec of this objective (StudySpec.context_distribution)")
    thetas = distribution.sample(np.random.default_rng(seed), n_test)  # (n, d_t)

    mu = _to_numpy(policy.predict(thetas).mean)
    if mu.ndim == 1 and d_z == 1 and mu.shape[0] == n_test:
        mu = mu[:, None]
    if mu.shape != (n_test, d_z):
        raise SpecError(f"policy.predict(theta).mean has shape {mu.shape}, expected "
                        f"({n_test}, {d_z})")
    z_star = np.asarray(obj.optimum(thetas), dtype=float).reshape(n_test, d_z)

    err = np.linalg.norm((mu - z_star) / obj.variables.width, axis=1)  # (n,)
    regret = (np.asarray(obj.noiseless(obj.variables.clip(mu), thetas), dtype=float)
              - np.asarray(obj.noiseless(z_star, thetas), dtype=float))  # (n,)
    nreg = (normalized_regret(obj, mu, thetas) if callable(getattr(obj, "worst", None))
            else None)
    return PolicyError(
        mean_error=float(err.mean()), max_error=float(err.max()),
        mean_regret=float(regret.mean()), n_test=n_test,
        mean_normalized_regret=None if nreg is None else float(nreg.mean()),
        median_normalized_regret=None if nreg is None else float(np.median(nreg)))
