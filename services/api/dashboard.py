"""The web dashboard's server side: its files, plotly's JavaScript, and the policy grid.

The pages are static HTML and plain JavaScript under ``services/api/static/`` (installed with
the package) that read the JSON API with ``fetch()``. Plotly's JavaScript is the copy inside
the ``plotly`` Python package, served by the app itself: no CDN, no build step.
"""

from __future__ import annotations

import gzip
import importlib.util
from functools import cache, lru_cache
from pathlib import Path

from pydantic import BaseModel

from ctxcore.plots import policy_grid as _policy_grid
from ctxcore.policy import Policy
from services.api.errors import NotFound

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: Files the dashboard may serve, by name (nothing outside this set is ever opened).
STATIC_FILES = frozenset(p.name for p in STATIC_DIR.iterdir() if p.is_file()) \
    if STATIC_DIR.is_dir() else frozenset()


class GridDim(BaseModel):
    """A dimension of the context or variable box."""

    name: str
    low: float
    high: float


class GridSamples(BaseModel):
    """The sampled contexts ``θ_j`` and their solutions ``z*_j`` the policy was fitted on."""

    contexts: list[list[float]]
    variables: list[list[float]]


class PolicyGrid(BaseModel):
    """``GET /studies/{id}/policy/grid``: policy mean and sd over a grid of the context space.

    ``axes`` has the first context dimension (1-D) or the first two; ``fixed`` the values of
    the others. ``mean`` and ``std`` map each variable to a list over ``axes`` in 1-D, or to
    rows (one per value of the second axis) of columns (the first axis) in 2-D.
    """

    study_id: str
    policy_version: int
    axes: dict[str, list[float]]
    fixed: dict[str, float]
    contexts: list[GridDim]
    variables: list[GridDim]
    mean: dict[str, list[float] | list[list[float]]]
    std: dict[str, list[float] | list[list[float]]]
    samples: GridSamples


def policy_grid(policy: Policy, study_id: str, n: int) -> PolicyGrid:
    """The grid of ``n`` points per plotted context axis (see :func:`ctxcore.plots.policy_grid`)."""
    return PolicyGrid(study_id=study_id, **_policy_grid(policy, resolution=n))


def static_file(name: str) -> Path:
    """A file of the dashboard by name; :class:`NotFound` for any other name."""
    if name not in STATIC_FILES:
        raise NotFound(f"no dashboard file {name!r}")
    return STATIC_DIR / name


def gzipped(path: Path) -> bytes:
    """``path`` gzip-compressed, once per version of the file (kept in memory: the dashboard's
    files are a handful, plotly.min.js 4.8 MB → about 1.4 MB)."""
    st = path.stat()
    return _gzipped(path, st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=16)
def _gzipped(path: Path, _mtime_ns: int, _size: int) -> bytes:
    return gzip.compress(path.read_bytes(), compresslevel=6, mtime=0)


def accepts_gzip(accept_encoding: str | None) -> bool:
    """Whether an ``Accept-Encoding`` header allows gzip (``gzip`` or ``*``, not at ``q=0``)."""
    for part in (accept_encoding or "").split(","):
        coding, _, params = part.strip().partition(";")
        if coding.strip().lower() in ("gzip", "*"):
            q = params.strip().removeprefix("q=").strip() if params.strip().startswith("q=") \
                else "1"
            try:
                return float(q) > 0
            except ValueError:
                return False
    return False


@cache
def plotly_js() -> Path:
    """``plotly.min.js`` from the installed ``plotly`` package (found without importing it)."""
    spec = importlib.util.find_spec("plotly")
    if spec is None or not spec.submodule_search_locations:
        raise NotFound("the plotly package is not installed")
    path = Path(next(iter(spec.submodule_search_locations))) / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise NotFound(f"plotly.min.js is missing from the plotly package ({path})")
    return path
