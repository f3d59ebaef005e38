"""The store's concurrency contract, on a SQLite file and on PostgreSQL, raced by threads and by
processes (each racer has its own engine and connections, as separate orchestrators do):

* ``acquire_lease``: exactly one winner per epoch; a loser's fenced writes are refused, and so
  are those of a runner holding an older epoch of the same owner;
* ``open_evaluation``: one evaluation row (and one set of batch rows) whoever opens it;
* ``finish_evaluation``: told once, counters incremented once, the study's one checkpoint;
* ``store_batch_result`` and ``store_batch_results`` (a poll's batches in one
  transaction): stored once, one run row per (evaluation, run index).
"""

from __future__ import annotations

import multiprocessing as mp
import queue
import threading
from collections.abc import Sequence
from typing import Any

import pytest
from service_fixtures import TINY_SPEC, db_url, pg_url, store_fixture  # noqa: F401
from sqlalchemy import func, select

from services.api.db import Database
from services.api.models import BatchRow, CheckpointRow, EvaluationRow, RunRow
from services.api.store import BatchResult, EvaluationConflict, EvaluationOutcome, Store

RACERS = 6
SEEDS = [11, 12, 13, 14]
BATCHES = [[11, 12], [13, 14]]


def _plain(res: Any) -> Any:
    """A picklable, comparable form of a store method's result."""
    if isinstance(res, tuple) and len(res) == 2 and isinstance(res[1], dict):  # open_evaluation
        return res[0], tuple(sorted(res[1]))
    return res


def _racer(url: str, method: str, args: tuple[Any, ...], kwargs: dict[str, Any],
           barrier: Any, out: Any) -> None:
    db = Database(url)
    try:
        store = Store(db)
        store.ping()  # connected before the start line
        barrier.wait(timeout=60)
        try:
            out.put((args, kwargs, _plain(getattr(store, method)(*args, **kwargs))))
        except Exception as exc:  # noqa: BLE001 - reported to the test, which fails on it
            out.put((args, kwargs, f"error: {type(exc).__name__}: {exc}"))
    finally:
        db.dispose()


def race(kind: str, url: str, method: str | Sequence[str],
         calls: Sequence[tuple[tuple[Any, ...], dict[str, Any]]]) -> list[Any]:
    """Run ``Store.<method>(*args, **kwargs)`` for every call at once (``method``: one name,
    or one per call), in threads or in processes, released together by a barrier; their
    results (no racer may raise)."""
    methods = [method] * len(calls) if isinstance(method, str) else list(method)
    if kind == "threads":
        barrier: Any = threading.Barrier(len(calls))
        out: Any = queue.Queue()
        workers: list[Any] = [threading.Thread(target=_racer, args=(url, m, a, k, barrier, out))
                              for m, (a, k) in zip(methods, calls, strict=True)]
    else:
        ctx = mp.get_context("fork")
        barrier, out = ctx.Barrier(len(calls)), ctx.Queue()
        workers = [ctx.Process(target=_racer, args=(url, m, a, k, barrier, out))
                   for m, (a, k) in zip(methods, calls, strict=True)]
    for w in workers:
        w.start()
    got = [out.get(timeout=120) for _ in calls]
    for w in workers:
        w.join(60)
    errors = [r for *_, r in got if isinstance(r, str) and r.startswith("error")]
    assert errors == []
    return got


def same(n: int, *args: Any, **kwargs: Any) -> list[tuple[tuple[Any, ...], dict[str, Any]]]:
    return [(args, kwargs)] * n


def _outcome(value: float) -> EvaluationOutcome:
    return EvaluationOutcome(value=value, status="done", error=None, metrics=None, workers=[],
                             checkpoint={"value": value}, next_position=(0, 1),
                             best_value=value)


def _leased_evaluation(store: Store) -> tuple[str, int, int]:
    """A study leased to ``"o"`` with one open evaluation: ``(study, epoch, evaluation)``."""
    sid = store.create_study("s", TINY_SPEC).id
    epoch = store.acquire_lease(sid, "o", 30)
    opened = store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], SEEDS, BATCHES)
    assert epoch is not None and opened is not None
    return sid, epoch, opened[0]


def _count(store: Store, what: Any, *where: Any) -> int:
    with store.db.session() as s:
        return int(s.scalar(select(func.count()).select_from(what).where(*where)) or 0)


KINDS = ["threads", "processes"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_one_lease_winner_per_epoch_and_losers_are_fenced(store: Store, kind: str) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    got = race(kind, store.db.url, "acquire_lease",
               [((sid, f"owner-{i}", 30.0), {}) for i in range(RACERS)])
    winners = [(args[1], epoch) for args, _, epoch in got if epoch is not None]
    assert len(winners) == 1 and winners[0][1] == 1
    owner, epoch = winners[0]
    assert store.get_study(sid).lease_owner == owner
    # every loser's fenced writes are refused, whatever epoch it claims
    losers = [args[1] for args, _, e in got if e is None]
    ev = store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], SEEDS, BATCHES,
                               owner=owner, epoch=epoch)
    assert ev is not None
    eid = ev[0]
    for loser in losers:
        fence = {"owner": loser, "epoch": epoch}
        assert store.open_evaluation(sid, 1, 0, 1, "sobol", [0.3], [0.2], SEEDS, BATCHES,
                                     **fence) is None
        assert not store.store_batch_result(sid, eid, 0, [{"value": 1.0}] * 2, "w", 0.1, 0,
                                            **fence)
        assert not store.finish_evaluation(sid, eid, _outcome(1.0), **fence)
        assert store.renew_leases({sid: epoch}, loser, 30) == set()
        assert not store.release_lease(sid, loser, epoch)
    assert _count(store, RunRow) == 0 and store.get_study(sid).evaluations_done == 0
    # the same owner acquiring again (a new runner of the same process) fences the old one out
    assert store.acquire_lease(sid, owner, 30) == epoch + 1
    old = {"owner": owner, "epoch": epoch}
    assert not store.store_batch_result(sid, eid, 0, [{"value": 1.0}] * 2, "w", 0.1, 0, **old)
    assert not store.finish_evaluation(sid, eid, _outcome(1.0), **old)
    assert store.renew_leases({sid: epoch}, owner, 30) == set()
    assert not store.release_lease(sid, owner, epoch)
    new = {"owner": owner, "epoch": epoch + 1}
    assert store.store_batch_result(sid, eid, 0, [{"value": 1.0}] * 2, "w", 0.1, 0, **new)
    assert store.finish_evaluation(sid, eid, _outcome(1.0), **new)
    assert store.release_lease(sid, owner, epoch + 1)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_acquire_races_again_after_expiry(store: Store, kind: str) -> None:
    """Once the lease expired (on the database's clock), racers fight again: one wins epoch 2."""
    sid = store.create_study("s", TINY_SPEC).id
    assert store.acquire_lease(sid, "first", 0.2) == 1
    import time

    time.sleep(0.4)
    got = race(kind, store.db.url, "acquire_lease",
               [((sid, f"owner-{i}", 30.0), {}) for i in range(RACERS)])
    assert sorted(e for *_, e in got if e is not None) == [2]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_open_evaluation_makes_one_row(store: Store, kind: str) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    epoch = store.acquire_lease(sid, "o", 30)
    got = race(kind, store.db.url, "open_evaluation",
               same(RACERS, sid, 0, 0, 0, "sobol", [0.1], [0.2], SEEDS, BATCHES,
                    owner="o", epoch=epoch))
    assert {r for *_, r in got} == {(got[0][2][0], (0, 1))}
    assert _count(store, EvaluationRow, EvaluationRow.study_id == sid) == 1
    assert _count(store, BatchRow) == 2


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_finish_evaluation_tells_once(store: Store, kind: str) -> None:
    sid, epoch, eid = _leased_evaluation(store)
    got = race(kind, store.db.url, "finish_evaluation",
               [((sid, eid, _outcome(float(i))), {"owner": "o", "epoch": epoch})
                for i in range(RACERS)])
    told = [args[2].value for args, _, ok in got if ok]
    assert len(told) == 1
    study = store.get_study(sid)
    assert study.evaluations_done == 1 and study.best_value == told[0]
    assert [e.value for e in store.told_evaluations(sid)] == told
    with store.db.session() as s:
        cps = s.scalars(select(CheckpointRow)).all()
    assert [(c.study_id, c.evaluation_id, c.checkpoint) for c in cps] == \
        [(sid, eid, {"value": told[0]})]
    obs, checkpoint = store.told_observations(sid)
    assert [o.value for o in obs] == told and checkpoint == {"value": told[0]}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_store_batch_result_stores_each_run_once(store: Store, kind: str) -> None:
    sid, epoch, eid = _leased_evaluation(store)
    calls = [((sid, eid, i % 2, [{"value": float(i)}, {"value": float(i)}], f"w{i}", 0.1,
               2 * (i % 2)), {"owner": "o", "epoch": epoch}) for i in range(RACERS)]
    got = race(kind, store.db.url, "store_batch_result", calls)
    assert sorted(args[2] for args, _, ok in got if ok) == [0, 1]  # once per batch
    runs = store.runs(eid)
    assert [(r.run_index, r.seed) for r in runs] == list(enumerate(SEEDS))
    assert store.get_study(sid).simulations_done == 4


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", KINDS)
def test_store_batch_results_in_one_call_race_single_stores_and_each_batch_is_stored_once(
        store: Store, kind: str) -> None:
    """A runner's poll stores its finished batches in one transaction
    (``store_batch_results``), raced by other racers storing the same batches together and
    one by one (``store_batch_result``), all released at once: each batch is stored once, by
    exactly one call."""
    sid, epoch, eid = _leased_evaluation(store)
    fence = {"owner": "o", "epoch": epoch}

    def result(b: int, i: int) -> BatchResult:
        return BatchResult(eid, b, [{"value": float(i)}, {"value": float(i)}], f"w{i}", 0.1,
                           2 * b)
    calls = [((sid, [result(0, i), result(1, i)]), fence) if i % 2 == 0 else
             ((sid, eid, i % 4 // 2, result(0, i).results, f"w{i}", 0.1, 2 * (i % 4 // 2)),
              fence) for i in range(RACERS)]
    methods = ["store_batch_results" if i % 2 == 0 else "store_batch_result"
               for i in range(RACERS)]
    got = race(kind, store.db.url, methods, calls)
    stored = [b for args, _, ok in got if len(args) == 2
              for b, hit in zip((0, 1), ok, strict=True) if hit]
    stored += [args[2] for args, _, ok in got if len(args) > 2 and ok]
    assert sorted(stored) == [0, 1]  # once per batch, over every call
    assert [(r.run_index, r.seed) for r in store.runs(eid)] == list(enumerate(SEEDS))
    assert store.get_study(sid).simulations_done == 4


def test_store_batch_results_skips_stored_and_repeated_batches_and_is_fenced(
        store: Store) -> None:
    sid, epoch, eid = _leased_evaluation(store)
    runs = [{"value": 1.0}, {"value": 2.0}]
    first, again = BatchResult(eid, 1, runs, "w1", 0.2, 2), BatchResult(eid, 1, runs, "w2", 0.3, 2)
    assert not any(store.store_batch_results(sid, [first], owner="x", epoch=epoch))
    assert store.runs(eid) == [] and store.get_study(sid).simulations_done == 0
    assert store.store_batch_results(sid, [first, again], owner="o", epoch=epoch) == [True, False]
    assert store.store_batch_results(sid, [BatchResult(eid, 0, runs, "w3", 0.1, 0), again],
                                     owner="o", epoch=epoch) == [True, False]
    assert [(r.run_index, r.seed, r.value) for r in store.runs(eid)] == \
        [(0, 11, 1.0), (1, 12, 2.0), (2, 13, 1.0), (3, 14, 2.0)]
    assert store.get_study(sid).simulations_done == 4
    assert store.store_batch_results(sid, [], owner="o", epoch=epoch) == []


def test_mark_dispatched_many_counts_each_batch_in_one_call(store: Store) -> None:
    sid, epoch, eid = _leased_evaluation(store)
    assert store.mark_dispatched_many([(eid, 0, True), (eid, 1, True)]) == [1, 1]
    # a lost batch resubmitted (not counted) beside a counted retry of the other
    assert store.mark_dispatched_many([(eid, 0, False), (eid, 1, True)]) == [1, 2]
    assert store.store_batch_result(sid, eid, 0, [{"value": 1.0}] * 2, "w", 0.1, 0,
                                    owner="o", epoch=epoch)
    # a stored batch keeps its status and count; the other goes on counting
    assert store.mark_dispatched_many([(eid, 0, True), (eid, 1, True)]) == [1, 3]
    assert store.mark_dispatched(eid, 1) == 4
    rows = {b.batch_index: b for b in store.batches(eid)}
    assert (rows[0].status, rows[0].attempts) == ("done", 1)
    assert (rows[1].status, rows[1].attempts) == ("dispatched", 4)
    assert store.mark_dispatched_many([]) == []


def test_a_told_evaluation_is_never_replaced(store: Store) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    eid, _ = store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], SEEDS, BATCHES)
    assert store.finish_evaluation(sid, eid, _outcome(1.0))
    for z in ([0.1], [0.9]):  # the same request, or another one at the same position
        with pytest.raises(EvaluationConflict, match="already told"):
            store.open_evaluation(sid, 0, 0, 0, "sobol", z, [0.2], SEEDS, BATCHES)
    assert [e.id for e in store.told_evaluations(sid)] == [eid]
    # a stale running row of another request is replaced
    store.open_evaluation(sid, 1, 0, 1, "sobol", [0.3], [0.2], SEEDS, BATCHES)
    store.open_evaluation(sid, 1, 0, 1, "sobol", [0.4], [0.2], SEEDS, BATCHES)
    assert [e.z for e in store.all_evaluations(sid)] == [[0.1], [0.4]]


def test_a_fenced_write_needs_the_epoch(store: Store) -> None:
    sid = store.create_study("s", TINY_SPEC).id
    with pytest.raises(ValueError, match="epoch"):
        store.open_evaluation(sid, 0, 0, 0, "sobol", [0.1], [0.2], SEEDS, BATCHES, owner="o")



def test_running_requests_are_the_open_evaluations_in_the_order_opened(store: Store) -> None:
    """What an asynchronous study had in flight: every running evaluation's request, in the
    order opened (its seq), told and other studies' ones left out."""
    from ctxcore.driver import Request

    sid = store.create_study("s", TINY_SPEC).id
    other = store.create_study("o", TINY_SPEC).id
    ids = [store.open_evaluation(sid, seq, 1, k, kind, [0.1 * k], [0.2], SEEDS, BATCHES)[0]
           for seq, k, kind in ((0, 2, "sobol"), (1, 0, "ucb"), (2, 1, "ucb"))]
    store.open_evaluation(other, 0, 0, 0, "sobol", [0.5], [0.2], SEEDS, BATCHES)
    assert store.finish_evaluation(sid, ids[1], _outcome(1.0))
    assert store.running_requests(sid) == [
        Request(1, 2, (0.2,), (0.2,), tuple(SEEDS), "sobol"),
        Request(1, 1, (0.2,), (0.1,), tuple(SEEDS), "ucb")]
