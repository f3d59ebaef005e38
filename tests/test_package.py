"""Package boundaries: ctxcore imports no web, SQL or queue code, and is cheap to import."""

from __future__ import annotations

import subprocess
import sys

FORBIDDEN = ("fastapi", "starlette", "sqlalchemy", "alembic", "celery", "kombu", "redis",
             "uvicorn", "psycopg")


def _loaded_after(code: str) -> set[str]:
    probe = (f"{code}\nimport sys\n"
             f"print(','.join(m for m in {FORBIDDEN!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120)
    return {m for m in out.stdout.strip().split(",") if m}


def test_ctxcore_imports_no_service_code():
    code = ("import ctxcore, ctxcore.study, ctxcore.driver, ctxcore.policy, ctxcore.metrics, "
            "ctxcore.plots, ctxcore.client, ctxcore.objectives.cav, ctxcore.objectives.synthetic, "
            "ctxcore.objectives.cav.table2, ctxcore.models.surrogate_mean\n"
            "ctxcore.run_study, ctxcore.Policy, ctxcore.objectives.get('cav_intersection')")
    assert _loaded_after(code) == set()


def test_bare_import_is_light():
    code = "import ctxcore, sys; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "False"
