"""The REST contract (DESIGN.md §4) end to end, on SQLite and on PostgreSQL."""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from matplotlib import image as mpimg
from service_fixtures import TINY_SPEC, db_url, pg_url, wait_status  # noqa: F401

from ctxcore.policy import Policy
from ctxcore.spec import StudySpec
from services.api.db import Database
from services.api.main import create_app
from services.api.settings import Settings
from services.api.store import Store

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def client(db_url: str):  # noqa: F811
    settings = Settings(database_url=db_url, workers=0, lease_ttl=5.0, policy_cache_ttl=0.1)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.mark.timeout(180)
def test_completed_study_views(client: TestClient) -> None:
    r = client.post("/studies", json=TINY_SPEC)
    assert r.status_code == 201
    created = r.json()
    assert set(created) == {"id", "status"} and created["status"] == "queued"
    sid = created["id"]
    body = wait_status(client, sid)
    assert body["status"] == "completed", body
    spec = StudySpec.model_validate(TINY_SPEC)
    total = spec.total_evaluations
    assert body["policy_version"] == 2 and body["error"] is None
    assert body["progress"]["evaluations"] == total == body["progress"]["evaluations_total"]
    assert body["progress"]["simulations"] == total * 3
    assert body["progress"]["outer"] == body["progress"]["outer_total"] == 2

    listed = client.get("/studies").json()
    assert listed["count"] == 1 and listed["data"][0]["id"] == sid

    # evaluations: every one, paged
    evs = client.get(f"/studies/{sid}/evaluations").json()
    assert evs["count"] == total and len(evs["data"]) == total
    first = evs["data"][0]
    assert (first["outer"], first["inner"], first["status"]) == (0, 0, "done")
    assert set(first["context"]) == {"t"} and set(first["variables"]) == {"z"}
    assert first["runs"] == 3 and first["workers"] and first["seconds"] >= 0
    m = first["metrics"]["value"]
    assert m["min"] <= m["mean"] <= m["max"] and m["mean"] == pytest.approx(first["value"])
    page = client.get(f"/studies/{sid}/evaluations?limit=2&offset=1").json()
    assert [e["inner"] for e in page["data"]] == [e["inner"] for e in evs["data"][1:3]]
    assert client.get(f"/studies/{sid}/evaluations?limit=0").status_code == 422

    sols = client.get(f"/studies/{sid}/solutions").json()
    assert sols["count"] == 2 and [s["outer"] for s in sols["data"]] == [0, 1]

    # policy artifact, latest and pinned
    art = client.get(f"/studies/{sid}/policy").json()
    policy = Policy.from_json(json.dumps(art))
    assert policy.version == 2 and policy.study_id == sid
    assert Policy(client.get(f"/studies/{sid}/policy?version=1").json()).version == 1
    assert client.get(f"/studies/{sid}/policy?version=9").status_code == 404

    # /policy single and batch, equal to the numpy policy
    one = client.get(f"/policy/{sid}?context=0.7").json()
    pred = policy.predict([0.7])
    assert set(one) == {"study_id", "policy_version", "context", "variables", "std", "in_domain"}
    assert one["policy_version"] == 2 and one["in_domain"] is True
    assert one["variables"]["z"] == pytest.approx(float(pred.mean[0]), abs=1e-12)
    assert one["std"]["z"] == pytest.approx(float(pred.std[0]), abs=1e-12)
    batch = client.post(f"/policy/{sid}", json={"contexts": [[0.7], [1.5], [9.0]]}).json()
    assert [r["in_domain"] for r in batch["results"]] == [True, True, False]
    assert batch["results"][0]["variables"] == one["variables"]
    pinned = client.get(f"/policy/{sid}?context=0.7&version=1").json()
    assert pinned["policy_version"] == 1
    assert pinned["variables"]["z"] == pytest.approx(
        float(Policy(client.get(f"/studies/{sid}/policy?version=1").json()).predict([0.7])
              .mean[0]))
    # 4xx of /policy
    assert client.get(f"/policy/{sid}?context=1,2").status_code == 422
    assert client.get(f"/policy/{sid}?context=abc").status_code == 422
    assert client.get(f"/policy/{sid}?context=nan").status_code == 422
    assert client.get(f"/policy/{sid}").status_code == 422
    assert client.post(f"/policy/{sid}", json={"contexts": [[1.0, 2.0]]}).status_code == 422
    assert client.post(f"/policy/{sid}", json={"contexts": [["x"]]}).status_code == 422
    assert client.get(f"/policy/{sid}?context=1&version=7").status_code == 404
    assert client.get("/policy/nope?context=1").status_code == 404
    assert client.post("/policy/nope", json={"contexts": [[1.0]]}).status_code == 404

    # plot: a decodable PNG
    png = client.get(f"/studies/{sid}/plots/policy.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(PNG_SIGNATURE)
    img = mpimg.imread(io.BytesIO(png.content), format="png")
    assert img.ndim == 3 and img.shape[0] > 100 and np.isfinite(img).all()

    # lifecycle of a finished study: every transition is refused
    for action in ("pause", "resume", "cancel"):
        r = client.post(f"/studies/{sid}/{action}")
        assert r.status_code == 409 and "completed" in r.json()["detail"]

    # health and metrics
    health = client.get("/healthz")
    assert health.status_code == 200
    assert health.json() == {"status": "ok", "database": "ok", "broker": "local"}
    text = client.get("/metrics").text
    assert 'ctx_studies{status="completed"} 1.0' in text
    assert f"ctx_runs_done {float(total * 3)}" in text
    assert "ctx_batch_duration_seconds_count" in text
    assert "ctx_policy_request_seconds_count" in text


def _wait_for(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


@pytest.fixture
def gate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """``tests.reliability_objectives:gated``: the runs after the first ``after`` wait for the
    gate (``DIR/blocked`` appears) until ``DIR/open`` exists; returns ``(set_after, DIR)``."""
    path = tmp_path / "gate"
    path.mkdir()
    monkeypatch.setenv("CTX_TEST_GATE", str(path))

    def after(n: int) -> None:
        monkeypatch.setenv("CTX_TEST_GATE_FREE", str(n))

    after(0)
    yield after, path
    (path / "open").touch()  # never leave a run waiting


def gated_client(db_url: str, **kw):  # noqa: F811
    settings = Settings(database_url=db_url, workers=0, lease_ttl=5.0, policy_cache_ttl=0.1,
                        objective_modules="tests.reliability_objectives", **kw)
    return TestClient(create_app(settings))


GATED = {**TINY_SPEC, "objective": {**TINY_SPEC["objective"],
                                    "name": "tests.reliability_objectives:gated"}}


@pytest.mark.timeout(120)
def test_lifecycle_and_errors(db_url: str, gate) -> None:  # noqa: F811
    _, gate_file = gate  # the very first run waits: no evaluation can finish before the pause
    spec = {**GATED, "outer": {"iterations": 3, "initial": 1}}
    with gated_client(db_url) as client:
        orchestrator = client.app.state.ctx.service.orchestrator
        sid = client.post("/studies", json=spec).json()["id"]
        _wait_for((gate_file / "blocked").exists, 30, "the first run")
        r = client.post(f"/studies/{sid}/pause")
        assert r.status_code == 200 and r.json()["status"] == "paused"
        assert client.post(f"/studies/{sid}/pause").status_code == 409
        # no policy yet (no evaluation has finished): 409 on every policy view
        assert client.get(f"/studies/{sid}").json()["policy_version"] == 0
        assert client.get(f"/policy/{sid}?context=1").status_code == 409
        assert client.get(f"/studies/{sid}/policy").status_code == 409
        assert client.get(f"/studies/{sid}/plots/policy.png").status_code == 409
        # the runner finishes the evaluation in flight, then stops and lets go of the lease
        (gate_file / "open").touch()
        _wait_for(lambda: orchestrator.runner(sid) is None, 30, "the runner to stop")
        body = client.get(f"/studies/{sid}").json()
        assert body["status"] == "paused" and body["progress"]["evaluations"] == 1
        time.sleep(0.5)
        assert client.get(f"/studies/{sid}").json()["progress"]["evaluations"] == 1
        _lifecycle_after_pause(client, sid)


def _lifecycle_after_pause(client: TestClient, sid: str) -> None:
    r = client.post(f"/studies/{sid}/resume")
    assert r.status_code == 200 and r.json()["status"] in ("queued", "running")
    assert client.post(f"/studies/{sid}/resume").status_code == 409
    r = client.post(f"/studies/{sid}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    for action in ("pause", "resume", "cancel"):
        assert client.post(f"/studies/{sid}/{action}").status_code == 409
    time.sleep(0.5)
    assert client.get(f"/studies/{sid}").json()["status"] == "cancelled"

    # unknown study: 404 everywhere
    for path in ("", "/evaluations", "/solutions", "/policy", "/plots/policy.png"):
        assert client.get(f"/studies/nope{path}").status_code == 404, path
    for action in ("pause", "resume", "cancel"):
        assert client.post(f"/studies/nope/{action}").status_code == 404


def test_create_rejects_invalid_spec_naming_fields(client: TestClient) -> None:
    bad = {**TINY_SPEC, "objective": {"name": "synthetic.quadratic1d", "simulations": 0},
           "variables": [{"name": "z", "low": 2.0, "high": 1.0}],
           "outer": {"iterations": 1, "initial": 3}}
    r = client.post("/studies", json=bad)
    assert r.status_code == 422
    fields = {e["field"] for e in r.json()["errors"]}
    assert {"objective.simulations", "variables.0", "outer"} <= fields
    assert "objective.simulations" in r.json()["detail"]
    r = client.post("/studies", json={**TINY_SPEC, "objective": {"name": "no.such"}})
    assert r.status_code == 422 and "unknown objective" in r.json()["detail"]
    r = client.post("/studies", json={**TINY_SPEC, "extra": 1})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "extra"
    assert client.get("/studies").json()["count"] == 0


def test_create_rejects_bad_parallel_settings_naming_the_field(client: TestClient) -> None:
    r = client.post("/studies", json={**TINY_SPEC, "parallel": {"contexts": 0, "inner_batch": 99}})
    assert r.status_code == 422
    assert {"parallel.contexts", "parallel.inner_batch"} <= {e["field"] for e in r.json()["errors"]}
    r = client.post("/studies", json={**TINY_SPEC, "parallel": {"contexts": 64}})
    assert r.status_code == 422
    assert "parallel.contexts (64) must be <= outer.iterations" in r.json()["detail"]
    assert client.get("/studies").json()["count"] == 0


def test_tokens_guard_writes_and_policy(tmp_path) -> None:
    settings = Settings(database_url=f"sqlite:///{tmp_path / 't.db'}", workers=0,
                        api_token="w-secret", policy_token="p-secret")
    with TestClient(create_app(settings)) as c:
        assert c.post("/studies", json=TINY_SPEC).status_code == 401
        r = c.post("/studies", json=TINY_SPEC, headers={"Authorization": "Bearer w-secret"})
        assert r.status_code == 201
        sid = r.json()["id"]
        assert c.post(f"/studies/{sid}/cancel").status_code == 401
        assert c.get(f"/policy/{sid}?context=1").status_code == 401
        assert c.get(f"/policy/{sid}?context=1",
                     headers={"Authorization": "Bearer p-secret"}).status_code in (200, 409)
        assert c.post(f"/studies/{sid}/cancel",
                      headers={"Authorization": "Bearer w-secret"}).status_code == 200


@pytest.mark.timeout(180)
def test_restart_resumes_running_study_deterministically(tmp_path: Path, gate) -> None:
    import ctxcore

    set_after, gate_file = gate
    set_after(9)  # 3 evaluations of 3 runs, then the 4th evaluation's first run waits
    url = f"sqlite:///{tmp_path / 'restart.db'}"
    total = StudySpec.model_validate(GATED).total_evaluations
    opened = threading.Event()
    with gated_client(url) as c:
        orchestrator = c.app.state.ctx.service.orchestrator
        sid = c.post("/studies", json=GATED).json()["id"]
        _wait_for((gate_file / "blocked").exists, 60, "the 4th evaluation")
        runner = orchestrator.runner(sid)
        assert runner is not None

        def open_when_stopping() -> None:  # the app's shutdown interrupts the runner first
            runner.stop_event.wait(60)
            (gate_file / "open").touch()
            opened.set()

        threading.Thread(target=open_when_stopping, daemon=True).start()
    assert opened.is_set()
    # the app stopped mid-study: still "running", lease released, resumed by the next app
    db = Database(url)
    try:
        row = Store(db).get_study(sid)
    finally:
        db.dispose()
    assert (row.status, row.lease_owner) == ("running", None)
    assert 3 <= row.evaluations_done < total, row.evaluations_done
    with gated_client(url) as c:
        body = wait_status(c, sid)
        assert body["status"] == "completed"
        evs = c.get(f"/studies/{sid}/evaluations").json()["data"]
    reference = ctxcore.run_study(StudySpec.model_validate(TINY_SPEC))
    assert [e["value"] for e in evs] == [e.value for e in reference.evaluations]
    assert [e["variables"]["z"] for e in evs] == [e.request.z[0] for e in reference.evaluations]
