"""Fault tests (issue 6) with real processes: PostgreSQL, Redis, Celery workers, ``ctx serve``.

1. a Celery worker process SIGKILLed mid-batch: the batch is redelivered, the study ends with the
   evaluations of an undisturbed ``run_study``, each batch stored once;
2. the API process SIGKILLed mid-study and restarted: the study resumes from SQL, same
   evaluations and policy;
3. the broker (a private ``redis-server``) killed mid-study and restarted: the study waits, then
   completes;
4. an objective that raises, returns NaN/inf or hangs past the batch timeout: retried, then the
   evaluation is failed with its reason and the study goes on exactly as ``run_study`` does;
5. two API processes on one database: one lease owner; the other takes over after the lease
   expires when the owner stops;
6. a duplicated batch delivery changes nothing stored.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from service_fixtures import (  # noqa: F401
    CTX,
    MODULE,
    REDIS_HOST,
    REDIS_PORT,
    ROOT,
    fail_or_skip,
    free_port,
    pg_url,
    process_group,
    reference,
    require_service,
    start_process,
    wait_serving,
    wait_status,
)
from sqlalchemy import func, select

import ctxcore
from ctxcore.executors import Batch
from ctxcore.policy import Policy
from services.api.db import Database
from services.api.main import create_app
from services.api.models import BatchRow, EvaluationRow, RunRow, StudyRow
from services.api.settings import Settings

REDIS_DB = 9  # this file's Redis database (12, 13 belong to other tests and benchmarks)
ENV = {"PYTHONPATH": str(ROOT), "CTX_TORCH_THREADS": "1"}

SPEC = {
    "name": "faults",
    "objective": {"name": f"{MODULE}:slow", "simulations": 2, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 2, "initial": 2},
    "seed": 5,
}


def assert_same_evaluations(evs: list[dict], ref: ctxcore.StudyResult) -> None:
    assert [(e["outer"], e["inner"]) for e in evs] == [(e.outer, e.inner) for e in
                                                        ref.evaluations]
    assert [e["value"] for e in evs] == [e.value for e in ref.evaluations]
    assert [e["variables"]["z"] for e in evs] == [e.request.z[0] for e in ref.evaluations]


def stored_once(url: str, n_evals: int, runs_per_eval: int) -> list[BatchRow]:
    """Every batch done and stored once: one run row per (evaluation, run index)."""
    db = Database(url)
    try:
        with db.session() as s:
            batches = list(s.scalars(select(BatchRow)).all())
            n_runs = s.scalar(select(func.count()).select_from(RunRow))
            n_distinct = s.scalar(select(func.count()).select_from(
                select(RunRow.evaluation_id, RunRow.run_index).distinct().subquery()))
            n_ev = s.scalar(select(func.count()).select_from(EvaluationRow))
    finally:
        db.dispose()
    assert n_ev == n_evals
    assert all(b.status == "done" for b in batches)
    assert n_runs == n_distinct == n_evals * runs_per_eval
    return batches


def wait_for(predicate, timeout: float, what: str, interval: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout}s waiting for {what}")
        time.sleep(interval)


def start_worker(broker: str, log: Path, extra: dict[str, str] | None = None,
                 concurrency: int = 1) -> subprocess.Popen[bytes]:
    """``ctx worker -c N`` (prefork: N children run the tasks), ready to take tasks."""
    proc = start_process([CTX, "worker", "-c", str(concurrency), "-n",
                          f"rel-{uuid.uuid4().hex[:6]}@%h"],
                         {**ENV, "CTX_BROKER_URL": broker, "CTX_OBJECTIVE_MODULES": MODULE,
                          **(extra or {})}, log)
    deadline = time.monotonic() + 90
    while b"ready." not in log.read_bytes():
        if proc.poll() is not None or time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"worker did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.3)
    return proc


def start_server(env: dict[str, str], log: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    proc = start_process([CTX, "serve", "--port", str(port), "--log-level", "warning"],
                         {**ENV, **env}, log)
    base = f"http://127.0.0.1:{port}"
    # 503: serving, with the broker down (the outage test starts servers then).
    wait_serving(base, log, proc, statuses=(200, 503), timeout=90)
    return proc, base


def kill(proc: subprocess.Popen[bytes]) -> None:
    """SIGKILL the whole process group (no cleanup of any kind)."""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)


@pytest.fixture(scope="module")
def broker() -> str:
    require_service("Redis", REDIS_HOST, REDIS_PORT)
    import redis

    redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=REDIS_DB).flushdb()
    return f"redis://{REDIS_HOST}:{REDIS_PORT}/{REDIS_DB}"


@pytest.fixture
def marks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "marks"
    d.mkdir()
    monkeypatch.setenv("CTX_TEST_MARKS", str(d))
    return d


def _pids(marks: Path) -> list[int]:
    files = sorted(marks.iterdir(), key=lambda p: int(p.name.split("-")[2]))
    return [int(p.name.split("-")[0]) for p in files]


# -- 1. a worker process dies mid-batch ------------------------------------------------------
@pytest.mark.timeout(150)
def test_killed_worker_batch_is_redelivered(pg_url: str, broker: str, marks: Path,  # noqa: F811
                                            process_group, tmp_path: Path) -> None:  # noqa: F811
    worker = start_worker(broker, tmp_path / "worker.log",
                          {"CTX_TEST_SLEEP": "0.4", "CTX_VISIBILITY_TIMEOUT": "5"})
    process_group.append(worker)
    spec = {**SPEC, "outer": {"iterations": 1, "initial": 1}}
    settings = Settings(database_url=pg_url, broker_url=broker, lease_ttl=10,
                        objective_modules=MODULE)
    with TestClient(create_app(settings)) as client:
        sid = client.post("/studies", json=spec).json()["id"]
        # the prefork child writes a mark as each run starts: kill it in the middle of a run
        victim = wait_for(lambda: _pids(marks), 60, "a batch to start")[0]
        assert victim != worker.pid
        os.kill(victim, signal.SIGKILL)
        body = wait_status(client, sid, timeout=90)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    ref = reference(spec)
    assert_same_evaluations(evs, ref)
    pids = _pids(marks)
    assert pids.count(victim) == 1 and len(set(pids)) >= 2  # redelivered to a new child
    # Celery redelivered the killed batch (acks_late + reject_on_worker_lost): the orchestrator
    # never resubmitted it, and every batch was stored exactly once
    batches = stored_once(pg_url, len(ref.evaluations), 2)
    assert all(b.attempts == 1 for b in batches)
    assert str(victim) not in " ".join(b.worker or "" for b in batches)
    assert worker.poll() is None  # the worker's main process survived and went on


# -- 1b. a whole worker host is lost --------------------------------------------------------
@pytest.mark.timeout(240)
def test_lost_worker_host_is_resubmitted_within_a_minute(pg_url: str, broker: str,  # noqa: F811
                                                         marks: Path, process_group,  # noqa: F811
                                                         tmp_path: Path) -> None:
    """Default settings (no visibility or batch timeout): the worker's whole process group is
    SIGKILLed mid-batch, as a machine that died; a fresh worker is started. The batches the
    dead worker held are failed by its expired heartbeat and resubmitted within 60 s; the
    study completes with the evaluations of an undisturbed run, nothing stored twice."""
    import datetime as dt

    env = {"CTX_TEST_SLEEP": "1.0"}
    worker = start_worker(broker, tmp_path / "worker.log", env, concurrency=2)
    process_group.append(worker)
    settings = Settings(database_url=pg_url, broker_url=broker, objective_modules=MODULE)
    assert settings.batch_timeout is None and settings.visibility_timeout >= 3600  # defaults
    with TestClient(create_app(settings)) as client:
        sid = client.post("/studies", json=SPEC).json()["id"]
        wait_for(lambda: client.get(f"/studies/{sid}").json()["progress"]["evaluations"] >= 4, 120,
                 "4 evaluations")
        seen = len(_pids(marks))
        wait_for(lambda: len(_pids(marks)) > seen, 30, "a batch of the 5th evaluation to start")
        killed_at = dt.datetime.now(dt.UTC)
        kill(worker)
        process_group.append(start_worker(broker, tmp_path / "worker2.log", env, 2))
        body = wait_status(client, sid, timeout=150)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    ref = reference(SPEC)
    assert_same_evaluations(evs, ref)
    batches = stored_once(pg_url, len(ref.evaluations), 2)
    again = [b for b in batches if b.attempts == 2]
    assert again and all(b.attempts in (1, 2) for b in batches)
    for b in again:  # resubmitted within a minute of the kill, whatever the visibility timeout
        started = b.started_at if b.started_at.tzinfo else b.started_at.replace(tzinfo=dt.UTC)
        delay = (started - killed_at).total_seconds()
        print(f"batch {b.batch_index} resubmitted {delay:.1f} s after the kill")  # for the docs
        assert 0 < delay < 60, (started, killed_at)


@pytest.mark.timeout(150)
def test_a_worker_stopped_gracefully_unregisters_at_once(broker: str, process_group,  # noqa: F811
                                                         tmp_path: Path) -> None:
    """SIGTERM to the worker's main process (``kill PID``, ``docker stop``): a warm shutdown,
    which ends by unregistering the node, so clients count its processes out the moment it
    exits rather than when its heartbeat expires 15 s later (a SIGKILLed host: the test
    above)."""
    import redis

    from services.api.executors import CeleryExecutor
    from services.keys import WORKERS_KEY, alive_key

    r = redis.Redis.from_url(broker)
    before = set(r.hkeys(WORKERS_KEY))
    worker = start_worker(broker, tmp_path / "worker.log", concurrency=2)
    process_group.append(worker)
    new = wait_for(lambda: set(r.hkeys(WORKERS_KEY)) - before, 30, "the worker to register")
    (node,) = (n.decode() for n in new)
    assert r.get(alive_key(node)) == b"2" and CeleryExecutor(broker).capacity() >= 2
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(60) == 0
    assert r.hget(WORKERS_KEY, node) is None and r.get(alive_key(node)) is None
    assert "not unregistered" not in (tmp_path / "worker.log").read_text()


# -- 1c. a worker host lost between taking a task and recording it ------------------------
#: Two moments a worker host can die in after taking a task's message from Redis, before it
#: records the task's node. Each taker takes one task message, says so, and holds it without
#: recording its node: ``unacked``, a kombu consumer exactly as a worker's (acknowledged late;
#: kombu wrote the message to its ``unacked`` hash); ``popped``, the ``BRPOP`` kombu consumes
#: with, before kombu wrote the message anywhere (it is then in no key of Redis).
TAKERS = {
    "unacked": """
import sys, time
from kombu import Connection
with Connection(sys.argv[1]) as conn:
    msg = conn.SimpleQueue("celery", no_ack=False).get(timeout=60)
    print(msg.headers["id"], flush=True)
    time.sleep(600)
""",
    "popped": """
import json, sys, time
import redis
_, raw = redis.Redis.from_url(sys.argv[1]).brpop(["celery"], timeout=60)
print(json.loads(raw)["headers"]["id"], flush=True)
time.sleep(600)
""",
}


@pytest.mark.timeout(200)
@pytest.mark.parametrize("taken", list(TAKERS))
def test_task_taken_by_a_host_lost_before_recording_it_is_resubmitted(
        taken: str, broker: str, process_group, tmp_path: Path) -> None:  # noqa: F811
    """A worker host can die after taking a task's message from Redis and before recording its
    node, and so unseen by its heartbeat (``unacked`` happened in CI: the study waited for the
    6 h visibility timeout; ``popped`` in a ``make test`` run: it waited with every worker idle,
    for ever). A
    consumer takes batch ``a`` and its process group is SIGKILLed; batch ``b`` then waits in
    the queue with no worker. ``a`` is failed as lost (``WorkerLost``, not before
    ``HEARTBEAT_TTL``) and resubmitted, ``b`` is never failed however long it waits (past the
    read of the queue that finds ``a`` gone); a worker started then runs both, each stored
    once with the values of an undisturbed run."""
    import threading

    from kombu.transport.redis import Channel

    from ctxcore.executors import run_batch
    from ctxcore.objectives.registry import ObjectiveHandle
    from ctxcore.runner import BatchRunner, Job, MemorySink
    from services.api.executors import UNACKED_KEY, CeleryExecutor
    from services.keys import HEARTBEAT_TTL

    assert UNACKED_KEY == Channel.unacked_key  # the hash kombu keeps taken messages in
    objective = ObjectiveHandle(f"{MODULE}:slow", {})
    batches = {"a": Batch.repeat(objective, (0.3,), (1.0,), [1, 2]),
               "b": Batch.repeat(objective, (-0.2,), (0.5,), [1, 2])}
    taker_log = tmp_path / "taker.log"
    taker = start_process([sys.executable, "-c", TAKERS[taken], broker], ENV, taker_log)
    process_group.append(taker)
    times: dict[str, float] = {}

    class Sink(MemorySink[str]):
        def attempt_failed(self, key: str, attempt: int, reason: str) -> None:
            times.setdefault(f"failed {key}", time.monotonic())
            super().attempt_failed(key, attempt, reason)

    def jobs() -> Iterator[Job[str]]:
        yield Job("a", batches["a"])
        wait_for(lambda: taker_log.read_text().strip() or taker.poll() is not None, 60,
                 "the consumer to take batch a")
        assert taker.poll() is None, taker_log.read_text()
        kill(taker)
        times["killed"] = time.monotonic()
        yield Job("b", batches["b"])

    sink = Sink()
    executor = CeleryExecutor(broker)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            BatchRunner(executor, attempts=3).run(jobs(), sink)
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test
            errors.append(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        wait_for(lambda: "failed a" in times or errors, 90, "batch a to be failed as lost")
        assert not errors, errors
        # b has waited in the queue as long as a was held: give it one more full window
        time.sleep(max(0.0, times["killed"] + 2 * HEARTBEAT_TTL + 6 - time.monotonic()))
        assert [(k, n) for k, n, _ in sink.failures] == [("a", 1)]
        where = "in" if taken == "unacked" else "out of"
        assert (f"stopped before recording it ({where} the broker's unacknowledged messages"
                in sink.failures[0][2]), sink.failures
        assert sink.outcomes == {}
        process_group.append(start_worker(broker, tmp_path / "worker.log"))
        thread.join(60)
        assert not thread.is_alive() and not errors, errors
    finally:
        executor.close()
    delay = times["failed a"] - times["killed"]
    print(f"{taken}: batch a failed as lost {delay:.1f} s after its consumer was killed")  # docs
    assert HEARTBEAT_TTL <= delay < 60
    assert sink.attempts == {"a": 2, "b": 1}
    assert [(k, n) for k, n, _ in sink.failures] == [("a", 1)]
    for key, batch in batches.items():
        assert sink.outcomes[key].runs == run_batch(batch).runs


def test_the_taken_task_check_reads_the_queue_once_a_ttl_and_fails_only_what_stays_out(
        broker: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """``CeleryExecutor._taken_unrecorded`` on the real broker, its clock stepped by the test
    (checks every ``LIVENESS_CHECK`` seconds, as the waiter makes them): three tasks wait in
    the queue for a minute and are never failed, with one read of the queue per
    ``HEARTBEAT_TTL``; a fourth is taken off the queue (as a dying host's ``BRPOP``) and put
    back before its second read (as a publish that reached the broker late): not failed; taken
    off again for good: failed after two reads ``HEARTBEAT_TTL`` apart, not before."""
    import types

    import redis

    from services.api import executors
    from services.api.executors import LIVENESS_CHECK, TASK_NAME, CeleryExecutor
    from services.keys import HEARTBEAT_TTL

    now = [1000.0]
    monkeypatch.setattr(executors, "time", types.SimpleNamespace(monotonic=lambda: now[0]))
    client = redis.Redis.from_url(broker)
    client.delete("celery")
    executor = CeleryExecutor(broker)  # no submit: no waiter thread, the test makes the checks
    reads = [0]
    queued_ids = executor._queued_ids

    def counted() -> set[str]:
        reads[0] += 1
        return queued_ids()

    monkeypatch.setattr(executor, "_queued_ids", counted)
    waiting = [str(uuid.uuid4()) for _ in range(3)]
    taken = str(uuid.uuid4())
    try:
        for tid in [*waiting, taken]:  # published, never consumed: no worker runs
            executor.app.send_task(TASK_NAME, args=["x", {}, []], task_id=tid)

        def raw_of(tid: str) -> bytes:
            return next(r for r in client.lrange("celery", 0, -1)
                        if json.loads(r)["headers"]["id"] == tid)

        pending = [*waiting, taken]

        def check() -> list[str]:
            lost = [t for t, _ in executor._taken_unrecorded(list(pending))]
            for t in lost:  # as _check_liveness: a failed task is no longer pending
                pending.remove(t)
            now[0] += LIVENESS_CHECK
            return lost

        raw = raw_of(taken)
        client.lrem("celery", 1, raw)  # taken off the queue
        log = [check() for _ in range(4)]  # 0, 5, 10, 15 s: due at 15 s, read, out
        assert log == [[]] * 4 and reads[0] == 1
        client.lpush("celery", raw)  # back in the queue before the read that would confirm
        log = [check() for _ in range(3)]  # 20, 25, 30 s: the confirming read finds it
        assert log == [[]] * 3 and reads[0] == 2
        client.lrem("celery", 1, raw)  # taken for good
        lost_at = None
        for step in range(12):  # 35 .. 90 s
            got = check()
            assert set(got) <= {taken}, got  # the waiting ones are never failed
            if got:
                lost_at = step
        assert lost_at is not None
        # gone since the read at 30 s: out from the read at 45 s, failed at the read at 60 s
        t_lost = 35 + LIVENESS_CHECK * lost_at
        assert t_lost == 45 + HEARTBEAT_TTL, t_lost
        # one read per HEARTBEAT_TTL with the backlog: at 15, 30, 45, 60, 75 and 90 s
        assert reads[0] == 90 // HEARTBEAT_TTL, reads[0]
    finally:
        executor.close()
        client.delete("celery")


# -- 2. the API process dies mid-study ---------------------------------------------------------
@pytest.mark.timeout(180)
def test_killed_api_process_resumes_from_sql(pg_url: str, process_group,  # noqa: F811
                                             tmp_path: Path) -> None:
    env = {"CTX_DATABASE_URL": pg_url, "CTX_WORKERS": "0", "CTX_LEASE_TTL": "30",
           "CTX_OBJECTIVE_MODULES": MODULE, "CTX_TEST_SLEEP": "0.15"}
    first, base = start_server(env, tmp_path / "serve1.log")
    process_group.append(first)
    sid = httpx.post(f"{base}/studies", json=SPEC, timeout=10).json()["id"]
    wait_for(lambda: httpx.get(f"{base}/studies/{sid}").json()["progress"]["evaluations"] >= 3,
             60, "three evaluations")
    kill(first)
    db = Database(pg_url)
    try:
        with db.session() as s:
            row = s.get(StudyRow, sid)
            assert row.status == "running" and row.lease_owner  # a lease left behind
            done_before = row.evaluations_done
    finally:
        db.dispose()
    assert done_before < ctxcore.StudySpec.model_validate(SPEC).total_evaluations
    second, base = start_server(env, tmp_path / "serve2.log")  # lease ttl 30 s: no waiting
    process_group.append(second)
    with httpx.Client(base_url=base, timeout=10) as client:
        body = wait_status(client, sid, timeout=90)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
        art = client.get(f"/studies/{sid}/policy").json()
    ref = reference(SPEC)
    assert_same_evaluations(evs, ref)
    stored_once(pg_url, len(ref.evaluations), 2)
    policy = Policy.from_json(json.dumps(art))
    assert policy.version == ref.policy.version
    for t in (0.1, 0.9, 1.7):
        assert float(policy.predict([t]).mean[0]) == pytest.approx(
            float(ref.policy.predict([t]).mean[0]), abs=1e-9)


# -- 3. the broker goes away and comes back ------------------------------------------------------
@pytest.fixture
def own_redis(tmp_path: Path) -> Iterator[dict]:
    """A private ``redis-server`` on a free port (never the machine's 6379), restartable."""
    exe = "/usr/bin/redis-server"
    if not Path(exe).exists():
        fail_or_skip("redis-server is not installed")
    port = free_port()
    state: dict = {"port": port, "proc": None}

    def start() -> None:
        proc = start_process([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                              "--appendonly", "no", "--daemonize", "no"], {},
                             tmp_path / f"redis-{time.time_ns()}.log")
        state["proc"] = proc
        wait_for(lambda: _accepts(port), 20, "redis-server to listen")

    state["start"] = start
    start()
    try:
        yield state
    finally:
        if state["proc"] is not None and state["proc"].poll() is None:
            kill(state["proc"])


def _accepts(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


@pytest.mark.timeout(180)
def test_broker_outage_study_waits_then_completes(pg_url: str, own_redis: dict,  # noqa: F811
                                                 process_group, tmp_path: Path) -> None:  # noqa: F811
    url = f"redis://127.0.0.1:{own_redis['port']}/0"
    process_group.append(start_worker(url, tmp_path / "worker.log", {"CTX_TEST_SLEEP": "0.3"}))
    settings = Settings(database_url=pg_url, broker_url=url, lease_ttl=10,
                        objective_modules=MODULE)
    with TestClient(create_app(settings)) as client:
        sid = client.post("/studies", json=SPEC).json()["id"]
        wait_for(lambda: client.get(f"/studies/{sid}").json()["progress"]["evaluations"] >= 2,
                 60, "two evaluations")
        kill(own_redis["proc"])
        time.sleep(4)
        during = client.get(f"/studies/{sid}").json()
        assert during["status"] == "running", during  # waiting, not failed
        assert client.get("/healthz").json()["broker"].startswith("error")
        own_redis["start"]()
        body = wait_status(client, sid, timeout=120)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    ref = reference(SPEC)
    assert_same_evaluations(evs, ref)
    assert all(e["status"] == "done" for e in evs)
    stored_once(pg_url, len(ref.evaluations), 2)


# -- 4. objectives that fail -------------------------------------------------------------------
FAULTY = {**SPEC, "objective": {"name": f"{MODULE}:raises", "simulations": 2, "batch_size": 1},
          "outer": {"iterations": 1, "initial": 1}, "inner": {"iterations": 2, "initial": 4}}


def _check_failure_rule(evs: list[dict], batches_of: dict, reason: str, attempts: int,
                        spec: dict) -> None:
    from tests import reliability_objectives as ro

    ref = ctxcore.run_study(ctxcore.StudySpec.model_validate(spec), objective=ro.raises)
    # same requests, same statuses, same values as run_study: a failed point is skipped
    assert [e["status"] for e in evs] == [e.status for e in ref.evaluations]
    assert [e["value"] for e in evs] == [e.value for e in ref.evaluations]
    assert [e["variables"]["z"] for e in evs] == [e.request.z[0] for e in ref.evaluations]
    failed = [e for e in evs if e["status"] == "failed"]
    assert failed and len(failed) < len(evs)
    for e in failed:
        assert e["value"] is None and e["variables"]["z"] > ro.FAIL_ABOVE
        assert f"failed {attempts} times" in e["error"] and reason in e["error"], e["error"]
        assert e["metrics"] is None
    assert all(e["error"] is None and e["value"] is not None for e in evs if e not in failed)
    # the failing batches were attempted exactly `attempts` times
    assert {b.attempts for b in batches_of["failed"]} == {attempts}
    assert {b.attempts for b in batches_of["done"]} == {1}


def _batches(url: str) -> dict[str, list[BatchRow]]:
    db = Database(url)
    try:
        with db.session() as s:
            rows = list(s.scalars(select(BatchRow)).all())
    finally:
        db.dispose()
    return {"failed": [b for b in rows if b.status == "failed"],
            "done": [b for b in rows if b.status == "done"]}


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("name", "reason"), [
    ("raises", "ValueError: z="), ("returns_nan", "non-finite value nan"),
    ("returns_inf", "non-finite value inf")])
def test_failing_objective_is_retried_then_skipped(tmp_path: Path, name: str, reason: str
                                                   ) -> None:
    url = f"sqlite:///{tmp_path / 'f.db'}"
    settings = Settings(database_url=url, workers=0, batch_attempts=2,
                        objective_modules=MODULE)
    spec = {**FAULTY, "objective": {**FAULTY["objective"], "name": f"{MODULE}:{name}"}}
    with TestClient(create_app(settings)) as client:
        sid = client.post("/studies", json=spec).json()["id"]
        body = wait_status(client, sid, timeout=90)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    _check_failure_rule(evs, _batches(url), reason, attempts=2, spec=spec)


@pytest.mark.timeout(150)
def test_hanging_batch_times_out_then_skipped(pg_url: str, broker: str, marks: Path,  # noqa: F811
                                             process_group, tmp_path: Path) -> None:  # noqa: F811
    process_group.append(start_worker(broker, tmp_path / "worker.log"))
    settings = Settings(database_url=pg_url, broker_url=broker, batch_attempts=2,
                        batch_timeout=1.0, batch_timeout_grace=1.0, objective_modules=MODULE)
    spec = {**FAULTY, "objective": {**FAULTY["objective"], "name": f"{MODULE}:hangs",
                                    "simulations": 1}}
    with TestClient(create_app(settings)) as client:
        t0 = time.monotonic()
        sid = client.post("/studies", json=spec).json()["id"]
        body = wait_status(client, sid, timeout=120)
        elapsed = time.monotonic() - t0
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    failed = [e for e in evs if e["status"] == "failed"]
    assert failed
    # the worker's soft time limit (1 s) stopped each hanging run, well before the runner's own
    # wait (timeout + 2 x grace = 3 s) would have: no 60 s sleep was waited out
    assert elapsed < 60 * len(failed)
    # the same rule as run_study on the equivalent raising objective, with the soft limit's reason
    _check_failure_rule(evs, _batches(pg_url), "SoftTimeLimitExceeded", attempts=2, spec=spec)


# -- 5. two API processes on one database ----------------------------------------------------
def _owner(url: str, sid: str) -> tuple[str | None, str]:
    db = Database(url)
    try:
        with db.session() as s:
            row = s.get(StudyRow, sid)
            return row.lease_owner, row.status
    finally:
        db.dispose()


@pytest.mark.timeout(180)
def test_two_api_processes_one_driver_and_takeover(pg_url: str, process_group,  # noqa: F811
                                                   tmp_path: Path) -> None:
    ttl = 3.0
    spec = {**SPEC, "outer": {"iterations": 3, "initial": 1}}
    env = {"CTX_DATABASE_URL": pg_url, "CTX_WORKERS": "0", "CTX_LEASE_TTL": str(ttl),
           "CTX_OBJECTIVE_MODULES": MODULE, "CTX_TEST_SLEEP": "0.5"}
    a, base_a = start_server(env, tmp_path / "a.log")
    process_group.append(a)
    b, base_b = start_server(env, tmp_path / "b.log")
    process_group.append(b)
    sid = httpx.post(f"{base_a}/studies", json=spec, timeout=10).json()["id"]
    owner = wait_for(lambda: _owner(pg_url, sid)[0], 30, "a lease owner")
    assert f":{a.pid}:" in owner
    # B scans for orphans every ttl/3 s; for 1.5 lease periods it never drives the study
    deadline = time.monotonic() + 1.5 * ttl
    while time.monotonic() < deadline:
        o, status = _owner(pg_url, sid)
        assert status == "completed" or f":{a.pid}:" in (o or ""), o
        time.sleep(0.2)
    done = httpx.get(f"{base_b}/studies/{sid}").json()["progress"]["evaluations"]
    assert 0 < done < ctxcore.StudySpec.model_validate(spec).total_evaluations
    # A stops without a word (frozen, then killed): its pid still exists while frozen, so B
    # may take the study only when the lease has expired
    os.killpg(a.pid, signal.SIGSTOP)
    t_stop = time.monotonic()
    new_owner = wait_for(lambda: (o := _owner(pg_url, sid)[0]) and f":{b.pid}:" in o and o,
                         4 * ttl, "B to take over")
    assert time.monotonic() - t_stop >= ttl - 1.5, "taken before the lease expired"
    kill(a)
    assert new_owner != owner
    with httpx.Client(base_url=base_b, timeout=10) as client:
        body = wait_status(client, sid, timeout=90)
        assert body["status"] == "completed", body
        evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    ref = reference(spec)
    assert_same_evaluations(evs, ref)  # nothing duplicated, nothing lost
    stored_once(pg_url, len(ref.evaluations), 2)


# -- 6. a duplicated delivery --------------------------------------------------------------------
DUPLICATED = 2  # the first tasks of the study, each published twice with the same task id


@pytest.mark.timeout(150)
def test_task_delivered_twice_through_the_broker_is_stored_once(
        pg_url: str, broker: str, marks: Path, process_group, tmp_path: Path) -> None:  # noqa: F811
    """One task message published twice on the broker with the same task id (what a Redis
    redelivery or a producer retry does): the worker runs both, the client and the store keep
    one result; the study ends with an undisturbed run's evaluations."""
    from celery import Celery
    from celery.signals import after_task_publish

    process_group.append(start_worker(broker, tmp_path / "worker.log"))
    publisher = Celery("dup-publisher", broker=broker)
    publisher.conf.update(task_serializer="json", accept_content=["json"])
    duplicated: list[str] = []

    def publish_again(sender=None, headers=None, body=None, **_):
        task_id = (headers or {}).get("id")
        if sender != "ctx.run_batch" or len(duplicated) >= DUPLICATED or task_id in duplicated:
            return
        duplicated.append(task_id)  # before publishing: this handler sees that publish too
        args, kwargs, _embed = body
        publisher.send_task("ctx.run_batch", args=args, kwargs=kwargs, task_id=task_id)

    after_task_publish.connect(publish_again, weak=False)
    spec = {**SPEC, "outer": {"iterations": 1, "initial": 1}}
    settings = Settings(database_url=pg_url, broker_url=broker, objective_modules=MODULE)
    try:
        with TestClient(create_app(settings)) as client:
            sid = client.post("/studies", json=spec).json()["id"]
            body = wait_status(client, sid, timeout=120)
            assert body["status"] == "completed", body
            evs = client.get(f"/studies/{sid}/evaluations").json()["data"]
    finally:
        after_task_publish.disconnect(publish_again)
    assert len(duplicated) == DUPLICATED
    ref = reference(spec)
    assert_same_evaluations(evs, ref)
    n_runs = 2 * len(ref.evaluations)
    # the worker ran every duplicated task twice (one run each: batch_size 1) ...
    assert len(_pids(marks)) == n_runs + DUPLICATED
    # ... and one result per batch was kept: no resubmission, one run row per run
    batches = stored_once(pg_url, len(ref.evaluations), 2)
    assert all(b.attempts == 1 for b in batches)
    assert body["progress"]["simulations"] == n_runs


@pytest.mark.timeout(120)
def test_store_keeps_one_result_one_tell_and_fences(pg_url: str, broker: str,  # noqa: F811
                                                    process_group, tmp_path: Path  # noqa: F811
                                                    ) -> None:
    from services.api.db import upgrade
    from services.api.executors import CeleryExecutor
    from services.api.store import EvaluationOutcome, Store

    process_group.append(start_worker(broker, tmp_path / "worker.log"))
    upgrade(pg_url)
    db = Database(pg_url)
    store = Store(db)
    executor = CeleryExecutor(broker)
    try:
        study = store.create_study("dup", SPEC)
        eval_id, _ = store.open_evaluation(study.id, 0, 0, 0, "sobol", [0.3], [1.1], [7, 8],
                                           [[7], [8]])
        handle = ctxcore.objectives.get(f"{MODULE}:slow")
        # two results for one batch key (two tasks): the second store is a no-op
        batch = Batch.repeat(handle, [0.3], [1.1], [7])
        first = executor.submit(batch).result(60)
        second = executor.submit(batch).result(60)
        assert first.runs == second.runs
        assert store.store_batch_result(study.id, eval_id, 0, first.runs, first.worker, 0.1, 0)
        assert not store.store_batch_result(study.id, eval_id, 0, second.runs, "other", 0.2, 0)
        # even a different payload for a stored key is ignored
        assert not store.store_batch_result(study.id, eval_id, 0, [{"value": 99.0}], "x", 0.3, 0)
        runs = store.runs(eval_id)
        assert [(r.run_index, r.seed, r.value) for r in runs] == [(0, 7, first.runs[0]["value"])]
        assert store.get_study(study.id).simulations_done == 1
        b0 = store.batches(eval_id)[0]
        assert (b0.worker, b0.results) == (first.worker, first.runs)
        # the tell is once too
        outcome = EvaluationOutcome(value=1.0, status="done", error=None, metrics=None,
                                    workers=[], checkpoint={}, next_position=(0, 1),
                                    best_value=1.0)
        assert store.finish_evaluation(study.id, eval_id, outcome)
        assert not store.finish_evaluation(study.id, eval_id, outcome)
        assert store.get_study(study.id).evaluations_done == 1
        # an orchestrator without the lease cannot tell (fencing)
        ev2, _ = store.open_evaluation(study.id, 1, 0, 1, "sobol", [0.5], [1.1], [7, 8],
                                       [[7], [8]])
        epoch = store.acquire_lease(study.id, "owner-a", 30)
        assert epoch is not None
        assert not store.finish_evaluation(study.id, ev2, outcome, owner="owner-b", epoch=epoch)
        assert not store.finish_evaluation(study.id, ev2, outcome, owner="owner-a",
                                           epoch=epoch - 1)
        assert store.finish_evaluation(study.id, ev2, outcome, owner="owner-a", epoch=epoch)
        assert store.get_study(study.id).evaluations_done == 2
    finally:
        executor.close()
        db.dispose()
