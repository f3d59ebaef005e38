"""Distributed mode with real processes: Redis, Celery workers (``ctx worker``), ``ctx serve``."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from fastapi.testclient import TestClient
from service_fixtures import (  # noqa: F401
    CTX,
    TINY_SPEC,
    celery_worker,
    free_port,
    pg_url,
    process_group,
    redis_broker,
    start_process,
    wait_serving,
    wait_status,
)
from sqlalchemy import func, select

import ctxcore
from ctxcore.policy import Policy
from services.api.db import Database
from services.api.main import create_app
from services.api.models import BatchRow, EvaluationRow, RunRow
from services.api.settings import Settings


@pytest.mark.timeout(240)
def test_celery_study_matches_run_study(pg_url: str, redis_broker: str,  # noqa: F811
                                        celery_worker) -> None:  # noqa: F811
    settings = Settings(database_url=pg_url, broker_url=redis_broker, workers=2, lease_ttl=10)
    with TestClient(create_app(settings)) as client:
        assert client.get("/healthz").json() == {"status": "ok", "database": "ok",
                                                  "broker": "ok"}
        sid = client.post("/studies", json=TINY_SPEC).json()["id"]
        body = wait_status(client, sid, timeout=180)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations?limit=1000").json()["data"]
        art = client.get(f"/studies/{sid}/policy").json()
        answer = client.get(f"/policy/{sid}?context=1.3").json()

    spec = ctxcore.StudySpec.model_validate(TINY_SPEC)
    reference = ctxcore.run_study(spec)
    # exactly the evaluations the spec implies, with the values of the embedded run
    assert len(evs) == spec.total_evaluations == len(reference.evaluations)
    assert [(e["outer"], e["inner"]) for e in evs] == \
        [(e.outer, e.inner) for e in reference.evaluations]
    assert [e["value"] for e in evs] == [e.value for e in reference.evaluations]
    assert [e["variables"]["z"] for e in evs] == [e.request.z[0] for e in reference.evaluations]
    assert all(any(w.startswith("test-") for w in e["workers"]) for e in evs)

    # each batch result stored once, every run kept
    db = Database(pg_url)
    try:
        with db.session() as s:
            batches = s.scalars(select(BatchRow)).all()
            n_runs = s.scalar(select(func.count()).select_from(RunRow))
            n_distinct = s.scalar(select(func.count()).select_from(
                select(RunRow.evaluation_id, RunRow.run_index).distinct().subquery()))
            n_evals = s.scalar(select(func.count()).select_from(EvaluationRow))
    finally:
        db.dispose()
    assert n_evals == spec.total_evaluations
    assert len(batches) == spec.total_evaluations * 2  # 3 seeds in batches of 2
    assert all(b.status == "done" and b.attempts == 1 and b.worker for b in batches)
    assert n_runs == n_distinct == spec.total_evaluations * 3

    # /policy equals the numpy policy of the stored artifact
    pred = Policy.from_json(json.dumps(art)).predict([1.3])
    assert answer["variables"]["z"] == pytest.approx(float(pred.mean[0]), abs=1e-12)
    assert answer["std"]["z"] == pytest.approx(float(pred.std[0]), abs=1e-12)
    assert reference.policy.predict([1.3]).mean[0] == pytest.approx(float(pred.mean[0]),
                                                                    abs=1e-9)


@pytest.mark.timeout(240)
def test_serve_and_worker_processes(tmp_path, redis_broker: str, celery_worker,  # noqa: F811
                                    process_group) -> None:  # noqa: F811
    port = free_port()
    env = {"CTX_DATABASE_URL": f"sqlite:///{tmp_path / 'serve.db'}",
           "CTX_BROKER_URL": redis_broker}
    process_group.append(start_process([CTX, "serve", "--port", str(port)], env,
                                       tmp_path / "serve.log"))
    base = f"http://127.0.0.1:{port}"
    wait_serving(base, tmp_path / "serve.log")
    with httpx.Client(base_url=base, timeout=10) as client:
        r = client.post("/studies", json={**TINY_SPEC, "seed": 11})
        assert r.status_code == 201
        body = wait_status(client, r.json()["id"], timeout=180)
        assert body["status"] == "completed", body
        answer = client.get(f"/policy/{body['id']}", params={"context": "0.4"}).json()
        assert answer["policy_version"] == 2 and answer["in_domain"] is True

        from ctxcore.client import PolicyClient

        pc = PolicyClient(base, body["id"])
        assert pc.weights([0.4])["variables"] == answer["variables"]
        local = pc.local()
        assert local.version == 2
        assert local.predict([0.4]).mean[0] == pytest.approx(answer["variables"]["z"])
        assert local.refresh() is False


@pytest.mark.timeout(60)
def test_celery_capacity_counts_the_live_worker_processes(redis_broker: str,  # noqa: F811
                                                          celery_worker) -> None:  # noqa: F811
    """The executor's capacity is the sum of ``-c`` over the workers whose heartbeat is
    current: the fixture's ``ctx worker -c 2`` counts 2; a registered worker whose heartbeat
    expired (a lost host) counts nothing and is dropped from the registry."""
    import redis

    from services.api.executors import CeleryExecutor
    from services.keys import HEARTBEAT, WORKERS_KEY

    client = redis.Redis.from_url(redis_broker)
    deadline = time.monotonic() + 3 * HEARTBEAT  # the fixture flushed Redis: its next beat
    while not client.hlen(WORKERS_KEY):
        assert time.monotonic() < deadline, "the worker did not register its heartbeat"
        time.sleep(0.1)
    client.hset(WORKERS_KEY, "ghost@lost-host", 7)  # registered, no heartbeat
    ex = CeleryExecutor(redis_broker, parallelism=1)
    try:
        assert ex.capacity() == 2
        names = {n.decode() for n in client.hkeys(WORKERS_KEY)}
        assert "ghost@lost-host" not in names and len(names) == 1
        assert next(iter(names)).startswith("test-")
    finally:
        ex.close()
