"""``/studies``: create, list, read, lifecycle, evaluations, solutions."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, status
from fastapi.responses import JSONResponse

from ctxcore.spec import StudySpec
from services.api import schemas
from services.api.deps import ContextDep, ServiceDep, WriteAuth
from services.api.yaml_body import YamlBodyRoute, openapi_yaml_body

router = APIRouter(prefix="/studies", tags=["studies"], responses=schemas.ERROR_RESPONSES)

Limit = Annotated[int, Query(ge=1, le=1000)]
Offset = Annotated[int, Query(ge=0, le=2**31 - 1)]


def create_study(spec: StudySpec, service: ServiceDep, ctx: ContextDep) -> schemas.StudyCreated:
    """Validate a spec, store it and start it. The body is JSON or YAML (``Content-Type:
    application/yaml``, ``application/x-yaml`` or ``text/yaml``), validated alike; a YAML syntax
    error is a 422 on ``spec``. An import-path objective must be under a module prefix of
    ``CTX_OBJECTIVE_MODULES`` (else 422 on ``objective.name``)."""
    return service.create(spec, allowed_modules=ctx.settings.objective_module_prefixes)


router.add_api_route("", create_study, methods=["POST"], status_code=status.HTTP_201_CREATED,
                     response_model=schemas.StudyCreated, dependencies=[WriteAuth],
                     responses=schemas.WRITE_RESPONSES, route_class_override=YamlBodyRoute,
                     openapi_extra=openapi_yaml_body("StudySpec"))


@router.get("", response_model=schemas.StudiesPublic)
def list_studies(service: ServiceDep, limit: Limit = 100, offset: Offset = 0
                 ) -> schemas.StudiesPublic:
    """Studies, newest first."""
    return service.list(limit, offset)


@router.get("/{study_id}", response_model=schemas.StudyPublic)
def get_study(study_id: str, service: ServiceDep) -> schemas.StudyPublic:
    """Status, progress, policy version and error of one study."""
    return service.get(study_id)


@router.post("/{study_id}/pause", response_model=schemas.StudyPublic,
             dependencies=[WriteAuth], responses=schemas.WRITE_RESPONSES)
def pause_study(study_id: str, service: ServiceDep) -> schemas.StudyPublic:
    """Pause after the evaluation in flight; 409 unless queued or running."""
    return service.pause(study_id)


@router.post("/{study_id}/resume", response_model=schemas.StudyPublic,
             dependencies=[WriteAuth], responses=schemas.WRITE_RESPONSES)
def resume_study(study_id: str, service: ServiceDep) -> schemas.StudyPublic:
    """Resume a paused study; 409 unless paused."""
    return service.resume(study_id)


@router.post("/{study_id}/cancel", response_model=schemas.StudyPublic,
             dependencies=[WriteAuth], responses=schemas.WRITE_RESPONSES)
def cancel_study(study_id: str, service: ServiceDep) -> schemas.StudyPublic:
    """Cancel at once; 409 when already completed, failed or cancelled."""
    return service.cancel(study_id)


@router.get("/{study_id}/evaluations", response_model=schemas.EvaluationsPublic)
def list_evaluations(study_id: str, service: ServiceDep, limit: Limit = 100,
                     offset: Offset = 0) -> schemas.EvaluationsPublic:
    """Every evaluation in request order, paged."""
    return service.evaluations(study_id, limit, offset)


@router.get("/{study_id}/solutions", response_model=schemas.SolutionsPublic)
def list_solutions(study_id: str, service: ServiceDep) -> schemas.SolutionsPublic:
    """The ``(θ_j, z*_j)`` pairs of the outer loop."""
    return service.solutions(study_id)


@router.get("/{study_id}/summary", response_model=schemas.StudySummary)
def get_summary(study_id: str, service: ServiceDep) -> schemas.StudySummary:
    """Outcome of a study: status, progress, best evaluation, solutions, duration, spec (what
    ``ctx run`` writes to ``summary.json``)."""
    return service.summary(study_id)


@router.get("/{study_id}/surrogate", response_model=dict[str, Any],
            responses={409: {"model": schemas.ErrorPublic,
                             "description": "no evaluation told yet"}})
def get_surrogate(study_id: str, service: ServiceDep) -> JSONResponse:
    """The final surrogate ``GP_o(z, θ)`` (``Surrogate.to_dict()``; ``ctx evaluate
    --surrogate`` runs adaptive #2 on it), rebuilt from the stored evaluations."""
    return JSONResponse(service.surrogate(study_id))
