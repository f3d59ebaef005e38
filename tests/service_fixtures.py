"""Fixtures of the service tests: real PostgreSQL, Redis and Celery worker processes.

Under ``CI=true`` a missing service FAILS the test that needs it; elsewhere it is skipped.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from bench.common import stop  # the benches' process-group stop: SIGTERM, SIGKILL after 15 s

PG_HOST, PG_PORT = "127.0.0.1", 5432
REDIS_HOST, REDIS_PORT = "127.0.0.1", 6379
#: The Redis databases of the tests that share :func:`redis_broker`, one per pytest-xdist
#: worker (``make test`` runs ``-n 2 --dist loadfile``): each is flushed by the fixture, so two
#: workers must never share one. ``tests/test_reliability.py`` (9) and
#: ``tests/test_worker_allowlist.py`` (6) have their own, which ``--dist loadfile`` keeps on one
#: worker; the benchmarks use 11 and 12.
SHARED_REDIS_DBS = (13, 14, 15)


def _worker_redis_db() -> int:
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")  # gwN under xdist, unset without it
    index = int(worker.removeprefix("gw") or 0)
    if index >= len(SHARED_REDIS_DBS):
        raise RuntimeError(f"pytest-xdist worker {worker}: the tests have Redis databases for "
                           f"{len(SHARED_REDIS_DBS)} workers only; run with -n "
                           f"{len(SHARED_REDIS_DBS)} or fewer")
    return SHARED_REDIS_DBS[index]


REDIS_DB = _worker_redis_db()  # flushed by the fixture
BROKER_URL = f"redis://{REDIS_HOST}:{REDIS_PORT}/{REDIS_DB}"
ROOT = Path(__file__).resolve().parent.parent
CTX = str(Path(sys.executable).with_name("ctx"))
#: The import path of the fault tests' objectives (``MODULE:slow``, ``MODULE:gated``, ...).
MODULE = "tests.reliability_objectives"
if str(ROOT) not in sys.path:  # the import-path objectives live in tests/
    sys.path.insert(0, str(ROOT))

TINY_SPEC = {
    "name": "tiny",
    "objective": {"name": "synthetic.quadratic1d", "simulations": 3, "batch_size": 2},
    "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
    "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 2, "initial": 2},
    "seed": 3,
}


def require_service(name: str, host: str, port: int) -> None:
    """Fail (under CI) or skip when ``host:port`` does not accept connections."""
    try:
        with socket.create_connection((host, port), timeout=2):
            return
    except OSError as exc:
        fail_or_skip(f"{name} is not reachable at {host}:{port}: {exc}")


def fail_or_skip(msg: str) -> None:
    """A missing service or tool: fail under ``CI=true`` (CI must never skip), skip otherwise."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg)
    pytest.skip(msg)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def scratch_pg_database() -> Iterator[str]:
    """A fresh PostgreSQL database (its SQLAlchemy URL), dropped on exit."""
    require_service("PostgreSQL", PG_HOST, PG_PORT)
    import psycopg

    name = f"ctx_test_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(f"host={PG_HOST} port={PG_PORT} user=postgres dbname=test",
                         autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    try:
        yield f"postgresql+psycopg://postgres@{PG_HOST}:{PG_PORT}/{name}"
    finally:
        with psycopg.connect(f"host={PG_HOST} port={PG_PORT} user=postgres dbname=test",
                             autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def pg_url() -> Iterator[str]:
    """A scratch PostgreSQL database, dropped afterwards."""
    with scratch_pg_database() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """Every store backend: a SQLite file and a scratch PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'ctx.db'}"
    return request.getfixturevalue("pg_url")


@pytest.fixture(name="store")
def store_fixture(db_url: str) -> Iterator[Any]:
    """A ``services.api.store.Store`` on every backend, migrated to the head revision."""
    from services.api.db import Database, upgrade
    from services.api.store import Store

    upgrade(db_url)
    db = Database(db_url)
    yield Store(db)
    db.dispose()


@pytest.fixture(scope="module")
def redis_broker() -> str:
    """The test Redis database, flushed."""
    require_service("Redis", REDIS_HOST, REDIS_PORT)
    import redis

    redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=REDIS_DB).flushdb()
    return BROKER_URL




def default_sigint() -> None:
    """``preexec_fn`` for a child a test will Ctrl-C: SIGINT back to its default, because a
    test run started in the background by a shell without job control (``make test &``)
    ignores SIGINT, and an ignored signal stays ignored in every child (Python then installs
    no KeyboardInterrupt handler)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start_process(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """Start a subprocess in its own process group (killed as a group in teardown)."""
    fh = log.open("wb")
    return subprocess.Popen(args, cwd=ROOT, env={**os.environ, **env}, stdout=fh,
                            stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture(scope="module")
def celery_worker(redis_broker: str, tmp_path_factory: pytest.TempPathFactory
                  ) -> Iterator[subprocess.Popen[bytes]]:
    """A real ``ctx worker -c 2`` process on the test broker, ready to take tasks."""
    log = tmp_path_factory.mktemp("worker") / "worker.log"
    proc = start_process([CTX, "worker", "-c", "2", "-n", f"test-{uuid.uuid4().hex[:6]}@%h"],
                         {"CTX_BROKER_URL": redis_broker}, log)
    try:
        wait_worker_ready(proc, log, 60)
        yield proc
    finally:
        stop(proc)


def wait_worker_ready(proc: subprocess.Popen[bytes], log: Path, timeout: float = 90) -> None:
    """Wait for a ``ctx worker``'s "ready." line; fail with its log when it exits or times out."""
    deadline = time.monotonic() + timeout
    while b"ready." not in log.read_bytes():
        if proc.poll() is not None or time.monotonic() > deadline:
            pytest.fail(f"worker did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.3)


@pytest.fixture
def process_group() -> Iterator[list[subprocess.Popen[bytes]]]:
    """Processes a test starts; every one is killed in teardown."""
    procs: list[subprocess.Popen[bytes]] = []
    yield procs
    for p in procs:
        stop(p)


def wait_serving(base: str, log: Path, proc: subprocess.Popen[bytes] | None = None,
                 statuses: tuple[int, ...] = (200,), timeout: float = 60.0) -> None:
    """Poll ``GET base/healthz`` until it answers one of ``statuses``; on timeout (or when
    ``proc`` exits) fail with the tail of the server's log."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{base}/healthz", timeout=2).status_code in statuses:
                return
        except httpx.HTTPError:
            pass
        if (proc is not None and proc.poll() is not None) or time.monotonic() > deadline:
            raise AssertionError(f"ctx serve did not start:\n{log.read_text()[-3000:]}")
        time.sleep(0.3)


def start_serve(env: dict[str, str], log: Path, timeout: float = 60.0
                ) -> tuple[subprocess.Popen[bytes], str]:
    """A real ``ctx serve`` on a free port with ``env``, answering ``/healthz``: the process
    and its base URL (stop it with ``stop``)."""
    port = free_port()
    proc = start_process([CTX, "serve", "--port", str(port), "--log-level", "warning"], env, log)
    base = f"http://127.0.0.1:{port}"
    try:
        wait_serving(base, log, proc, timeout=timeout)
    except BaseException:
        stop(proc)
        raise
    return proc, base


def wait_status(client, study_id: str, statuses: tuple[str, ...] = ("completed", "failed",
                                                                    "cancelled"),
                timeout: float = 120.0) -> dict:
    """Poll ``GET /studies/{id}`` until its status is one of ``statuses``."""
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(f"/studies/{study_id}").json()
        if body["status"] in statuses:
            return body
        if time.monotonic() > deadline:
            raise AssertionError(f"study still {body['status']} after {timeout}s: {body}")
        time.sleep(0.2)


assert shutil.which(CTX) or Path(CTX).exists(), f"the ctx script is not installed at {CTX}"


def reference(spec: dict[str, Any]) -> Any:
    """The undisturbed run of a fault test's spec: the same spec on the registered objective
    ``synthetic.quadratic1d`` (which every objective of :data:`MODULE` wraps), in this
    process."""
    import ctxcore

    return ctxcore.run_study(ctxcore.StudySpec.model_validate(
        {**spec, "objective": {**spec["objective"], "name": "synthetic.quadratic1d"}}))
