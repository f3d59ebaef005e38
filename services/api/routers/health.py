"""Liveness of the dependencies and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from services.api import schemas
from services.api.deps import ContextDep

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=schemas.Health,
            responses={503: {"model": schemas.Health}})
def healthz(ctx: ContextDep, response: Response) -> schemas.Health:
    """``ok`` (200) when the database and the broker answer, else ``degraded`` (503)."""
    health = ctx.service.health()
    if health.status != "ok":
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return health


@router.get("/metrics", response_class=Response)
def metrics(ctx: ContextDep) -> Response:
    """Prometheus text exposition."""
    body, content_type = ctx.metrics.render()
    return Response(body, media_type=content_type)
