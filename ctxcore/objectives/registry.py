"""The objective registry: names to factories, resolved the same way in every process.

An *objective* is a callable ``f(z, theta, seed) -> float | Mapping[str, float]``; a mapping
carries ``value`` plus any extra per-run metrics. Objectives are referred to by name (a registered
name, or ``"package.module:callable"``) plus a dict of params, so that an executor sends only that
small reference to another process or machine and the callable is rebuilt there
(:class:`ObjectiveHandle`).
"""

from __future__ import annotations

import importlib
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel, ValidationError

from ctxcore.errors import (
    ObjectiveError,
    ObjectiveValueError,
    SpecError,
    UnknownObjectiveError,
    validation_message,
)

ObjectiveFn = Callable[[np.ndarray, np.ndarray, int], "float | Mapping[str, float]"]

#: Modules whose import registers the built-in objectives.
_BUILTIN_MODULES = ("ctxcore.objectives.synthetic", "ctxcore.objectives.cav")


class Objective(Protocol):
    """What a registered factory returns: a per-run callable, optionally with a known optimum."""

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> float | Mapping[str, float]:
        ...


@dataclass(frozen=True)
class ObjectiveInfo:
    """One registry entry."""

    name: str
    factory: Callable[..., Objective]
    params_model: type[BaseModel] | None = None
    description: str = ""


_REGISTRY: dict[str, ObjectiveInfo] = {}


def register(
    name: str, *, params_model: type[BaseModel] | None = None, description: str = ""
) -> Callable[[Callable[..., Objective]], Callable[..., Objective]]:
    """Register ``factory(**params) -> objective`` under ``name`` (a decorator).

    Example:
        >>> @register("my.quadratic")
        ... def make(scale: float = 1.0):
        ...     return lambda z, theta, seed: scale * float(((z - theta) ** 2).sum())
    """

    def deco(factory: Callable[..., Objective]) -> Callable[..., Objective]:
        _REGISTRY[name] = ObjectiveInfo(name, factory, params_model, description or
                                        (factory.__doc__ or "").strip().split("\n")[0])
        return factory

    return deco


def load_builtins() -> None:
    """Import (once) the modules that register the built-in objectives.

    Any lookup does this itself; a process that forks workers calls it first so that every
    child starts with them imported (``services.worker.tasks``)."""
    for module in _BUILTIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a built-in module not shipped yet
            if exc.name != module:
                raise


def names() -> list[str]:
    """Every registered objective name, sorted."""
    load_builtins()
    return sorted(_REGISTRY)


def info(name: str) -> ObjectiveInfo:
    """The registry entry of ``name``; raises :class:`UnknownObjectiveError` with the choices."""
    load_builtins()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise UnknownObjectiveError(
            f"unknown objective {name!r}: registered objectives are {', '.join(sorted(_REGISTRY))}"
            ", or give an import path 'package.module:callable'"
        ) from None


def validate_params(name: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """Validate ``params`` with the objective's own model; returns the completed params.

    Raises :class:`SpecError` naming the offending parameter.
    """
    if ":" in name:
        if params:
            raise SpecError(
                f"objective.params: an import-path objective {name!r} takes no params (got "
                f"{sorted(params)}); bind them in your callable instead"
            )
        return {}
    entry = info(name)
    if entry.params_model is None:
        if params:
            raise SpecError(f"objective.params: objective {name!r} takes no params, got "
                            f"{sorted(params)}")
        return {}
    try:
        return entry.params_model.model_validate(dict(params)).model_dump(mode="json")
    except ValidationError as exc:
        raise SpecError(validation_message(exc, "objective.params")) from None


def _import_callable(path: str) -> Objective:
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise UnknownObjectiveError(f"objective {path!r} is not 'package.module:callable'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise UnknownObjectiveError(f"objective {path!r}: cannot import {module_name!r}: {exc}") \
            from None
    obj = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise UnknownObjectiveError(
                f"objective {path!r}: module {module_name!r} has no attribute {attr!r}"
            ) from None
    if not callable(obj):
        raise UnknownObjectiveError(f"objective {path!r} is not callable")
    return obj  # type: ignore[return-value]


def build(name: str, params: Mapping[str, Any] | None = None) -> Objective:
    """Build the objective callable itself (no caching; see :class:`ObjectiveHandle`)."""
    params = dict(params or {})
    if ":" in name:
        validate_params(name, params)
        return _import_callable(name)
    entry = info(name)
    clean = validate_params(name, params)
    try:
        return entry.factory(**clean)
    except ObjectiveError:
        raise
    except Exception as exc:  # surface a factory failure with its name
        raise ObjectiveError(f"objective {name!r} could not be built: {exc}") from exc


_CACHE: dict[str, Objective] = {}


@dataclass(frozen=True)
class ObjectiveHandle:
    """A picklable reference ``(name, params)`` that builds its objective once per process.

    Calling it evaluates one run and returns a normalized result dict (see
    :func:`normalize_result`). Sending a handle to a worker sends two small fields, not state.
    """

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> str:
        return self.name + "|" + json.dumps(dict(self.params), sort_keys=True)

    def objective(self) -> Objective:
        fn = _CACHE.get(self.key)
        if fn is None:
            fn = _CACHE[self.key] = build(self.name, self.params)
        return fn

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
        out = self.objective()(np.asarray(z, float), np.asarray(theta, float), int(seed))
        return normalize_result(out)

    def __getstate__(self) -> dict[str, Any]:
        return {"name": self.name, "params": dict(self.params)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        object.__setattr__(self, "name", state["name"])
        object.__setattr__(self, "params", state["params"])


def get(name: str, **params: Any) -> ObjectiveHandle:
    """The objective registered as ``name`` (or an import path) with ``params``.

    The handle validates its params now, builds lazily, and returns ``{"value": ..., ...}``.

    Example:
        >>> f = get("synthetic.smooth")
        >>> f([0.0, 0.0, 0.0], [1.0, 5.0], seed=0)["value"]  # doctest: +SKIP
    """
    clean = validate_params(name, params)
    if ":" in name:
        _import_callable(name)  # fail now, with the reason, rather than in a worker
    return ObjectiveHandle(name, clean)


#: The key of a run result that names each metric dropped by :func:`normalize_result` and why
#: (``{"extra": "non-finite value nan"}``); reserved, an objective may not return it.
DROPPED_KEY = "dropped_metrics"


def normalize_result(out: float | Mapping[str, float]) -> dict[str, Any]:
    """Turn an objective's return into ``{"value": float, **metrics}``; reject non-finite values.

    Raises :class:`ObjectiveValueError` when ``value`` is missing, not a number, NaN or infinite.
    A NaN or infinite *extra* metric does not fail the run: it becomes ``None`` and
    ``result["dropped_metrics"]`` names it with the reason (JSON has no NaN; PostgreSQL refuses
    it and SQLite would store text no reader parses). ``summarize_runs`` skips such values.
    """
    dropped: dict[str, str] = {}
    if isinstance(out, Mapping):
        if "value" not in out:
            raise ObjectiveValueError(
                f"objective returned a mapping without 'value' (keys: {sorted(out)})")
        previous = out.get(DROPPED_KEY, {})  # normalizing a normalized result changes nothing
        if not isinstance(previous, Mapping) or not all(
                out.get(k, 0) is None and isinstance(r, str) for k, r in previous.items()):
            raise ObjectiveValueError(f"objective returned the reserved key {DROPPED_KEY!r}")
        dropped.update(previous)
        result: dict[str, Any] = {}
        for key, val in out.items():
            if key == DROPPED_KEY:
                continue
            if key in previous:
                result[str(key)] = None
                continue
            try:
                num = float(val)
            except (TypeError, ValueError):
                raise ObjectiveValueError(
                    f"objective returned a non-numeric metric {key!r}={val!r}") from None
            if key != "value" and not math.isfinite(num):
                result[str(key)] = None
                dropped[str(key)] = f"non-finite value {num}"
            else:
                result[str(key)] = num
    else:
        try:
            result = {"value": float(out)}
        except (TypeError, ValueError):
            raise ObjectiveValueError(f"objective returned {out!r}, not a number") from None
    if not math.isfinite(result["value"]):
        raise ObjectiveValueError(f"objective returned a non-finite value {result['value']}")
    if dropped:
        result[DROPPED_KEY] = dropped
    return result
