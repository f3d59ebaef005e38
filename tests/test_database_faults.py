"""The database goes away mid-study (issue 14, item 2): a private PostgreSQL server, started
for the test, is stopped (fast shutdown: every connection dropped) while a study runs, with the
service's default settings. A short outage is ridden out by the runner's retries; one longer
than the runner's patience (twice the lease TTL) stops the runner, and the supervisor resumes
the study when the database is back. Either way the study completes with the evaluations of an
undisturbed run, and nothing is lost or stored twice."""

from __future__ import annotations

import time

import pytest
from private_pg import PrivatePostgres
from service_fixtures import MODULE, reference
from sqlalchemy import func, select

from ctxcore.spec import StudySpec
from services.api.db import Database
from services.api.main import start_runtime
from services.api.models import EvaluationRow, RunRow
from services.api.settings import Settings

SPEC = {
    "name": "db-faults",
    "objective": {"name": f"{MODULE}:slow", "simulations": 2, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 2, "initial": 2},
    "seed": 3,
}


def _poll(fn, timeout: float, what: str):
    """``fn()`` until truthy; exceptions (the database is away) count as not yet."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            value = fn()
        except Exception:  # noqa: BLE001 - polled while the database is down
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.2)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("down_seconds", [5.0, 70.0], ids=["restart", "long-outage"])
def test_database_outage_mid_study_loses_nothing(down_seconds: float,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CTX_TEST_SLEEP", "0.3")
    pg = PrivatePostgres()
    pg.start()
    try:
        settings = Settings(database_url=pg.url, workers=0)  # defaults: lease TTL 30 s
        assert settings.lease_ttl == 30.0
        rt = start_runtime(settings)
        try:
            sid = rt.service.create(StudySpec.model_validate(SPEC)).id
            _poll(lambda: rt.store.get_study(sid).evaluations_done >= 2, 60, "2 evaluations")
            pg.stop()
            time.sleep(down_seconds)
            pg.start()
            _poll(lambda: rt.store.get_study(sid).status == "completed", 180,
                  "the study to complete")
            evs = rt.service.all_evaluations(sid)
        finally:
            rt.close()
        db = Database(pg.url)
        try:
            with db.session() as s:
                n_runs = s.scalar(select(func.count()).select_from(RunRow))
                n_keys = s.scalar(select(func.count()).select_from(
                    select(RunRow.evaluation_id, RunRow.run_index).distinct().subquery()))
                statuses = list(s.scalars(select(EvaluationRow.status)))
        finally:
            db.dispose()
    finally:
        pg.close()
    ref = reference(SPEC)
    assert [e.value for e in evs] == [e.value for e in ref.evaluations]
    assert statuses == ["done"] * len(ref.evaluations)
    assert n_runs == n_keys == 2 * len(ref.evaluations)  # nothing lost, nothing twice
