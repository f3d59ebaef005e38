"""The orchestrator: owns each study's :class:`ctxcore.StudyDriver` and drives it under a lease.

One :class:`StudyRunner` thread per running study (DESIGN.md §5):

1. takes the study's lease (owner id + epoch + expiry on the database's clock, a compare-and-set
   on the study row; renewed by the supervisor while it runs; another process takes over only
   after expiry, or when the owner is a dead process of this very process namespace);
2. rebuilds the driver from SQL: the told evaluations plus the study's latest checkpoint (one row
   per study, written with each tell; ``StudyDriver.restore``), so nothing is refitted;
3. for each request: opens the evaluation and its batch rows, submits the batches not yet stored
   to the executor, stores each result the moment it arrives (idempotently), aggregates in seed
   order, tells the driver and writes value, checkpoint, solution and policy in one transaction;
4. between evaluations honours pause and cancel (cancel also stops waiting on batches).

Studies share the workers: each keeps at most its share of the executor's live capacity in
flight (:func:`fair_share`: two batches per worker process, split among the studies
dispatching now), so a study that submits thousands of batches does not queue every other
study behind them.

The :class:`Orchestrator` holds the runners and a supervisor thread that renews leases and picks
up active studies nobody drives (after a crash of their process).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from ctxcore.driver import Request, StudyDriver
from ctxcore.errors import CtxError
from ctxcore.executors import (
    Batch,
    BatchOutcome,
    Executor,
    aggregate,
    split_batches,
    summarize_runs,
    value_variance,
)
from ctxcore.objectives.registry import ObjectiveHandle
from ctxcore.outcomes import score
from ctxcore.policy import Policy
from ctxcore.runner import BatchRunner, Job, RunFailed, by_request, request_failure
from ctxcore.spec import StudySpec
from services.api.errors import failure_message
from services.api.models import ACTIVE_STATUSES
from services.api.store import BatchResult, EvaluationOutcome, Store

log = logging.getLogger("ctx.orchestrator")

# Model work of two studies in one process never interleaves: StudyDriver's ask, tell and
# restore hold ctxcore.seeding.TORCH_STATE_LOCK (one GP thread per process, DESIGN.md §6).

PolicyListener = Callable[[str, Policy], None]


def fair_share(capacity: int, studies: int) -> int:
    """Batches in flight per study when ``studies`` studies dispatch onto ``capacity`` worker
    processes: two per process (one running, one waiting in the queue so that no process
    idles between batches), split evenly, at least one. The executor's queue is first come,
    first served: without a share, a study that submits a thousand batches at once makes
    every other study wait behind them."""
    return max(1, math.ceil(2 * capacity / max(1, studies)))


class StudyFailed(Exception):
    """A study cannot go on (e.g. a batch failed on every attempt)."""


def _pid_namespace() -> str | None:
    """This process's pid namespace, unique across machines: ``<boot id>/<pid ns inode>``
    (Linux; ``None`` elsewhere). Two containers with one hostname, or ``network_mode: host``,
    have one boot id but two pid namespaces."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}/{os.stat('/proc/self/ns/pid').st_ino}"
    except OSError:
        return None


def make_owner_id() -> str:
    """``host:pid:nonce[:pid namespace]``: unique per orchestrator; the namespace tells another
    process whether it may check the pid (``owner_is_dead``)."""
    ns = _pid_namespace()
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}" + \
        (f":{ns}" if ns else "")


def owner_is_dead(owner: str | None) -> bool:
    """``True`` only when ``owner`` is an orchestrator of this very pid namespace (same boot id
    and namespace inode in its id) whose process no longer exists. Anything else (another host,
    another container, an id without a namespace, a reused pid) counts as alive: its lease is
    taken when it expires on the database's clock."""
    if not owner:
        return False
    parts = owner.split(":")
    ns = _pid_namespace()
    if len(parts) != 4 or ns is None or parts[3] != ns or not parts[1].isdigit():
        return False
    pid = int(parts[1])
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def restore_driver(store: Store, study_id: str, spec: StudySpec) -> StudyDriver:
    """The study's driver rebuilt from SQL: the told evaluations plus the study's checkpoint
    (written with the last tell; ``StudyDriver.restore``: nothing is refitted); a fresh driver
    before the first evaluation.
    The one rebuild, for the runner that resumes a study and for every reader of its surrogate."""
    obs, checkpoint = store.told_observations(study_id)
    # an asynchronous study's requests in flight are its own (the points depended on the
    # timing): they are put back, the same points, and their stored batches reused
    in_flight = store.running_requests(study_id) if spec.parallel.asynchronous else []
    if not obs and not in_flight:
        return StudyDriver(spec, study_id=study_id)
    return StudyDriver.restore(spec, obs, checkpoint, study_id=study_id, in_flight=in_flight)


def is_transient(exc: BaseException) -> bool:
    """A database error worth retrying: the connection was lost or refused (a restart, a
    network drop, a failover) or SQLite was locked; not a bug or a constraint violation."""
    from sqlalchemy import exc as sa

    if isinstance(exc, sa.DBAPIError) and exc.connection_invalidated:
        return True
    return isinstance(exc, sa.OperationalError | sa.InterfaceError)


class DatabaseAway(Exception):
    """The database stayed unreachable for longer than the runner's patience."""


class _PatientStore:
    """The store as a study's runner sees it: every call that fails with a transient database
    error is retried with backoff (0.5 s doubling to 5 s) for up to ``patience`` seconds, so a
    database restart neither fails the study nor loses a batch result (the runner holds it
    until it is stored). Past ``patience`` (or once the runner is told to stop) the call raises
    :class:`DatabaseAway`; the runner then stops without touching the study, its lease expires
    and the supervisor of whichever orchestrator reaches the database first resumes it."""

    def __init__(self, store: Store, patience: float | None, stop: threading.Event) -> None:
        self._store, self._patience, self._stop = store, patience, stop

    def __getattr__(self, name: str) -> Any:
        fn = getattr(self._store, name)
        if not callable(fn):
            return fn

        def patient(*args: Any, **kwargs: Any) -> Any:
            t0, delay = time.monotonic(), 0.5
            while True:
                try:
                    return fn(*args, **kwargs)
                except Exception as exc:
                    if not is_transient(exc):
                        raise
                    waited = time.monotonic() - t0
                    if self._patience is not None and waited > self._patience:
                        raise DatabaseAway(f"database unreachable for {waited:.0f} s") from exc
                    log.warning("store.%s: database unreachable (%s); retrying in %.1f s", name,
                                type(exc).__name__, delay)
                    if self._stop.wait(delay):
                        raise DatabaseAway("stopped while the database was unreachable") \
                            from exc
                    delay = min(5.0, delay * 2)

        return patient


class StudyRunner(threading.Thread):
    """Drives one study in a background thread (see the module docstring)."""

    def __init__(self, orchestrator: Orchestrator, study_id: str) -> None:
        super().__init__(name=f"ctx-study-{study_id[:8]}", daemon=True)
        self.orch = orchestrator
        self.study_id = study_id
        self.stop_event = threading.Event()
        # nobody else resumes a study when orphan scanning is off (``ctx run``): wait forever
        self.store: Any = _PatientStore(orchestrator.store, orchestrator.db_patience
                                        if orchestrator.scan_orphans else None, self.stop_event)
        self.stop_reason: str | None = None
        #: The lease epoch this runner acquired; every fenced write carries it.
        self.epoch: int | None = None
        self._cancel_checked = 0.0
        self._asynchronous = False  # set from the spec when the study is driven
        self.batch_runner = BatchRunner(orchestrator.executor,
                                        attempts=orchestrator.batch_attempts,
                                        timeout=orchestrator.batch_timeout,
                                        window=orchestrator.fair_window,
                                        should_stop=self._should_stop)

    def _should_stop(self) -> bool:
        """Told to stop, or (checked in the store at most once a second) cancelled, or, for an
        asynchronous study (which has no batch boundary to stop at), paused: its evaluations
        in flight stay open with their stored batches and are taken up again on resume."""
        if self.stop_event.is_set():
            return True
        now = time.monotonic()
        if now - self._cancel_checked > 1.0:
            self._cancel_checked = now
            status = self.store.status_of(self.study_id)
            if status == "queued" and self._asynchronous:  # paused and resumed meanwhile
                self.store.transition(self.study_id, ("queued",), "running")
            return status == "cancelled" or (status == "paused" and self._asynchronous)
        return False

    def interrupt(self, reason: str) -> None:
        """Stop as soon as possible (also while waiting on batches)."""
        self.stop_reason = reason
        self.stop_event.set()

    # -- thread body -----------------------------------------------------------------------
    def run(self) -> None:
        owner = self.orch.owner
        try:
            if not self._take_lease():
                return
            try:
                self._drive()
            except DatabaseAway as exc:  # the study stays as it is; its lease expires
                log.warning("study %s: runner stopped, %s", self.study_id, exc)
            except Exception as exc:  # noqa: BLE001 - any failure ends the study, with its reason
                msg = str(exc) if isinstance(exc, CtxError | StudyFailed) else \
                    failure_message(exc)
                if self.stop_event.is_set():  # e.g. the executor closed under a shutdown
                    log.warning("study %s stopped (%s): %s", self.study_id, self.stop_reason, msg)
                else:
                    log.exception("study %s failed", self.study_id)
                    self.store.transition(self.study_id, ACTIVE_STATUSES, "failed", error=msg)
            finally:
                try:
                    self.orch.store.release_lease(self.study_id, owner, self.epoch or 0)
                except Exception as exc:  # noqa: BLE001 - the database is away: it expires
                    log.warning("study %s: lease not released (%s)", self.study_id, exc)
        finally:
            self.orch._forget(self)
            self.orch._after_runner(self)

    def _take_lease(self) -> bool:
        """Take the lease, waiting up to a lease period for a live holder to let go."""
        ttl = self.orch.lease_ttl
        deadline = time.monotonic() + 1.5 * ttl
        while not self.stop_event.is_set():
            row = self.store.get_study(self.study_id)
            if row is None or row.status not in ACTIVE_STATUSES:
                return False
            dead = row.lease_owner if owner_is_dead(row.lease_owner) else None
            self.epoch = self.store.acquire_lease(self.study_id, self.orch.owner, ttl,
                                                  dead_owner=dead)
            if self.epoch is not None:
                return True
            if time.monotonic() > deadline:
                return False
            self.stop_event.wait(min(1.0, ttl / 4))
        return False

    def _drive(self) -> None:
        row = self.store.get_study(self.study_id)
        assert row is not None
        spec = StudySpec.model_validate(row.spec)
        self._asynchronous = spec.parallel.asynchronous
        driver = self._restore(spec)
        objective = ObjectiveHandle(spec.objective.name, spec.objective.params)
        best = self._best(spec, driver)
        while not self.stop_event.is_set():
            status = self.store.status_of(self.study_id)
            if status == "queued" and self.store.transition(self.study_id, ("queued",),
                                                            "running"):
                status = "running"  # paused and resumed during the last evaluation: go on
            if status != "running":
                return  # paused or cancelled (or failed by another hand)
            if driver.done:
                self.store.transition(self.study_id, ("running",), "completed")
                return
            finished, best = self._evaluate(spec, driver, objective, best)
            if not finished:
                return

    def _restore(self, spec: StudySpec) -> StudyDriver:
        return restore_driver(self.store, self.study_id, spec)

    @staticmethod
    def _best(spec: StudySpec, driver: StudyDriver) -> float | None:
        scores = [score(spec, o.value, o.metrics, len(o.request.seeds)) for o in driver.history]
        return spec.best(scores, key=lambda v: v)

    # -- the evaluations of one batch (one request for sequential specs) -------------------
    def _evaluate(self, spec: StudySpec, driver: StudyDriver, objective: ObjectiveHandle,
                  best: float | None) -> tuple[bool, float | None]:
        """Open every untold request of the driver's batch as the driver chooses it
        (:meth:`StudyDriver.stream`) and dispatch its simulation batches at once, while the
        next request is chosen (one :class:`BatchRunner` run, its window); store and tell each
        evaluation the moment its last batch is stored (the driver refits after the last). A
        batch that fails on every attempt fails its own evaluation only. ``(told, best value
        so far)``; ``told`` is false when interrupted or the lease was lost."""
        states: list[_Open] = []
        base = len(driver.history)
        state = {"best": best, "lost": False}
        told: set[int] = set()

        def complete(i: int, error: str | None = None) -> None:
            if i in told or state["lost"]:
                return
            told.add(i)
            ok, state["best"] = self._tell(spec, driver, states[i], error, state["best"])
            if not ok:  # lease lost or study cancelled: nothing more of this batch is stored
                state["lost"] = True
                self.interrupt("evaluation not stored")

        def failed(key: tuple[int, int], exc: RunFailed) -> None:
            complete(key[0], error=request_failure(key, exc))

        def jobs() -> Iterator[Job[tuple[int, int]] | None]:
            for req in driver.stream():
                if req is None:  # asynchronous, every slot in flight: wait for a result
                    yield None
                    continue
                i = len(states)
                batches = split_batches(req.seeds, spec.objective.batch_size)
                opened = self.store.open_evaluation(
                    self.study_id, base + i, req.outer, req.inner, req.kind, list(req.z),
                    list(req.theta), list(req.seeds), batches, owner=self.orch.owner,
                    epoch=self.epoch)
                if opened is None:  # the lease was lost: stop driving
                    state["lost"] = True
                    self.interrupt("lease lost")
                    return
                eval_id, rows = opened
                results = {b: list(r.results or []) for b, r in rows.items()
                           if r.status == "done"}
                st = _Open(req, eval_id, batches, results,
                           {r.worker for r in rows.values() if r.status == "done" and r.worker})
                states.append(st)
                if len(st.results) == len(st.batches):  # every batch stored before a restart
                    complete(i)
                    continue
                for b, seeds in enumerate(batches):
                    if b not in st.results:
                        yield Job((i, b), Batch.repeat(objective, req.z, req.theta, seeds))

        with self.orch.sharing():
            report = self.batch_runner.run(jobs(), _BatchSink(self, states, complete),
                                           on_failed=failed, group=by_request)
        if report.interrupted or state["lost"]:
            return False, state["best"]
        return True, state["best"]

    def _tell(self, spec: StudySpec, driver: StudyDriver, st: _Open, error: str | None,
              best: float | None) -> tuple[bool, float | None]:
        """Tell the driver one finished evaluation and store it with the checkpoint, its
        solutions and policy in one transaction: ``(stored, best value so far)``."""
        req, batches, results = st.req, st.batches, st.results
        runs = [r for i in range(len(batches)) if i in results for r in results[i]]
        value = None if error is not None else aggregate(runs)
        metrics = summarize_runs(runs) if runs and error is None else None
        told = driver.tell(req, value, value_variance(metrics, len(runs)), metrics)
        best = spec.best([best, score(spec, value, metrics, len(runs))], key=lambda v: v)
        policy = None
        sols = [(s.outer, list(s.theta), list(s.z)) for s in told.solutions]
        if told.policy_version is not None and driver.policy is not None:
            policy = (told.policy_version, driver.policy.artifact)
        outcome = EvaluationOutcome(
            value=value, status="failed" if error is not None else "done", error=error,
            metrics=metrics, workers=sorted(st.workers), checkpoint=told.checkpoint,
            next_position=driver.position, best_value=best,
            solution=sols[-1] if sols else None, policy=policy,
            more_solutions=tuple(sols[:-1]), seq=len(driver.history) - 1)
        if not self.store.finish_evaluation(self.study_id, st.eval_id, outcome,
                                            owner=self.orch.owner, epoch=self.epoch):
            log.warning("study %s: evaluation %d not stored (lease lost or cancelled)",
                        self.study_id, st.eval_id)
            return False, best
        if policy is not None and driver.policy is not None:
            self.orch._published(self.study_id, driver.policy)
        return True, best


class _Open:
    """An opened evaluation of a batch: its request, row id, seed batches, the runs stored so
    far by batch index and the workers that ran them."""

    def __init__(self, req: Request, eval_id: int, batches: list[list[int]],
                 results: dict[int, list[dict[str, float]]], workers: set[str]) -> None:
        self.req, self.eval_id, self.batches = req, eval_id, batches
        self.results, self.workers = results, workers
        self.offsets = np.cumsum([0] + [len(b) for b in batches]).tolist()


class _BatchSink:
    """The batch runner's sink for a batch of evaluations, keys ``(request, batch index)``:
    each batch stored in SQL as it arrives; ``complete(i)`` once request ``i`` has them all."""

    def __init__(self, runner: StudyRunner, states: list[_Open],
                 complete: Callable[[int], None]) -> None:
        self.runner, self.states, self.complete = runner, states, complete

    def dispatched(self, key: tuple[int, int], counted: bool) -> int:
        return self.dispatched_many([(key, counted)])[0]

    def dispatched_many(self, items: list[tuple[tuple[int, int], bool]]) -> list[int]:
        return self.runner.store.mark_dispatched_many(
            [(self.states[i].eval_id, b, counted) for (i, b), counted in items])

    def stored(self, key: tuple[int, int], outcome: BatchOutcome) -> None:
        self.stored_many([(key, outcome)])

    def stored_many(self, items: list[tuple[tuple[int, int], BatchOutcome]]) -> None:
        """Store the batches of one poll in one transaction, then tell each evaluation they
        completed, in their order."""
        r = self.runner
        new: dict[tuple[int, int], BatchOutcome] = {}
        for key, outcome in items:  # a batch that finished twice: its first outcome
            if key[1] not in self.states[key[0]].results:
                new.setdefault(key, outcome)
        if not new:
            return
        r.store.store_batch_results(
            r.study_id, [BatchResult(self.states[i].eval_id, b, o.runs, o.worker, o.seconds,
                                     self.states[i].offsets[b]) for (i, b), o in new.items()],
            owner=r.orch.owner, epoch=r.epoch)
        completed: list[int] = []
        for (i, b), outcome in new.items():
            st = self.states[i]
            r.orch._observe_batch(outcome.seconds)
            st.results[b] = list(outcome.runs)
            st.workers.add(outcome.worker)
            if len(st.results) == len(st.batches):
                completed.append(i)
        for i in completed:
            self.complete(i)

    def attempt_failed(self, key: tuple[int, int], attempt: int, reason: str) -> None:
        self.runner.store.batch_failed(self.states[key[0]].eval_id, key[1], reason)


class Orchestrator:
    """Runs studies of a store on an executor, one lease-holding runner thread per study.

    Thread-safe. ``start()`` launches the supervisor (lease renewal, take-over of orphaned
    studies); ``shutdown()`` stops every runner and releases its lease, leaving the studies
    ``running`` so the next orchestrator resumes them at once.
    """

    def __init__(self, store: Store, executor: Executor, *, lease_ttl: float = 30.0,
                 batch_attempts: int = 3, batch_timeout: float | None = None,
                 owner: str | None = None, scan_orphans: bool = True,
                 passive: bool = False, db_patience: float | None = None) -> None:
        self.store = store
        self.executor = executor
        self.lease_ttl = lease_ttl
        self.batch_attempts = batch_attempts
        #: Seconds a started batch may run before the orchestrator stops waiting on it.
        self.batch_timeout = batch_timeout
        self.owner = owner or make_owner_id()
        #: A passive orchestrator (a serving-only replica) never drives a study.
        self.passive = passive
        self.scan_orphans = scan_orphans and not passive
        #: Seconds a runner retries a transient database error before it stops (default:
        #: twice the lease TTL; the study is resumed by a supervisor once the database is back).
        self.db_patience = 2 * lease_ttl if db_patience is None else db_patience
        self._runners: dict[str, StudyRunner] = {}
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._policy_listeners: list[PolicyListener] = []
        self._batch_listeners: list[Callable[[float], None]] = []
        self._sharing = 0  # runners dispatching batches now (they share the workers)

    # -- sharing the workers ---------------------------------------------------------------
    @contextmanager
    def sharing(self) -> Iterator[None]:
        """A runner dispatches batches inside this block: it counts in :meth:`fair_window`."""
        with self._lock:
            self._sharing += 1
        try:
            yield
        finally:
            with self._lock:
                self._sharing -= 1

    def fair_window(self) -> int:
        """The batches a dispatching study may have in flight: its share of the executor's
        capacity (:func:`fair_share`), read again at every turn of its batch runner."""
        with self._lock:
            studies = self._sharing
        return fair_share(self.executor.capacity(), studies)

    # -- listeners -------------------------------------------------------------------------
    def on_policy(self, fn: PolicyListener) -> None:
        """Call ``fn(study_id, policy)`` whenever a new policy version is published."""
        self._policy_listeners.append(fn)

    def on_batch(self, fn: Callable[[float], None]) -> None:
        """Call ``fn(seconds)`` for every batch result stored."""
        self._batch_listeners.append(fn)

    def _published(self, study_id: str, policy: Policy) -> None:
        for fn in self._policy_listeners:
            fn(study_id, policy)

    def _observe_batch(self, seconds: float) -> None:
        for fn in self._batch_listeners:
            fn(seconds)

    # -- runners ---------------------------------------------------------------------------
    def drive(self, study_id: str) -> StudyRunner | None:
        """Start driving ``study_id`` unless a runner of this process already does."""
        if self._closing.is_set() or self.passive:
            return None
        with self._lock:
            runner = self._runners.get(study_id)
            if runner is not None and runner.is_alive() and not runner.stop_event.is_set():
                return runner
            runner = StudyRunner(self, study_id)
            self._runners[study_id] = runner
            runner.start()
            return runner

    def runner(self, study_id: str) -> StudyRunner | None:
        with self._lock:
            return self._runners.get(study_id)

    def interrupt(self, study_id: str, reason: str) -> None:
        """Make the runner of ``study_id`` (if any here) stop at once."""
        runner = self.runner(study_id)
        if runner is not None:
            runner.interrupt(reason)

    def _forget(self, runner: StudyRunner) -> None:
        with self._lock:
            if self._runners.get(runner.study_id) is runner:
                del self._runners[runner.study_id]

    def _after_runner(self, runner: StudyRunner) -> None:
        """A runner has stopped: if its study was resumed while it was stopping (``drive``
        found it still alive and returned it), drive the study again now rather than at the
        supervisor's next scan (never, with scanning off)."""
        if self._closing.is_set() or runner.stop_event.is_set():
            return
        try:
            if self.store.status_of(runner.study_id) == "queued":
                self.drive(runner.study_id)
        except Exception:  # noqa: BLE001 - the supervisor's scan is the fallback
            log.exception("study %s: could not restart its runner", runner.study_id)

    def resume_all(self) -> list[str]:
        """Drive every active study whose lease is free, ours, expired (on the database's
        clock: the store decides) or held by a dead process."""
        started = []
        for row, free in self.store.active_leases(self.owner):
            if (free or owner_is_dead(row.lease_owner)) and self.drive(row.id) is not None:
                started.append(row.id)
        return started

    # -- supervisor ------------------------------------------------------------------------
    def start(self) -> None:
        """Start the supervisor thread."""
        if self._supervisor is None:
            self._supervisor = threading.Thread(target=self._supervise, name="ctx-supervisor",
                                                daemon=True)
            self._supervisor.start()

    def _supervise(self) -> None:
        period = self.lease_ttl / 3
        while not self._closing.wait(period):
            try:
                with self._lock:
                    ids = {i: r.epoch for i, r in self._runners.items()
                           if r.is_alive() and r.epoch is not None}
                kept = self.store.renew_leases(ids, self.owner, self.lease_ttl)
                for study_id in set(ids) - kept:
                    row = self.store.get_study(study_id)
                    if row is not None and row.lease_owner not in (None, self.owner):
                        self.interrupt(study_id, "lease lost")
                if self.scan_orphans:
                    self.resume_all()
            except Exception:  # noqa: BLE001 - a database hiccup must not kill the supervisor
                log.exception("orchestrator supervisor step failed")

    def shutdown(self, timeout: float = 30.0) -> None:
        """Stop every runner (leases released, studies left resumable) and the supervisor."""
        self._closing.set()
        with self._lock:
            runners = list(self._runners.values())
        for r in runners:
            r.interrupt("shutdown")
        deadline = time.monotonic() + timeout
        for r in runners:
            r.join(max(0.0, deadline - time.monotonic()))
        if self._supervisor is not None:
            self._supervisor.join(max(0.0, deadline - time.monotonic()))
