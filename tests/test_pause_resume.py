"""Pause then resume inside one evaluation (issue 14, item 4), on SQLite and PostgreSQL.

The supervisor's scan for studies nobody drives is off, so a resumed study that waited for it
(the bug: ``drive()`` returned the runner that was about to stop on ``paused``) never finishes
and the test fails by its timeout; nothing here depends on timing to decide."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from service_fixtures import MODULE, db_url, pg_url, reference  # noqa: F401

from ctxcore.spec import StudySpec
from services.api.main import start_runtime
from services.api.settings import Settings

SPEC = {
    "name": "pauses",
    "objective": {"name": f"{MODULE}:slow", "simulations": 2, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 3, "initial": 2},
    "seed": 11,
}


def _runs_started(marks: Path) -> int:
    return sum(1 for _ in marks.iterdir())


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


@pytest.mark.timeout(180)
def test_pause_resume_pairs_inside_evaluations_cost_nothing(db_url: str,  # noqa: F811
                                                            tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    marks = tmp_path / "marks"
    marks.mkdir()
    monkeypatch.setenv("CTX_TEST_MARKS", str(marks))
    monkeypatch.setenv("CTX_TEST_SLEEP", "0.25")
    settings = Settings(database_url=db_url, workers=0, resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    try:
        t0 = time.monotonic()
        sid = rt.service.create(StudySpec.model_validate(SPEC)).id
        for _ in range(8):  # a run has just started: its evaluation is in flight
            seen = _runs_started(marks)
            _wait(lambda seen=seen: _runs_started(marks) > seen, 60, "a run to start")
            assert rt.service.pause(sid).status == "paused"
            assert rt.service.resume(sid).status in ("queued", "running")
        _wait(lambda: rt.service.get(sid).status not in ("queued", "running"), 120,
              "the study to finish (without the supervisor's scan)")
        elapsed = time.monotonic() - t0
        st = rt.service.get(sid)
        assert st.status == "completed", st
        evs = rt.service.all_evaluations(sid)
    finally:
        rt.close()
    ref = reference(SPEC)
    assert [e.value for e in evs] == [e.value for e in ref.evaluations]
    assert len(evs) == ref.spec.total_evaluations
    # every run ran once: a pause never dropped or repeated an evaluation's batches
    assert _runs_started(marks) == ref.spec.total_evaluations * 2
    print(f"{len(evs)} evaluations with 8 pause/resume pairs: {elapsed:.1f} s")
