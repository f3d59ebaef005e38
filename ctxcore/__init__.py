"""ctxcore: learn how a controller should adapt its parameters to changing conditions.

Contextual Bayesian optimization (Le et al., paper Alg. 1–2) on BoTorch/GPyTorch: an inner BO
loop per context on a surrogate shared across contexts, an outer loop choosing the context that
maximizes the log-determinant of the solution model's covariance, and a numpy policy that serves
``θ → z*`` in microseconds. This package holds no web, SQL or queue code.

Public names are imported lazily, so ``import ctxcore`` is cheap (worker processes that only
run simulations never load torch).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS = {
    "Box": "ctxcore.space",
    "Dim": "ctxcore.space",
    "StudySpec": "ctxcore.spec",
    "StudyDriver": "ctxcore.driver",
    "Request": "ctxcore.driver",
    "Observation": "ctxcore.driver",
    "Solution": "ctxcore.driver",
    "run_study": "ctxcore.study",
    "StudyResult": "ctxcore.study",
    "Evaluation": "ctxcore.study",
    "Policy": "ctxcore.policy",
    "Prediction": "ctxcore.policy",
    "Surrogate": "ctxcore.models.surrogate",
    "SolutionModel": "ctxcore.models.solution",
    "Executor": "ctxcore.executors",
    "InProcessExecutor": "ctxcore.executors",
    "ProcessPoolExecutor": "ctxcore.executors",
    "policy_error": "ctxcore.metrics",
    "CtxError": "ctxcore.errors",
    "SpecError": "ctxcore.errors",
    "ObjectiveError": "ctxcore.errors",
    "StudyStateError": "ctxcore.errors",
}

__all__ = [
    "Box",
    "CtxError",
    "Dim",
    "Evaluation",
    "Executor",
    "InProcessExecutor",
    "ObjectiveError",
    "Observation",
    "Policy",
    "Prediction",
    "ProcessPoolExecutor",
    "Request",
    "Solution",
    "SolutionModel",
    "SpecError",
    "StudyDriver",
    "StudyResult",
    "StudySpec",
    "StudyStateError",
    "Surrogate",
    "objectives",
    "policy_error",
    "run_study",
]


def __getattr__(name: str) -> Any:
    if name == "objectives":
        return importlib.import_module("ctxcore.objectives")
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ctxcore' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs
    from ctxcore import objectives
    from ctxcore.driver import Observation, Request, Solution, StudyDriver
    from ctxcore.errors import CtxError, ObjectiveError, SpecError, StudyStateError
    from ctxcore.executors import Executor, InProcessExecutor, ProcessPoolExecutor
    from ctxcore.metrics import policy_error
    from ctxcore.models.solution import SolutionModel
    from ctxcore.models.surrogate import Surrogate
    from ctxcore.policy import Policy, Prediction
    from ctxcore.space import Box, Dim
    from ctxcore.spec import StudySpec
    from ctxcore.study import Evaluation, StudyResult, run_study
