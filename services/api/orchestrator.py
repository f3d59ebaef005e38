"""The orchestrator: owns each study's :class:`ctxcore.StudyDriver` and drives it under a lease.

One :class:`StudyRunner` thread per running study (DESIGN.md §5):

1. takes the study's lease (owner id + expiry, a compare-and-set on the study row; renewed by the
   supervisor while it runs; another process takes over only after expiry or when the owner is
   a dead process of this host);
2. rebuilds the driver from SQL: the told evaluations plus the checkpoint stored with the last one
   (``StudyDriver.restore``), so nothing is refitted;
3. for each request: opens the evaluation and its batch rows, submits the batches not yet stored
   to the executor, stores each result the moment it arrives (idempotently), aggregates in seed
   order, tells the driver and writes value, checkpoint, solution and policy in one transaction;
4. between evaluations honours pause and cancel (cancel also stops waiting on batches).

The :class:`Orchestrator` holds the runners and a supervisor thread that renews leases and picks
up active studies nobody drives (after a crash of their process).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable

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
from ctxcore.policy import Policy
from ctxcore.runner import BatchRunner, Job, RunFailed
from ctxcore.spec import StudySpec
from services.api.errors import failure_message
from services.api.models import ACTIVE_STATUSES
from services.api.store import EvaluationOutcome, Store

log = logging.getLogger("ctx.orchestrator")

#: BoTorch fits draw from torch's global generator (seeded per step by ctxcore); steps of two
#: studies in one process must not interleave or their draws would mix (DESIGN.md §6).
_MODEL_LOCK = threading.Lock()

PolicyListener = Callable[[str, Policy], None]


class StudyFailed(Exception):
    """A study cannot go on (e.g. a batch failed on every attempt)."""


def make_owner_id() -> str:
    """``host:pid:nonce``: unique per orchestrator, and tells whether a local owner is alive."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def owner_is_dead(owner: str | None) -> bool:
    """``True`` when ``owner`` is an orchestrator of this host whose process no longer exists."""
    if not owner:
        return False
    host, _, rest = owner.partition(":")
    pid_text = rest.partition(":")[0]
    if host != socket.gethostname() or not pid_text.isdigit():
        return False
    pid = int(pid_text)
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
    """The study's driver rebuilt from SQL: the told evaluations plus the checkpoint stored with
    the last one (``StudyDriver.restore``: nothing is refitted); a fresh driver before the first.
    The one rebuild, for the runner that resumes a study and for every reader of its surrogate."""
    obs, checkpoint = store.told_observations(study_id)
    if not obs:
        return StudyDriver(spec, study_id=study_id)
    with _MODEL_LOCK:
        return StudyDriver.restore(spec, obs, checkpoint, study_id=study_id)


class StudyRunner(threading.Thread):
    """Drives one study in a background thread (see the module docstring)."""

    def __init__(self, orchestrator: Orchestrator, study_id: str) -> None:
        super().__init__(name=f"ctx-study-{study_id[:8]}", daemon=True)
        self.orch = orchestrator
        self.store = orchestrator.store
        self.study_id = study_id
        self.stop_event = threading.Event()
        self.stop_reason: str | None = None
        self._cancel_checked = 0.0
        self.batch_runner = BatchRunner(orchestrator.executor,
                                        attempts=orchestrator.batch_attempts,
                                        timeout=orchestrator.batch_timeout,
                                        should_stop=self._should_stop)

    def _should_stop(self) -> bool:
        """Told to stop, or (checked in the store at most once a second) cancelled."""
        if self.stop_event.is_set():
            return True
        now = time.monotonic()
        if now - self._cancel_checked > 1.0:
            self._cancel_checked = now
            return self.store.status_of(self.study_id) == "cancelled"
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
            except Exception as exc:  # noqa: BLE001 - any failure ends the study, with its reason
                msg = str(exc) if isinstance(exc, CtxError | StudyFailed) else \
                    failure_message(exc)
                if self.stop_event.is_set():  # e.g. the executor closed under a shutdown
                    log.warning("study %s stopped (%s): %s", self.study_id, self.stop_reason, msg)
                else:
                    log.exception("study %s failed", self.study_id)
                    self.store.transition(self.study_id, ACTIVE_STATUSES, "failed", error=msg)
            finally:
                self.store.release_lease(self.study_id, owner)
        finally:
            self.orch._forget(self)

    def _take_lease(self) -> bool:
        """Take the lease, waiting up to a lease period for a live holder to let go."""
        ttl = self.orch.lease_ttl
        deadline = time.monotonic() + 1.5 * ttl
        while not self.stop_event.is_set():
            row = self.store.get_study(self.study_id)
            if row is None or row.status not in ACTIVE_STATUSES:
                return False
            dead = row.lease_owner if owner_is_dead(row.lease_owner) else None
            if self.store.acquire_lease(self.study_id, self.orch.owner, ttl, dead_owner=dead):
                return True
            if time.monotonic() > deadline:
                return False
            self.stop_event.wait(min(1.0, ttl / 4))
        return False

    def _drive(self) -> None:
        row = self.store.get_study(self.study_id)
        assert row is not None
        spec = StudySpec.model_validate(row.spec)
        driver = self._restore(spec)
        objective = ObjectiveHandle(spec.objective.name, spec.objective.params)
        best = self._best(spec, driver)
        while not self.stop_event.is_set():
            status = self.store.status_of(self.study_id)
            if status != "running":
                return  # paused or cancelled (or failed by another hand)
            with _MODEL_LOCK:
                req = driver.ask()
            if req is None:
                self.store.transition(self.study_id, ("running",), "completed")
                return
            finished, best = self._evaluate(spec, driver, objective, req, best)
            if not finished:
                return

    def _restore(self, spec: StudySpec) -> StudyDriver:
        return restore_driver(self.store, self.study_id, spec)

    @staticmethod
    def _best(spec: StudySpec, driver: StudyDriver) -> float | None:
        best = spec.best(driver.history)
        return None if best is None else best.value

    # -- one evaluation --------------------------------------------------------------------
    def _evaluate(self, spec: StudySpec, driver: StudyDriver, objective: ObjectiveHandle,
                  req: Request, best: float | None) -> tuple[bool, float | None]:
        """Run, store and tell one request: ``(told, best value so far)``; ``told`` is false
        when the runner was interrupted before the evaluation finished."""
        batches = split_batches(req.seeds, spec.objective.batch_size)
        eval_id, rows = self.store.open_evaluation(
            self.study_id, len(driver.history), req.outer, req.inner, req.kind, list(req.z),
            list(req.theta), list(req.seeds), batches)
        results: dict[int, list[dict[str, float]]] = {
            i: list(r.results or []) for i, r in rows.items() if r.status == "done"}
        workers = {r.worker for r in rows.values() if r.status == "done" and r.worker}
        offsets = np.cumsum([0] + [len(b) for b in batches]).tolist()
        jobs = [Job(i, Batch.repeat(objective, req.z, req.theta, b))
                for i, b in enumerate(batches) if i not in results]
        error = None
        try:
            report = self.batch_runner.run(jobs, _StoreSink(self, eval_id, offsets, results,
                                                            workers))
        except RunFailed as exc:
            error = str(exc)
        else:
            if report.interrupted:
                return False, best
        runs = [r for i in range(len(batches)) if i in results for r in results[i]]
        value = None if error is not None else aggregate(runs)
        metrics = summarize_runs(runs) if runs and error is None else None
        with _MODEL_LOCK:
            told = driver.tell(req, value, value_variance(metrics, len(runs)), metrics)
        best = spec.best([best, value], key=lambda v: v)
        solution = policy = None
        if told.solution is not None:
            solution = (told.solution.outer, list(told.solution.theta), list(told.solution.z))
        if told.policy_version is not None and driver.policy is not None:
            policy = (told.policy_version, driver.policy.artifact)
        outcome = EvaluationOutcome(
            value=value, status="failed" if error is not None else "done", error=error,
            metrics=metrics,
            workers=sorted(workers), checkpoint=told.checkpoint,
            next_position=driver.position, best_value=best, solution=solution, policy=policy)
        if not self.store.finish_evaluation(self.study_id, eval_id, outcome,
                                            owner=self.orch.owner):
            # the lease was lost (another orchestrator drives the study) or the evaluation was
            # cancelled: nothing was written; stop driving
            log.warning("study %s: evaluation %d not stored (lease lost or cancelled)",
                        self.study_id, eval_id)
            return False, best
        if policy is not None and driver.policy is not None:
            self.orch._published(self.study_id, driver.policy)
        return True, best


class _StoreSink:
    """The batch runner's sink for one evaluation: the SQL store (attempts persist there, so a
    restarted orchestrator continues a batch's count) plus what the runner thread tells."""

    def __init__(self, runner: StudyRunner, eval_id: int, offsets: list[int],
                 results: dict[int, list[dict[str, float]]], workers: set[str]) -> None:
        self.runner, self.eval_id, self.offsets = runner, eval_id, offsets
        self.results, self.workers = results, workers

    def dispatched(self, key: int, counted: bool) -> int:
        return self.runner.store.mark_dispatched(self.eval_id, key, counted=counted)

    def stored(self, key: int, outcome: BatchOutcome) -> None:
        r = self.runner
        r.store.store_batch_result(r.study_id, self.eval_id, key, outcome.runs, outcome.worker,
                                   outcome.seconds, self.offsets[key])
        r.orch._observe_batch(outcome.seconds)
        self.results[key] = list(outcome.runs)
        self.workers.add(outcome.worker)

    def attempt_failed(self, key: int, attempt: int, reason: str) -> None:
        self.runner.store.batch_failed(self.eval_id, key, reason)


class Orchestrator:
    """Runs studies of a store on an executor, one lease-holding runner thread per study.

    Thread-safe. ``start()`` launches the supervisor (lease renewal, take-over of orphaned
    studies); ``shutdown()`` stops every runner and releases its lease, leaving the studies
    ``running`` so the next orchestrator resumes them at once.
    """

    def __init__(self, store: Store, executor: Executor, *, lease_ttl: float = 30.0,
                 batch_attempts: int = 3, batch_timeout: float | None = None,
                 owner: str | None = None, scan_orphans: bool = True,
                 passive: bool = False) -> None:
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
        self._runners: dict[str, StudyRunner] = {}
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._supervisor: threading.Thread | None = None
        self._policy_listeners: list[PolicyListener] = []
        self._batch_listeners: list[Callable[[float], None]] = []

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

    def resume_all(self) -> list[str]:
        """Drive every active study whose lease is free, expired, or held by a dead process."""
        started = []
        now = time.time()
        for row in self.store.active_studies():
            free = row.lease_owner is None or row.lease_owner == self.owner or \
                (row.lease_expires or 0) < now or owner_is_dead(row.lease_owner)
            if free and self.drive(row.id) is not None:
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
                    ids = [i for i, r in self._runners.items() if r.is_alive()]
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
