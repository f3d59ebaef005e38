"""Request models and documented error answers of the REST API. The answer models live in
:mod:`ctxcore.rest` (the client parses with them) and are re-exported here; the spec model itself
is ``ctxcore.StudySpec``."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from ctxcore.rest import (  # noqa: F401 - the answer models, re-exported
    ErrorPublic,
    EvaluationPublic,
    EvaluationsPublic,
    FieldError,
    MetricSummary,
    PolicyAnswer,
    PolicyBatchAnswer,
    Progress,
    SolutionPublic,
    SolutionsPublic,
    StudiesPublic,
    StudyCreated,
    StudyPublic,
    StudySummary,
    ValidationErrorPublic,
)


class PolicyBatchRequest(BaseModel):
    """``POST /policy/{id}`` body: contexts as lists in the spec's context order."""

    contexts: list[list[float]] = Field(min_length=1, max_length=10_000)


class Health(BaseModel):
    """``/healthz``: ``ok`` when the database and the broker (if any) answer."""

    status: str
    database: str
    broker: str


#: Documented error answers, shared by the routers (OpenAPI ``responses``).
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorPublic, "description": "the body is not parseable (e.g. not UTF-8 JSON)"},
    404: {"model": ErrorPublic, "description": "unknown study (or policy version)"},
    413: {"model": ErrorPublic, "description": "request body over CTX_MAX_BODY_BYTES"},
    422: {"model": ValidationErrorPublic, "description": "a field is invalid; errors name it"},
}
WRITE_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorPublic, "description": "missing or wrong token (CTX_API_TOKEN)"},
    409: {"model": ErrorPublic, "description": "the study's state does not allow this"},
}
POLICY_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorPublic, "description": "missing or wrong token (CTX_POLICY_TOKEN)"},
    409: {"model": ErrorPublic, "description": "the study has no policy yet"},
}
