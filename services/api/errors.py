"""Service errors; the app turns each into its HTTP status with a ``detail`` message."""

from __future__ import annotations


class ServiceError(Exception):
    """Base of the errors a request can cause."""

    status_code = 400

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class NotFound(ServiceError):
    """The study (or version) does not exist."""

    status_code = 404


class Conflict(ServiceError):
    """The request does not fit the study's state (a lifecycle transition, no policy yet)."""

    status_code = 409


class Invalid(ServiceError):
    """A parameter is malformed (e.g. a context of the wrong length)."""

    status_code = 422


class FieldInvalid(Invalid):
    """A request field is refused after validation (e.g. an objective outside the allowlist);
    answered like a validation error: ``{"detail": "field: message", "errors": [...]}``."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


def failure_message(exc: BaseException) -> str:
    """A study's ``error`` text for an unexpected exception: ``Type: message``, but for a
    database error only the driver's first line (SQLAlchemy's text carries the SQL statement
    and its parameters, which are no user's business), e.g. ``database error (DataError):
    invalid input syntax for type json``."""
    from sqlalchemy.exc import SQLAlchemyError, StatementError

    if isinstance(exc, SQLAlchemyError):
        orig = exc.orig if isinstance(exc, StatementError) and exc.orig is not None else exc
        first = (str(orig).strip().splitlines() or [""])[0]
        if orig is exc:  # no driver error: SQLAlchemy's own message, statement-free
            first = first.split("[SQL:")[0].strip()
        return f"database error ({type(exc).__name__}): {first}"
    return f"{type(exc).__name__}: {exc}"
