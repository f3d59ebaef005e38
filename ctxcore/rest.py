"""The REST API's answers as pydantic models, shared by both ends: the service declares them
as its response models (``services.api.schemas`` re-exports them) and
:class:`ctxcore.client.StudyClient` parses the answers with them, so the two cannot drift apart.
Pure pydantic: no web-server code.

Points are ``{name: value}`` mappings in the spec's dimension order: ``context`` over the
context names, ``variables`` and ``std`` over the variable names.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from typing import Any

import numpy as np
from pydantic import BaseModel

from ctxcore.policy import Policy

STUDY_STATUSES = ("queued", "running", "paused", "completed", "failed", "cancelled")
#: A study in one of these is moving; every other status stays until a user acts.
ACTIVE_STATUSES = ("queued", "running")


def named(names: Sequence[str], values: Sequence[float]) -> dict[str, float]:
    """``{name: value}`` in the given order."""
    return {n: float(v) for n, v in zip(names, values, strict=True)}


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
    #: sample standard deviation over the runs (two runs or more)
    sd: float | None = None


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


class PolicyBatchAnswer(BaseModel):
    """One answer per context, in request order."""

    study_id: str
    policy_version: int
    results: list[PolicyAnswer]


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


class StudySummary(BaseModel):
    """``GET /studies/{id}/summary`` and ``ctx run``'s ``summary.json``: the outcome of a study.

    ``best`` is the best evaluation by the spec's sense; ``seconds`` from start to finish.
    """

    study_id: str
    name: str
    status: str
    error: str | None
    progress: Progress
    policy_version: int
    best: EvaluationPublic | None
    solutions: list[SolutionPublic]
    seconds: float | None
    spec: dict[str, Any]


def policy_answers(policy: Policy, study_id: str, contexts: Sequence[Sequence[float]]
                   ) -> list[PolicyAnswer]:
    """``/policy``'s answers for ``contexts`` from the numpy policy (what the service serves and
    ``ctx policy`` prints); :class:`ctxcore.errors.SpecError` on a bad context."""
    arr = np.asarray(contexts, float)
    pred = policy.predict(arr)
    cn, vn = policy.contexts.names, policy.variables.names
    in_domain = np.atleast_1d(pred.in_domain)
    return [PolicyAnswer(study_id=study_id, policy_version=policy.version,
                         context=named(cn, arr[i]), variables=named(vn, pred.mean[i]),
                         std=named(vn, pred.std[i]), in_domain=bool(in_domain[i]))
            for i in range(len(arr))]
