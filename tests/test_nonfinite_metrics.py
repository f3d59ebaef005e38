"""A NaN or infinite *extra* metric (issue 14, item 6): stored as null with the reason, on
SQLite and PostgreSQL, through the real API; the study never fails for it, and a database
error never reaches a study's ``error`` with its SQL statement."""

from __future__ import annotations

import math

import pytest
from fastapi.testclient import TestClient
from service_fixtures import MODULE, db_url, pg_url, wait_status  # noqa: F401
from sqlalchemy import select

import ctxcore
from ctxcore.objectives import normalize_result
from ctxcore.objectives.registry import DROPPED_KEY
from services.api.db import Database
from services.api.errors import failure_message
from services.api.main import create_app
from services.api.models import RunRow
from services.api.settings import Settings

SPEC = {
    "name": "nan-metric",
    "objective": {"name": f"{MODULE}:nan_metric", "simulations": 2, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 1, "initial": 1}, "inner": {"iterations": 2, "initial": 4},
    "seed": 5,
}


def test_normalize_result_drops_nonfinite_extra_metrics() -> None:
    out = normalize_result({"value": 4.4, "a": math.nan, "b": math.inf, "c": -math.inf, "d": 1})
    assert out == {"value": 4.4, "a": None, "b": None, "c": None, "d": 1.0,
                   DROPPED_KEY: {"a": "non-finite value nan", "b": "non-finite value inf",
                                 "c": "non-finite value -inf"}}
    assert normalize_result(out) == out  # idempotent (the handle and the executor both call it)
    assert normalize_result({"value": 1.0, "d": 2.0}) == {"value": 1.0, "d": 2.0}
    with pytest.raises(ctxcore.errors.ObjectiveValueError, match="non-finite value nan"):
        normalize_result({"value": math.nan, "a": 1.0})
    with pytest.raises(ctxcore.errors.ObjectiveValueError, match="reserved key"):
        normalize_result({"value": 1.0, DROPPED_KEY: 1.0})
    with pytest.raises(ctxcore.errors.ObjectiveValueError, match="reserved key"):
        normalize_result({"value": 1.0, "a": 2.0, DROPPED_KEY: {"a": "made up"}})


@pytest.mark.timeout(120)
def test_nonfinite_extra_metric_is_null_with_reason(db_url: str) -> None:  # noqa: F811
    from tests import reliability_objectives as ro

    settings = Settings(database_url=db_url, workers=0, objective_modules=MODULE)
    with TestClient(create_app(settings)) as client:
        sid = client.post("/studies", json=SPEC).json()["id"]
        body = wait_status(client, sid, timeout=90)
        assert body["status"] == "completed" and body["error"] is None, body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    ref = ctxcore.run_study(ctxcore.StudySpec.model_validate(SPEC), objective=ro.nan_metric)
    assert [e["value"] for e in evs] == [e.value for e in ref.evaluations]
    assert all(e["status"] == "done" for e in evs)
    nan_evs = [e for e in evs if e["variables"]["z"] > ro.FAIL_ABOVE]
    assert nan_evs and len(nan_evs) < len(evs)  # the scenario has both kinds of points
    for e in evs:
        z = e["variables"]["z"]
        assert "blowup" not in e["metrics"]  # inf in every run: no statistics at all
        assert e["metrics"]["fine"]["mean"] == pytest.approx(2 * z)
        if z > ro.FAIL_ABOVE:
            assert "extra" not in e["metrics"]
        else:
            assert e["metrics"]["extra"]["mean"] == pytest.approx(z)
    # each run row keeps the metric as null and says why
    db = Database(db_url)
    try:
        with db.session() as s:
            runs = list(s.scalars(select(RunRow)).all())
    finally:
        db.dispose()
    assert len(runs) == 2 * len(evs)
    for r in runs:
        assert r.metrics["blowup"] is None
        assert r.metrics[DROPPED_KEY]["blowup"] == "non-finite value inf"
    assert any(r.metrics["extra"] is None
               and r.metrics[DROPPED_KEY]["extra"] == "non-finite value nan" for r in runs)


def test_database_error_message_has_no_statement(pg_url: str) -> None:  # noqa: F811
    """The error PostgreSQL gave for a NaN in a JSON column, as a study's ``error`` text."""
    from sqlalchemy import text
    from sqlalchemy.exc import DataError

    db = Database(pg_url)
    try:
        with pytest.raises(DataError) as info, db.session() as s:
            s.execute(text("SELECT CAST(:v AS json)"), {"v": '{"extra": NaN}'})
    finally:
        db.dispose()
    raw = str(info.value)
    assert "SELECT" in raw and "[SQL:" in raw  # what used to become the study's error
    msg = failure_message(info.value)
    assert msg.startswith("database error (DataError): invalid input syntax for type json"), msg
    assert "SELECT" not in msg and "SQL" not in msg and "\n" not in msg
    assert failure_message(ValueError("boom")) == "ValueError: boom"
