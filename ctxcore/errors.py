"""Typed exceptions of ctxcore.

Every error a user can cause derives from :class:`CtxError`, so callers (the CLI, the REST
service) can turn it into a clear message without catching unrelated bugs.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Protocol


class CtxError(Exception):
    """Base class of every ctxcore error."""


class SpecError(CtxError, ValueError):
    """A study spec, space or parameter is invalid; the message names the field."""


class ObjectiveError(CtxError):
    """An objective could not be found, built or evaluated."""


class UnknownObjectiveError(ObjectiveError, KeyError):
    """No objective is registered under the given name and it is not an import path."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable.
        return str(self.args[0]) if self.args else ""


class ObjectiveValueError(ObjectiveError, ValueError):
    """An objective returned something that is not a finite number or a mapping with `value`."""


class StudyStateError(CtxError, RuntimeError):
    """An ask/tell call does not fit the study's state (for example a tell for a stale request)."""


class NotFittedError(CtxError, RuntimeError):
    """A model or policy was used before it had any data."""


class ExecutorError(CtxError, RuntimeError):
    """Base class of the errors an executor raises about itself, not about the objective."""


class BatchLost(ExecutorError):
    """A batch was lost through no fault of its own (its worker or the broker went away while it
    was queued or running). The batch runner resubmits it without counting an attempt."""


class ExecutorUnavailable(ExecutorError):
    """The executor cannot take work right now (the broker is unreachable); try again later."""


class WorkerLost(ExecutorError):
    """The worker process running a batch died (killed, out of memory). Counted as a failed
    attempt, since the batch itself may be what killed it."""


# -- pydantic validation errors as messages naming the field ------------------------------------
#: The first part of a request error's location that names where, not which field.
REQUEST_PARTS = ("body", "query", "path", "header")


class _HasErrors(Protocol):
    def errors(self) -> Any: ...


def field_errors(exc: _HasErrors, prefix: str = "", *,
                 request: bool = False) -> list[dict[str, str]]:
    """Every error of a pydantic ``ValidationError`` (or FastAPI ``RequestValidationError``) as
    ``{"field", "message", "type"}``: ``field`` the error's location joined by dots after
    ``prefix`` (``request``: without a leading :data:`REQUEST_PARTS` part; ``spec`` when
    empty), ``message`` pydantic's without its ``Value error, `` prefix."""
    out = []
    for err in exc.errors():
        parts = [str(p) for p in err["loc"]]
        if request and parts and parts[0] in REQUEST_PARTS:
            parts = parts[1:]
        field = ".".join([prefix, *parts] if prefix else parts) or "spec"
        out.append({"field": field, "message": str(err["msg"]).removeprefix("Value error, "),
                    "type": str(err["type"])})
    return out


def join_field_errors(errors: Iterable[Mapping[str, str]]) -> str:
    """``field: message`` of each of :func:`field_errors`, joined by ``; ``."""
    return "; ".join(f"{e['field']}: {e['message']}" for e in errors)


def validation_message(exc: _HasErrors, prefix: str = "") -> str:
    """One message naming every bad field of a validation error (see :func:`field_errors`)."""
    return join_field_errors(field_errors(exc, prefix))
