"""``/policy`` while its database is stalled (issue 14, item 7).

A private PostgreSQL (``initdb`` into a temporary directory, ``pg_ctl`` on a free port), a real
``ctx serve`` on it, a study completed so its policy is published; then every process of that
PostgreSQL is frozen with SIGSTOP (a hung database server: connections stay open, queries never
answer). ``/policy`` must keep answering the cached version within 100 ms each, ``/healthz``
must report the database unresponsive after its timeout instead of hanging, and a request that
does need the database (an unknown study) hangs on its own thread without freezing the loop.
SIGCONT at the end: the hung request gets its answer.
"""

from __future__ import annotations

import gc
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from private_pg import PrivatePostgres
from service_fixtures import TINY_SPEC, start_serve, wait_status

from bench.common import stop
from ctxcore.policy import Policy

BOUND = 0.100  # seconds, each /policy answer while frozen (goal p50 <= 2 ms; before: a hang)
TTL = 0.2  # CTX_POLICY_CACHE_TTL: the cache is stale (and revalidates) during the whole freeze


@pytest.fixture
def private_pg() -> Iterator[PrivatePostgres]:
    pg = PrivatePostgres()
    pg.start()
    try:
        yield pg
    finally:
        try:
            pg.signal(signal.SIGCONT)  # never leave it frozen
        except (OSError, ValueError):
            pass
        pg.close()


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _query_while_frozen(client: httpx.Client, sid: str, version: int, expected: float,
                        t_frozen: float) -> list[float]:
    """GET and POST /policy until 4 s after the freeze (past /healthz's 2 s database timeout);
    each must answer the cached version. Returns the latencies."""
    latencies = []
    while time.monotonic() - t_frozen < 4.0:
        dt, r = _timed(client, "GET", f"/policy/{sid}", params={"context": "0.7"})
        assert r.status_code == 200, r.text
        assert r.json()["policy_version"] == version
        assert r.json()["variables"]["z"] == pytest.approx(expected, abs=1e-12)
        latencies.append(dt)
        dt, r = _timed(client, "POST", f"/policy/{sid}", json={"contexts": [[0.7]]})
        assert r.status_code == 200 and r.json()["policy_version"] == version
        latencies.append(dt)
    return latencies


def _timed(client: httpx.Client, method: str, url: str, **kw) -> tuple[float, httpx.Response]:
    t0 = time.perf_counter()
    r = client.request(method, url, **kw)
    return time.perf_counter() - t0, r


@pytest.mark.timeout(240)
def test_policy_answers_from_cache_while_the_database_is_frozen(private_pg: PrivatePostgres,
                                                                 tmp_path: Path) -> None:
    env = {"CTX_DATABASE_URL": private_pg.url, "CTX_WORKERS": "0",
           "CTX_POLICY_CACHE_TTL": str(TTL), "CTX_LEASE_TTL": "5"}
    proc, base = start_serve(env, tmp_path / "serve.log", timeout=90)
    hung: dict = {}
    try:
        with httpx.Client(base_url=base, timeout=30) as client:
            sid = client.post("/studies", json=TINY_SPEC).json()["id"]
            body = wait_status(client, sid, timeout=120)
            assert body["status"] == "completed", body
            artifact = client.get(f"/studies/{sid}/policy").json()
            version = body["policy_version"]
            assert version >= 1
            expected = Policy(artifact).predict(np.array([[0.7]])).mean[0, 0]
            big = [[float(t)] for t in np.linspace(0.0, 2.0, 2000)]
            r = client.get(f"/policy/{sid}", params={"context": "0.7"})
            assert r.status_code == 200 and r.json()["policy_version"] == version

            frozen = private_pg.signal(signal.SIGSTOP)
            assert len(frozen) >= 2  # the postmaster and its background processes
            t_frozen = time.monotonic()
            # a request that must read the database: hangs on its thread until SIGCONT
            unknown = str(uuid.uuid4())

            def needs_db() -> None:
                with httpx.Client(base_url=base, timeout=120) as c:
                    hung["t0"] = time.monotonic()
                    hung["response"] = c.get(f"/policy/{unknown}", params={"context": "0.7"})
                    hung["t1"] = time.monotonic()

            def health() -> None:
                with httpx.Client(base_url=base, timeout=60) as c:
                    t0 = time.monotonic()
                    hung["health"] = c.get("/healthz")
                    hung["health_seconds"] = time.monotonic() - t0

            threads = [threading.Thread(target=needs_db), threading.Thread(target=health)]
            for t in threads:
                t.start()
            time.sleep(2 * TTL)  # the cached entry is stale: every request revalidates
            latencies = []
            gc.disable()  # this process's collector is not what is measured (a full collection
            try:          # of pytest's heap took ~50 ms, always at the same request)
                latencies += _query_while_frozen(client, sid, version, expected, t_frozen)
                # a large batch (computed in the threadpool) while frozen, then the loop is free
                t_big, r = _timed(client, "POST", f"/policy/{sid}", json={"contexts": big})
                assert r.status_code == 200 and len(r.json()["results"]) == len(big)
                dt, r = _timed(client, "GET", f"/policy/{sid}", params={"context": "1.5"})
                assert r.status_code == 200
                latencies.append(dt)
            finally:
                gc.enable()
            threads[1].join(30)
            assert "response" not in hung  # the database request is still waiting
            # still frozen all along: every PostgreSQL process is stopped (state T)
            assert {_state(pid) for pid in frozen} == {"T"}

            lat = np.array(latencies) * 1e3
            print(f"\n/policy while frozen: {len(lat)} requests, p50 {np.median(lat):.2f} ms, "
                  f"p99 {np.percentile(lat, 99):.2f} ms, max {lat.max():.2f} ms; "
                  f"{len(big)}-context POST {t_big * 1e3:.0f} ms; /healthz "
                  f"{hung['health_seconds']:.2f} s")
            assert len(lat) >= 20
            assert lat.max() <= BOUND * 1e3, lat.max()
            assert hung["health"].status_code == 503
            health_body = hung["health"].json()
            assert health_body["database"] == "error: no answer within 2 s", health_body
            assert 1.9 <= hung["health_seconds"] <= 10

            private_pg.signal(signal.SIGCONT)
            threads[0].join(60)
            assert hung["response"].status_code == 404  # answered once the database was back
            assert hung["t1"] - t_frozen >= 4.0
            assert client.get("/healthz").status_code == 200
    finally:
        try:
            private_pg.signal(signal.SIGCONT)
        except (OSError, ValueError):
            pass
        stop(proc)
