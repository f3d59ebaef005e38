"""Store guarantees on both backends, ``ctx run`` and ``ctx db upgrade``, Alembic up and down."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time

import pytest
import yaml
from service_fixtures import (  # noqa: F401
    CTX,
    ROOT,
    TINY_SPEC,
    db_url,
    default_sigint,
    pg_url,
    store_fixture,
)
from sqlalchemy import create_engine, inspect, select
from sqlalchemy.exc import DBAPIError

from services.api.db import Database, downgrade, upgrade
from services.api.models import StudyRow
from services.api.store import Store

TABLES = {"studies", "evaluations", "batches", "runs", "solutions", "policies"}


def test_lease_is_exclusive_until_expiry(store: Store) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    assert store.acquire_lease(sid, "a", ttl=0.5) == 1
    assert store.get_study(sid).status == "running"
    assert store.acquire_lease(sid, "b", ttl=0.5) is None
    assert store.acquire_lease(sid, "a", ttl=0.5) == 2  # the holder keeps it, at a new epoch
    assert store.renew_leases({sid: 2}, "b", ttl=5) == set()
    assert store.renew_leases({sid: 1}, "a", ttl=5) == set()  # the older epoch is fenced out
    assert store.renew_leases({sid: 2}, "a", ttl=0.5) == {sid}
    time.sleep(0.7)
    assert [free for row, free in store.active_leases("x") if row.id == sid] == [True]
    assert store.acquire_lease(sid, "b", ttl=5) == 3  # expired: taken over
    assert [free for row, free in store.active_leases("x") if row.id == sid] == [False]
    assert store.acquire_lease(sid, "a", ttl=5) is None
    assert store.acquire_lease(sid, "c", ttl=5, dead_owner="b") == 4  # a dead holder
    assert not store.release_lease(sid, "b", 3) and not store.release_lease(sid, "c", 3)
    assert store.release_lease(sid, "c", 4)


@pytest.mark.timeout(60)  # without the server's timeout the takeover below waits forever
def test_a_holder_frozen_in_a_write_does_not_block_the_takeover(pg_url: str) -> None:  # noqa: F811
    """A lease holder frozen inside a fenced write (the study row locked ``FOR UPDATE``, never
    committed: a SIGSTOPped or cut-off orchestrator) on the service's engine, whose sessions
    PostgreSQL ends after ``idle_in_transaction_timeout``: once that ends the frozen session,
    another owner takes the expired lease, and the frozen holder's late commit fails."""
    upgrade(pg_url)
    frozen_db = Database(pg_url, idle_in_transaction_timeout=3.0)
    other_db = Database(pg_url)
    try:
        a, b = Store(frozen_db), Store(other_db)
        sid = a.create_study("s", TINY_SPEC).id
        epoch = a.acquire_lease(sid, "a", ttl=0.5)
        frozen = frozen_db._sessions()
        assert Store._lock_study(frozen, sid, "a", epoch)  # then it stops: no statement more
        with other_db.session() as s, pytest.raises(DBAPIError):  # the row is locked now
            s.scalar(select(StudyRow.id).where(StudyRow.id == sid).with_for_update(nowait=True))
        time.sleep(0.7)  # the lease has expired; the frozen session still holds the row
        assert b.acquire_lease(sid, "b", ttl=30) == epoch + 1  # waits for the server to end it
        assert b.get_study(sid).lease_owner == "b"
        with pytest.raises(DBAPIError):
            frozen.execute(select(StudyRow.id))
        frozen.close()
    finally:
        frozen_db.dispose()
        other_db.dispose()


def test_lease_expiry_uses_the_database_clock(store: Store, monkeypatch) -> None:
    """A host whose clock runs an hour ahead (or behind) neither steals nor loses a lease: no
    lease decision reads the host's clock."""
    sid = store.create_study("s", TINY_SPEC).id
    assert store.acquire_lease(sid, "a", ttl=30) == 1
    real = time.time
    for skew in (3600.0, -3600.0):
        monkeypatch.setattr(time, "time", lambda skew=skew: real() + skew)
        assert store.acquire_lease(sid, "b", ttl=30) is None
        assert [free for row, free in store.active_leases("b") if row.id == sid] == [False]
        assert store.renew_leases({sid: 1}, "a", ttl=30) == {sid}
    monkeypatch.setattr(time, "time", real)
    with store.db.session() as s:  # the expiry is on the database's clock, ~30 s from its now
        expires, now = s.execute(select(StudyRow.lease_expires, store.db_now())
                                 .where(StudyRow.id == sid)).one()
    assert 25 < expires - now <= 30


def test_transitions_are_compare_and_set(store: Store) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    assert store.transition(sid, ("queued", "running"), "paused")
    assert not store.transition(sid, ("queued", "running"), "paused")
    assert not store.acquire_lease(sid, "a", ttl=5)  # paused studies are not driven
    assert store.transition(sid, ("paused",), "cancelled")
    assert store.get_study(sid).finished_at is not None


def test_batch_result_is_stored_once(store: Store) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    ev, batches = store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], [7, 8, 9],
                                        [[7, 8], [9]])
    assert sorted(batches) == [0, 1]
    runs = [{"value": 1.0, "extra": 2.0}, {"value": 3.0}]
    assert store.store_batch_result(sid, ev, 0, runs, "w1", 0.1, 0)
    assert not store.store_batch_result(sid, ev, 0, [{"value": 5.0}, {"value": 6.0}], "w2",
                                        0.1, 0)
    assert [r.value for r in store.runs(ev)] == [1.0, 3.0]
    assert [r.seed for r in store.runs(ev)] == [7, 8]
    assert store.get_study(sid).simulations_done == 2
    # reopening the same request finds the stored batch (a restarted orchestrator)
    ev2, again = store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], [7, 8, 9],
                                       [[7, 8], [9]])
    assert ev2 == ev and again[0].status == "done" and again[0].results == runs
    assert again[1].status == "pending"


@pytest.mark.timeout(120)
def test_alembic_upgrade_and_downgrade_on_postgresql(pg_url: str) -> None:  # noqa: F811
    upgrade(pg_url)
    engine = create_engine(pg_url)
    try:
        assert TABLES <= set(inspect(engine).get_table_names())
        downgrade(pg_url, "base")
        assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    finally:
        engine.dispose()
    out = subprocess.run([CTX, "db", "upgrade", "--url", pg_url], capture_output=True,
                         text=True, cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    engine = create_engine(pg_url)
    try:
        assert TABLES <= set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _gated_run_args(tmp_path):
    """A tiny ``ctx run`` whose first evaluation's 3 runs pass the gate and whose next run
    waits at it, so a signal always lands mid-study, whatever the machine's speed: the spec,
    its path, the output and gate directories, the environment and the command."""
    spec_path = tmp_path / "tiny.yaml"
    spec = {**TINY_SPEC, "outer": {"iterations": 3, "initial": 1},
            "objective": {**TINY_SPEC["objective"],
                          "name": "tests.reliability_objectives:gated"}}
    spec_path.write_text(yaml.safe_dump(spec))
    out, gate = tmp_path / "out", tmp_path / "gate"
    gate.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CTX_TEST_GATE": str(gate),
           "CTX_TEST_GATE_FREE": "3"}
    cmd = [CTX, "run", str(spec_path), "--out", str(out), "--workers", "1"]
    return spec, spec_path, out, gate, env, cmd


def _wait_blocked(proc, gate, db) -> None:
    """Until one evaluation is stored and the next run waits at the gate."""
    deadline = time.monotonic() + 120
    while not ((gate / "blocked").exists() and _evaluations_done(db)):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)


@pytest.mark.timeout(240)
def test_ctx_run_writes_outputs_and_resumes(tmp_path) -> None:
    spec, spec_path, out, gate, env, cmd = _gated_run_args(tmp_path)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, preexec_fn=default_sigint)
    try:
        db = out / "ctx.db"
        _wait_blocked(proc, gate, db)
        proc.send_signal(signal.SIGINT)
        # the interrupt is handled (the study paused in SQL) before the blocked run is let go
        deadline = time.monotonic() + 60
        while _status(db) != "paused":
            assert proc.poll() is None and time.monotonic() < deadline, _status(db)
            time.sleep(0.1)
        (gate / "open").touch()  # the pool's shutdown waits for the blocked run
        output = proc.communicate(timeout=60)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    assert "resume" in output and "Traceback" not in output
    import sqlite3

    with sqlite3.connect(db) as conn:
        status, done_before = conn.execute("select status, evaluations_done from studies"
                                           ).fetchone()
    assert (status, done_before) == ("paused", 1)  # exactly the runs the gate let through
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    said = " ".join((done.stdout + done.stderr).split())
    assert "resuming study" in said and f"({done_before} evaluations stored)" in said
    for name in ("policy.json", "policy.png", "summary.json"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["policy_version"] == 3
    assert summary["progress"]["evaluations"] == 2 + 3 * 2
    # the best of every evaluation, by SQL, under the sense the study was run with
    order = {"minimize": "asc", "maximize": "desc"}[summary["spec"]["sense"]]
    with sqlite3.connect(db) as conn:
        best = conn.execute("select outer, inner, value from evaluations where status='done' "
                            f"order by value {order} limit 1").fetchone()
        values = [v for (v,) in conn.execute("select value from evaluations "
                                             "where status='done'")]
    assert len(set(values)) > 1  # a choice was made
    assert (summary["best"]["outer"], summary["best"]["inner"]) == best[:2]
    assert summary["best"]["value"] == pytest.approx(best[2], abs=0)
    assert (out / "policy.png").read_bytes().startswith(b"\x89PNG")
    # a study stored by an older version, before a field with a default existed, is the same
    # study; a spec that differs is refused with the reason
    with sqlite3.connect(db) as conn:
        stored = json.loads(conn.execute("select spec from studies").fetchone()[0])
        del stored["inner"]["confirm"]
        conn.execute("update studies set spec = ?", (json.dumps(stored),))
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stdout + again.stderr
    spec_path.write_text(yaml.safe_dump({**spec, "seed": 99}))
    other = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert other.returncode == 2 and "with another spec" in " ".join(other.stderr.split())


@pytest.mark.timeout(240)
@pytest.mark.parametrize("target", ["process", "group"])
def test_ctx_run_sigterm_pauses_and_resumes(tmp_path, target) -> None:
    """SIGTERM, as ``docker stop`` sends it (to the process) or ``systemctl stop`` (to every
    process of the unit: here the whole process group, the pool included), mid-study: the
    study is paused in SQL with what was stored, the command exits 143 saying how to resume,
    no pool process is left, and the same command finishes the study."""
    _, _, out, gate, env, cmd = _gated_run_args(tmp_path)
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    try:
        db = out / "ctx.db"
        _wait_blocked(proc, gate, db)
        if target == "group":
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            proc.send_signal(signal.SIGTERM)
        # the gate stays shut: the blocked run is stopped by the pool's close, not let go
        output = proc.communicate(timeout=60)[0].decode()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, output
    said = " ".join(output.split())
    assert "terminated" in said and "run the same command again to resume" in said, said
    assert "Traceback" not in output
    deadline = time.monotonic() + 10  # pool processes watch their parent once a second
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "a pool process outlived ctx run"
        time.sleep(0.2)
    import sqlite3

    with sqlite3.connect(db) as conn:
        status, done_before = conn.execute("select status, evaluations_done from studies"
                                           ).fetchone()
    assert (status, done_before) == ("paused", 1)  # exactly the runs the gate let through
    (gate / "open").touch()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    assert f"({done_before} evaluations stored)" in " ".join((done.stdout + done.stderr).split())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["progress"]["evaluations"] == 2 + 3 * 2


def _status(db) -> str | None:
    import sqlite3

    try:
        with sqlite3.connect(db) as conn:
            row = conn.execute("select status from studies").fetchone()
    except sqlite3.OperationalError:  # locked by the writer for a moment: ask again
        return None
    return row[0] if row else None


def _evaluations_done(db) -> int:
    import sqlite3

    if not db.exists():
        return 0
    try:
        with sqlite3.connect(db) as conn:
            return conn.execute("select count(*) from evaluations where status='done'"
                                ).fetchone()[0]
    except sqlite3.OperationalError:
        return 0


def test_ctx_run_user_errors_exit_2(tmp_path) -> None:
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("name: [unclosed\n")
    r = subprocess.run([CTX, "run", str(bad_yaml)], capture_output=True, text=True, cwd=ROOT,
                       timeout=60)
    assert r.returncode == 2 and "not valid YAML" in r.stderr and "Traceback" not in r.stderr
    invalid = tmp_path / "invalid.yaml"
    invalid.write_text(yaml.safe_dump({**TINY_SPEC, "inner": {"iterations": 0}}))
    r = subprocess.run([CTX, "run", str(invalid), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 2 and "inner.iterations" in r.stderr
    assert "Traceback" not in r.stderr


def test_owner_is_dead_only_within_this_pid_namespace() -> None:
    """The pid of an owner id is trusted only when the id names this process's boot and pid
    namespace: another container with the same hostname (or ``network_mode: host``) is never
    judged dead by a pid lookup; its lease is taken when it expires."""
    import os

    from services.api.orchestrator import make_owner_id, owner_is_dead

    me = make_owner_id()
    host, pid, nonce, ns = me.split(":")
    assert (host, pid) == (socket.gethostname(), str(os.getpid())) and nonce and ns
    gone = subprocess.Popen(["true"])
    gone.wait()  # reaped: its pid no longer exists
    assert owner_is_dead(f"{host}:{gone.pid}:abcd1234:{ns}")
    assert not owner_is_dead(me)  # ourselves
    assert not owner_is_dead(f"{host}:{os.getppid()}:abcd1234:{ns}")  # alive
    assert not owner_is_dead(f"{host}:{gone.pid}:abcd1234:{ns}x")  # another pid namespace
    assert not owner_is_dead(f"{host}:{gone.pid}:abcd1234")  # no namespace: expiry only
    assert not owner_is_dead(None) and not owner_is_dead("garbage")
