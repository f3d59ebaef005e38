"""The web dashboard: its pages at ``/`` and ``/ui/...``, their files, and the policy grid."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import FileResponse

from services.api import dashboard
from services.api.deps import ServiceDep

router = APIRouter(tags=["dashboard"])

_CACHED = {"Cache-Control": "public, max-age=3600"}


def _page(name: str) -> FileResponse:
    return FileResponse(dashboard.static_file(name), media_type="text/html",
                        headers={"Cache-Control": "no-cache"})


@router.get("/", include_in_schema=False)
def studies_page() -> FileResponse:
    """Every study, newest first, refreshing itself while any runs."""
    return _page("index.html")


@router.get("/ui/studies/{study_id}", include_in_schema=False)
def study_page(study_id: str) -> FileResponse:
    """One study: progress, convergence, solutions, policy heat maps, evaluations, lifecycle."""
    return _page("study.html")


@router.get("/ui/studies/{study_id}/try", include_in_schema=False)
def try_page(study_id: str) -> FileResponse:
    """Enter a context, get the adapted variables from ``/policy``."""
    return _page("try.html")


@router.get("/ui/static/{name}", include_in_schema=False)
def static_file(name: str) -> FileResponse:
    """A script or style of the dashboard."""
    return FileResponse(dashboard.static_file(name), headers={"Cache-Control": "no-cache"})


@router.get("/ui/vendor/plotly.min.js", include_in_schema=False)
def plotly_js() -> FileResponse:
    """Plotly's JavaScript, from the installed ``plotly`` Python package."""
    return FileResponse(dashboard.plotly_js(), media_type="text/javascript", headers=_CACHED)


@router.get("/studies/{study_id}/policy/grid", response_model=dashboard.PolicyGrid,
            tags=["policy"])
def policy_grid(study_id: str, service: ServiceDep,
                n: Annotated[int, Query(ge=2, le=101, description="points per axis")] = 41
                ) -> dashboard.PolicyGrid:
    """The latest policy's mean and sd over the first one or two context dimensions."""
    return dashboard.policy_grid(service.cache.get(study_id), study_id, n)
