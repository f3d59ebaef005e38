"""The batch runner: the one loop that submits batches, retries them and hands results over.

Every caller goes through :class:`BatchRunner`: :func:`ctxcore.run_study` (an in-memory sink),
the service's orchestrator (the SQL store) and ``ctx evaluate`` (its ``runs.jsonl``). A caller
gives a list (or a lazy iterable: a driver choosing requests as they are drawn) of :class:`Job`
(a key of its own and a :class:`~ctxcore.executors.Batch`) and a :class:`ResultSink`; the runner
submits them to an :class:`~ctxcore.executors.Executor`, at most ``window`` at a time, and gives
each outcome to the sink the moment it arrives.

**The failure rule** (the only one; docs/reliability.md). An *attempt* of a batch fails when

* the objective raised or returned NaN/inf (:class:`~ctxcore.errors.ObjectiveError`),
* the batch ran longer than ``timeout`` seconds since it started,
* its worker died (:class:`~ctxcore.errors.WorkerLost`) or the executor failed it otherwise.

A failed attempt is reported to the sink and the batch is resubmitted, up to ``attempts``
attempts in all; the batch that uses them up ends the run with :class:`RunFailed` naming the
last reason (the batches still in flight are cancelled; what was stored stays stored). A batch
lost through no fault of its own (:class:`~ctxcore.errors.BatchLost`: the broker went away) is
resubmitted without counting an attempt, and while the executor cannot take work
(:class:`~ctxcore.errors.ExecutorUnavailable`) the runner waits for it with backoff (0.5 s
doubling to 5 s). ``should_stop()`` is checked every ``poll`` seconds; once it is true the run
returns ``interrupted`` at once, leaving the batches in flight to the executor.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from concurrent import futures
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

from ctxcore.errors import BatchLost, CtxError, ExecutorUnavailable, ObjectiveError
from ctxcore.executors import Batch, BatchOutcome, Executor

log = logging.getLogger("ctx.runner")

K = TypeVar("K", bound=Hashable)
K_contra = TypeVar("K_contra", bound=Hashable, contravariant=True)


@dataclass(frozen=True)
class Job(Generic[K]):
    """A batch and the caller's key for it (a batch index, ``(controller, first index)``)."""

    key: K
    batch: Batch


class ResultSink(Protocol[K_contra]):
    """Where the runner puts what happens to each job; every method is called from the thread
    that called :meth:`BatchRunner.run`."""

    def dispatched(self, key: K_contra, counted: bool) -> int:
        """A job is being submitted; return its attempt number (1 for the first). ``counted``
        is false for a resubmission that does not count (a batch lost by the broker). A sink
        that persists attempts (the SQL store) continues the count of an earlier process."""

    def dispatched_many(self, items: list[tuple[K_contra, bool]]) -> list[int]:
        """:meth:`dispatched` for several jobs submitted in one turn, in one call (a store
        may record them in one transaction); their attempt numbers, in order."""

    def stored(self, key: K_contra, outcome: BatchOutcome) -> None:
        """The job finished: keep its outcome (idempotently: a job may finish twice)."""

    def stored_many(self, items: list[tuple[K_contra, BatchOutcome]]) -> None:
        """Every job one poll found finished, in one call: :meth:`stored` for each, in their
        order (a store may write them in one transaction)."""

    def attempt_failed(self, key: K_contra, attempt: int, reason: str) -> None:
        """An attempt of the job failed for ``reason`` (it may be resubmitted)."""


class CountingSink(Generic[K]):
    """The attempt count of a sink that does not persist it (it starts at 1 in each process)."""

    def __init__(self) -> None:
        self.attempts: dict[K, int] = {}

    def dispatched(self, key: K, counted: bool) -> int:
        n = self.attempts.get(key, 0) + (1 if counted else 0)
        self.attempts[key] = max(1, n)
        return self.attempts[key]

    def dispatched_many(self, items: list[tuple[K, bool]]) -> list[int]:
        return [self.dispatched(key, counted) for key, counted in items]

    def stored(self, key: K, outcome: BatchOutcome) -> None:
        raise NotImplementedError

    def stored_many(self, items: list[tuple[K, BatchOutcome]]) -> None:
        for key, outcome in items:
            self.stored(key, outcome)


class MemorySink(CountingSink[K]):
    """A :class:`ResultSink` that keeps outcomes in a dict and counts attempts itself."""

    def __init__(self) -> None:
        super().__init__()
        self.outcomes: dict[K, BatchOutcome] = {}
        self.failures: list[tuple[K, int, str]] = []

    def stored(self, key: K, outcome: BatchOutcome) -> None:
        self.outcomes.setdefault(key, outcome)

    def attempt_failed(self, key: K, attempt: int, reason: str) -> None:
        self.failures.append((key, attempt, reason))


class RunFailed(CtxError):
    """A batch failed on every attempt; ``key`` and ``reason`` (of the last attempt) say which
    and why."""

    def __init__(self, key: Hashable, attempts: int, reason: str) -> None:
        super().__init__(f"batch {key} failed {attempts} times; last: {reason}")
        self.key = key
        self.attempts = attempts
        self.reason = reason


def by_request(key: tuple[int, int]) -> int:
    """The failure group of a job keyed ``(request, batch)``: a batch that fails on every
    attempt fails its own request only (``BatchRunner.run(..., group=by_request)``)."""
    return key[0]


def request_failure(key: tuple[int, int], exc: RunFailed) -> str:
    """The reason stored for that request: the failure named by the batch's index within it."""
    return str(RunFailed(key[1], exc.attempts, exc.reason))


@dataclass
class RunReport:
    """What :meth:`BatchRunner.run` did: jobs stored by this call, and whether it was stopped."""

    stored: int = 0
    interrupted: bool = False


@dataclass
class _InFlight(Generic[K]):
    job: Job[K]
    attempt: int
    submitted: float
    started: float | None = None


#: Batches in flight up to which the runner polls them after every draw of a lazy source.
DRAW_POLL_FLIGHT = 256


class _Stopped(Exception):
    """``should_stop()`` became true while waiting for the executor."""


@dataclass
class BatchRunner:
    """Runs jobs on ``executor`` under the module's failure rule.

    Args:
        executor: where batches run.
        attempts: attempts per batch before the run fails (≥ 1).
        timeout: seconds a started batch may run before its attempt counts as failed
            (``None``: no limit).
        window: most batches in flight at once (``None``: all of them), or a function giving
            it, read at every turn (a share of the workers that changes as studies start and
            end, and as workers come and go; at least 1).
        should_stop: polled every ``poll`` seconds; true interrupts the run.
    """

    executor: Executor
    attempts: int = 3
    timeout: float | None = None
    window: int | Callable[[], int] | None = None
    should_stop: Callable[[], bool] | None = None
    poll: float = 0.2

    def run(self, jobs: Iterable[Job[K] | None], sink: ResultSink[K],
            on_failed: Callable[[K, RunFailed], None] | None = None,
            group: Callable[[K], Hashable] = lambda key: key) -> RunReport:
        """Run every job; returns when all are stored (or failed, with ``on_failed``) or the
        run was interrupted.

        ``jobs`` may be lazy (a generator whose ``next()`` chooses the next request): it is
        drawn one job per turn of the loop, between polls of the batches in flight, and
        ahead of the window, so that the draws overlap the runs and every result is stored
        as it arrives. A lazy source may yield ``None``: it has nothing to give until a
        result arrives (an asynchronous study with every slot in flight); the runner then
        waits for the next batch to finish (up to ``poll`` seconds) before drawing again.
        With more than ``DRAW_POLL_FLIGHT`` batches in flight the polls between draws are at
        most one per ``poll`` seconds (each poll looks at every batch in flight).

        Raises :class:`RunFailed` when a batch used up its attempts, unless ``on_failed`` is
        given: then ``on_failed(key, error)`` is called, the queued and in-flight jobs of the
        same ``group(key)`` are dropped (in-flight ones cancelled, never counted as attempts),
        so are the later ones of that group drawn from ``jobs``, and the run goes on with the
        other groups.
        """
        if self.attempts < 1:
            raise ValueError("attempts must be at least 1")
        source = iter(jobs)
        drawing = True  # until ``jobs`` is exhausted
        waiting = False  # the source's last draw had nothing: it waits on a result
        queue: deque[Job[K]] = deque()
        flight: dict[futures.Future[BatchOutcome], _InFlight[K]] = {}
        report = RunReport()
        dropped: set[Hashable] = set()  # groups failed by one of their batches (on_failed)
        polled = -math.inf  # when the batches in flight were last polled
        try:
            while queue or flight or drawing:
                if drawing:
                    job = next(source, _END)
                    waiting = job is None
                    if job is _END:
                        drawing = False
                    elif job is not None and group(job.key) not in dropped:
                        queue.append(job)
                window = self._window()
                if queue and len(flight) < window:  # every job the window lets in at once
                    self._submit_all([queue.popleft() for _ in
                                      range(min(len(queue), window - len(flight)))],
                                     sink, flight, counted=True)
                if not flight:  # nothing to wait for: draw on (or end the loop)
                    if drawing and self._stopping():
                        report.interrupted = True
                        return report
                    if waiting:  # the source waits on something other than this run
                        time.sleep(min(self.poll, 0.05))
                    continue
                if drawing and not waiting and len(flight) > DRAW_POLL_FLIGHT and \
                        time.monotonic() - polled < self.poll:
                    continue  # many in flight: a poll per draw would be quadratic
                polled = time.monotonic()
                done, _ = futures.wait(list(flight),
                                       timeout=0 if drawing and not waiting else self.poll,
                                       return_when=futures.FIRST_COMPLETED)
                if self._stopping():
                    report.interrupted = True
                    return report
                now = time.monotonic()
                failed: list[tuple[_InFlight[K], str | None]] = []  # None: lost, not counted
                finished: list[tuple[K, BatchOutcome]] = []
                for fut in done:
                    item = flight.pop(fut)
                    reason = _failure(fut)
                    if reason is _OK:
                        finished.append((item.job.key, fut.result()))
                    else:
                        failed.append((item, reason))  # type: ignore[arg-type]
                if finished:  # every batch of this poll in one call: one store transaction
                    sink.stored_many(finished)
                    report.stored += len(finished)
                if self.timeout is not None:
                    for fut, item in list(flight.items()):
                        if item.started is None and (fut.running() or fut.done()):
                            item.started = now
                        if item.started is not None and now - item.started > self.timeout:
                            self.executor.abandon(fut)
                            del flight[fut]
                            failed.append((item, f"batch timed out after {self.timeout:g} s"))
                for item, why in failed:
                    if group(item.job.key) in dropped:
                        continue
                    if why is None:
                        log.warning("batch %s lost; resubmitting it", item.job.key)
                        self._submit(item.job, sink, flight, counted=False)
                        continue
                    log.warning("batch %s, attempt %d/%d failed: %s", item.job.key,
                                item.attempt, self.attempts, why)
                    sink.attempt_failed(item.job.key, item.attempt, why)
                    if item.attempt < self.attempts:
                        self._submit(item.job, sink, flight, counted=True)
                        continue
                    error = RunFailed(item.job.key, item.attempt, why)
                    if on_failed is None:
                        raise error
                    lost = group(item.job.key)
                    dropped.add(lost)
                    queue = deque(j for j in queue if group(j.key) != lost)
                    for fut in [f for f, i in flight.items() if group(i.job.key) == lost]:
                        fut.cancel()
                        del flight[fut]
                    on_failed(item.job.key, error)
            return report
        except _Stopped:
            report.interrupted = True
            return report
        finally:
            for fut in flight:
                fut.cancel()

    def _window(self) -> int:
        if callable(self.window):
            return max(1, int(self.window()))
        return self.window or sys.maxsize

    def _stopping(self) -> bool:
        return self.should_stop is not None and bool(self.should_stop())

    def _submit(self, job: Job[K], sink: ResultSink[K],
                flight: dict[futures.Future[BatchOutcome], _InFlight[K]], *,
                counted: bool) -> None:
        self._submit_all([job], sink, flight, counted=counted)

    def _submit_all(self, jobs: list[Job[K]], sink: ResultSink[K],
                    flight: dict[futures.Future[BatchOutcome], _InFlight[K]], *,
                    counted: bool) -> None:
        """Record the jobs' attempts (one sink call), then submit them one by one. Stopped
        while the executor is unreachable, the jobs not submitted yet keep their recorded
        attempt, as a single job does."""
        attempts = sink.dispatched_many([(job.key, counted) for job in jobs]) \
            if len(jobs) > 1 else [sink.dispatched(jobs[0].key, counted)]
        for job, attempt in zip(jobs, attempts, strict=True):
            self._submit_one(job, attempt, flight)

    def _submit_one(self, job: Job[K], attempt: int,
                    flight: dict[futures.Future[BatchOutcome], _InFlight[K]]) -> None:
        delay = 0.5
        while True:
            try:
                fut = self.executor.submit(job.batch)
                break
            except ExecutorUnavailable as exc:  # the broker is down: wait for it
                log.warning("cannot submit batch %s: %s; retrying in %.1f s", job.key, exc, delay)
                deadline = time.monotonic() + delay
                while time.monotonic() < deadline:
                    if self._stopping():
                        raise _Stopped from None
                    time.sleep(min(self.poll, max(0.0, deadline - time.monotonic())))
                delay = min(5.0, delay * 2)
        flight[fut] = _InFlight(job, attempt, time.monotonic())


_OK = object()
_END = object()  # the job source is exhausted


def _failure(fut: futures.Future[BatchOutcome]) -> object:
    """``_OK``, ``None`` for a lost batch (resubmitted, not counted), else the reason."""
    if fut.cancelled():
        return "cancelled by the executor"
    exc = fut.exception()
    if exc is None:
        return _OK
    if isinstance(exc, BatchLost):
        log.warning("batch lost: %s", exc)
        return None
    if isinstance(exc, ObjectiveError):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"
