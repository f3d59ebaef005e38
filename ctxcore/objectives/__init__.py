"""Objectives: the registry and the built-in ones (synthetic benchmarks, the CAV example).

``ctxcore.objectives.get(name, **params)`` returns a picklable callable
``f(z, theta, seed) -> {"value": ..., **metrics}``.
"""

from ctxcore.objectives.registry import (
    Objective,
    ObjectiveHandle,
    ObjectiveInfo,
    build,
    get,
    info,
    names,
    normalize_result,
    register,
    validate_params,
)

__all__ = [
    "Objective",
    "ObjectiveHandle",
    "ObjectiveInfo",
    "build",
    "get",
    "info",
    "names",
    "normalize_result",
    "register",
    "validate_params",
]
