"""The web dashboard: its pages at ``/`` and ``/ui/...``, their files, and the policy grid."""

from __future__ import annotations

import mimetypes
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import FileResponse

from services.api import dashboard
from services.api.deps import ServiceDep

router = APIRouter(tags=["dashboard"])

_CACHED = {"Cache-Control": "public, max-age=3600"}


def _file(request: Request, path: Path, headers: dict[str, str],
          media_type: str | None = None) -> Response:
    """The file, gzip-compressed (once, then from memory) when the client accepts it."""
    headers = {**headers, "Vary": "Accept-Encoding"}
    if dashboard.accepts_gzip(request.headers.get("accept-encoding")):
        media_type = media_type or mimetypes.guess_type(path.name)[0] or "text/plain"
        return Response(dashboard.gzipped(path), media_type=media_type,
                        headers={**headers, "Content-Encoding": "gzip"})
    return FileResponse(path, media_type=media_type, headers=headers)


def _page(request: Request, name: str) -> Response:
    return _file(request, dashboard.static_file(name), {"Cache-Control": "no-cache"},
                 "text/html")


@router.get("/", include_in_schema=False)
def studies_page(request: Request) -> Response:
    """Every study, newest first, refreshing itself while any runs."""
    return _page(request, "index.html")


@router.get("/ui/studies/{study_id}", include_in_schema=False)
def study_page(study_id: str, request: Request) -> Response:
    """One study: progress, convergence, solutions, policy heat maps, evaluations, lifecycle."""
    return _page(request, "study.html")


@router.get("/ui/studies/{study_id}/try", include_in_schema=False)
def try_page(study_id: str, request: Request) -> Response:
    """Enter a context, get the adapted variables from ``/policy``."""
    return _page(request, "try.html")


@router.get("/ui/static/{name}", include_in_schema=False)
def static_file(name: str, request: Request) -> Response:
    """A script or style of the dashboard."""
    return _file(request, dashboard.static_file(name), {"Cache-Control": "no-cache"})


@router.get("/ui/vendor/plotly.min.js", include_in_schema=False)
def plotly_js(request: Request) -> Response:
    """Plotly's JavaScript, from the installed ``plotly`` Python package (gzip: ~30 %)."""
    return _file(request, dashboard.plotly_js(), _CACHED, "text/javascript")


@router.get("/studies/{study_id}/policy/grid", response_model=dashboard.PolicyGrid,
            tags=["policy"])
def policy_grid(study_id: str, service: ServiceDep,
                n: Annotated[int, Query(ge=2, le=101, description="points per axis")] = 41
                ) -> dashboard.PolicyGrid:
    """The latest policy's mean and sd over the first one or two context dimensions."""
    return dashboard.policy_grid(service.cache.get(study_id), study_id, n)
