"""Response and request models of the REST API (the spec model itself is ``ctxcore.StudySpec``).

Points are ``{name: value}`` mappings in the spec's dimension order: ``context`` over the
context names, ``variables`` and ``std`` over the variable names.
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, Field


class StudyCreated(BaseModel):
    """``POST /studies`` answer."""

    id: str
    status: str


class Progress(BaseModel):
    """Where a study is: outer iteration j of J (1-based), inner k of K in it, counts done."""

    outer: int
    outer_total: int
    inner: int
    inner_total: int
    evaluations: int
    evaluations_total: int
    simulations: int
    simulations_total: int


class StudyPublic(BaseModel):
    """A study's state."""

    id: str
    name: str
    status: str
    progress: Progress
    policy_version: int
    best_value: float | None
    error: str | None
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    spec: dict[str, Any]


class StudiesPublic(BaseModel):
    """A page of studies and the total count."""

    data: list[StudyPublic]
    count: int


class MetricSummary(BaseModel):
    """One per-run metric over the runs of an evaluation."""

    mean: float
    min: float
    max: float


class EvaluationPublic(BaseModel):
    """One evaluation ``J(z, θ)``."""

    outer: int
    inner: int
    kind: str
    context: dict[str, float]
    variables: dict[str, float]
    value: float | None
    metrics: dict[str, MetricSummary] | None
    status: str
    error: str | None
    runs: int
    workers: list[str]
    started_at: dt.datetime
    finished_at: dt.datetime | None
    seconds: float | None


class EvaluationsPublic(BaseModel):
    """A page of evaluations (request order), the total count, and the page bounds."""

    data: list[EvaluationPublic]
    count: int
    limit: int
    offset: int


class SolutionPublic(BaseModel):
    """One outer-loop result ``(θ_j, z*_j)``."""

    outer: int
    context: dict[str, float]
    variables: dict[str, float]


class SolutionsPublic(BaseModel):
    """Every solution of a study."""

    data: list[SolutionPublic]
    count: int


class PolicyAnswer(BaseModel):
    """The adapted parameters for one context."""

    study_id: str
    policy_version: int
    context: dict[str, float]
    variables: dict[str, float]
    std: dict[str, float]
    in_domain: bool


class PolicyBatchRequest(BaseModel):
    """``POST /policy/{id}`` body: contexts as lists in the spec's context order."""

    contexts: list[list[float]] = Field(min_length=1, max_length=10_000)


class PolicyBatchAnswer(BaseModel):
    """One answer per context, in request order."""

    study_id: str
    policy_version: int
    results: list[PolicyAnswer]


class Health(BaseModel):
    """``/healthz``: ``ok`` when the database and the broker (if any) answer."""

    status: str
    database: str
    broker: str


class ErrorPublic(BaseModel):
    """Every 4xx answer but 422: ``{"detail": message}``."""

    detail: str


class FieldError(BaseModel):
    """One offending field of a 422."""

    field: str
    message: str
    type: str


class ValidationErrorPublic(BaseModel):
    """422: ``detail`` joins ``field: message`` for every error in ``errors``."""

    detail: str
    errors: list[FieldError]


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
