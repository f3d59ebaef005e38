"""Plots of a study's policy."""

from __future__ import annotations

from fastapi import APIRouter, Response

from services.api import schemas
from services.api.deps import ServiceDep

router = APIRouter(prefix="/studies", tags=["plots"], responses=schemas.ERROR_RESPONSES)


@router.get("/{study_id}/plots/policy.png", response_class=Response,
            responses={200: {"content": {"image/png": {}}},
                       409: schemas.POLICY_RESPONSES[409]})
def policy_plot(study_id: str, service: ServiceDep) -> Response:
    """Heat map of each output over a 2-D context space (line with band in 1-D)."""
    return Response(service.plot(study_id), media_type="image/png")
