"""Executors: where batches of runs happen, behind one contract.

A *run* is one call ``f(z, θ, seed)`` of an objective; a :class:`Batch` is the unit of work an
executor takes (a pool task here, a Celery task in the service). The contract, the same for every
implementation:

* :meth:`Executor.submit` ``(batch) -> Future[BatchOutcome]``; the outcome holds the runs'
  normalized results in the batch's order, the worker that ran them and its seconds;
* the future fails with :class:`~ctxcore.errors.ObjectiveError` when the objective raised or
  returned NaN/inf (the message names the seed), with :class:`~ctxcore.errors.BatchLost` when the
  batch was lost through no fault of its own (a broker outage), with
  :class:`~ctxcore.errors.WorkerLost` when the process running it died, and with any other
  exception for another failure of the executor; ``submit`` itself raises
  :class:`~ctxcore.errors.ExecutorUnavailable` while the executor cannot take work;
* :meth:`Executor.share` makes a payload readable by the workers under a key
  (:mod:`ctxcore.shared`), :meth:`Executor.ping` raises when the workers cannot be reached, and
  :meth:`Executor.close` releases them.

Retries, timeouts and progress are not an executor's business: :mod:`ctxcore.runner` does them,
once, for every caller. Implementations here: :class:`InProcessExecutor` and
:class:`ProcessPoolExecutor`; the Celery one lives with the service (``services/api/executors``),
which picks one of the three from its settings in one factory.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import signal
import socket
import tempfile
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ctxcore import shared
from ctxcore.errors import BatchLost, ObjectiveError, WorkerLost
from ctxcore.objectives.registry import normalize_result

RunResult = dict[str, float]
ObjectiveLike = Callable[[np.ndarray, np.ndarray, int], Any]


class Run(NamedTuple):
    """The arguments of one run ``f(z, θ, seed)``."""

    z: tuple[float, ...]
    theta: tuple[float, ...]
    seed: int


@dataclass(frozen=True)
class Batch:
    """Runs of one objective, executed together on one worker.

    ``objective`` is an :class:`~ctxcore.objectives.registry.ObjectiveHandle` (a name and params:
    what every executor can send) or, for the in-process and local-pool executors, any picklable
    callable. The runs of a study's evaluation share ``z`` and ``θ`` (:meth:`repeat`); the runs of
    a Table II block each have their own.
    """

    objective: ObjectiveLike
    runs: tuple[Run, ...]

    @classmethod
    def repeat(cls, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> Batch:
        """One run per seed at the same ``(z, θ)``."""
        zt, tt = tuple(map(float, z)), tuple(map(float, theta))
        return cls(objective, tuple(Run(zt, tt, int(s)) for s in seeds))

    def __len__(self) -> int:
        return len(self.runs)


@dataclass(frozen=True)
class BatchOutcome:
    """What a finished batch gives back: one result per run (batch order), who ran it, and the
    seconds it took there."""

    runs: list[RunResult]
    worker: str
    seconds: float


def worker_label() -> str:
    """``host/pid`` of this process: the label of the worker that ran a batch."""
    return f"{socket.gethostname()}/{os.getpid()}"


def run_batch(batch: Batch) -> BatchOutcome:
    """Evaluate every run of ``batch`` in this process.

    Any exception of the objective becomes an :class:`ObjectiveError` carrying the seed and the
    original message, so executors report *which* run failed and why.
    """
    t0 = time.perf_counter()
    out = []
    for run in batch.runs:
        try:
            result = batch.objective(np.asarray(run.z, float), np.asarray(run.theta, float),
                                     int(run.seed))
            out.append(normalize_result(result))
        except ObjectiveError as exc:
            raise ObjectiveError(f"seed {run.seed}: {exc}") from None
        except Exception as exc:  # the user's code: report it, never crash the executor
            tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
            raise ObjectiveError(f"objective raised at seed {run.seed}: {tb}") from None
    return BatchOutcome(out, worker_label(), time.perf_counter() - t0)


def split_batches(seeds: Sequence[int], batch_size: int) -> list[list[int]]:
    """Consecutive batches of at most ``batch_size`` seeds."""
    return [list(seeds[i: i + batch_size]) for i in range(0, len(seeds), batch_size)]


def aggregate(runs: Sequence[RunResult]) -> float:
    """``J``: the mean of ``value`` over the runs, summed in seed order."""
    return float(np.mean([r["value"] for r in runs]))


def summarize_runs(runs: Sequence[RunResult]) -> dict[str, dict[str, float]]:
    """``{metric: {"mean", "min", "max"[, "sd"]}}`` over the runs of an evaluation, in seed
    order; ``sd`` (sample standard deviation) when at least two runs carry the metric."""
    out = {}
    for key in sorted({k for r in runs for k in r}):
        # a metric normalize_result dropped (None) or its DROPPED_KEY record: not a number
        vals = np.array([r[key] for r in runs if isinstance(r.get(key), int | float)], float)
        if not len(vals):
            continue
        stats = {"mean": float(vals.mean()), "min": float(vals.min()), "max": float(vals.max())}
        if len(vals) >= 2:
            stats["sd"] = float(vals.std(ddof=1))
        out[key] = stats
    return out


def value_variance(summary: dict[str, dict[str, float]] | None, n_runs: int) -> float | None:
    """The variance of ``J`` (a mean of ``n_runs`` values): ``sd² / n_runs`` from the summary of
    :func:`summarize_runs`, or ``None`` with fewer than two runs. Computed from the stored ``sd``
    alone, so a study restored from its stored summaries tells exactly the same variances."""
    if summary is None or "sd" not in summary.get("value", {}) or n_runs < 2:
        return None
    sd = summary["value"]["sd"]
    return sd * sd / n_runs


class Executor(ABC):
    """Runs batches, possibly in parallel (the contract is in the module docstring)."""

    #: How many batches can run at once (for sizing the runner's window and progress).
    parallelism: int = 1

    @abstractmethod
    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        """Start one batch; the future resolves to its outcome."""

    @abstractmethod
    def share(self, payload: Any) -> str:
        """Make ``payload`` (JSON-able) readable by this executor's workers; returns its key
        for :func:`ctxcore.shared.load`."""

    @abstractmethod
    def ping(self) -> str:
        """``"ok"`` or ``"local"`` when batches can run; raises when the workers are unreachable."""

    @abstractmethod
    def close(self) -> None:
        """Release the workers; pending futures are cancelled."""

    def capacity(self) -> int:
        """How many batches can run at once right now (the live worker processes of a remote
        executor); by default :attr:`parallelism`. Callers share it out between studies."""
        return self.parallelism

    def abandon(self, fut: futures.Future[BatchOutcome]) -> None:
        """The runner gave up on this batch (it ran past its timeout): stop it if possible.
        By default the future is cancelled (a batch that has not started never runs)."""
        fut.cancel()

    def message_sizes(self) -> list[int]:
        """Bytes of each batch message sent to remote workers so far (none for local ones)."""
        return []

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class InProcessExecutor(Executor):
    """Runs every batch in the calling thread (tests, debugging, unpicklable objectives)."""

    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        fut: futures.Future[BatchOutcome] = futures.Future()
        try:
            fut.set_result(run_batch(batch))
        except ObjectiveError as exc:
            fut.set_exception(exc)
        return fut

    def share(self, payload: Any) -> str:
        return shared.put(payload)

    def ping(self) -> str:
        return "local"

    def close(self) -> None:
        """Nothing to release."""


def _no_objective(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    """The objective of the empty batches that start a pool's processes (never called)."""
    raise AssertionError("an empty batch has no runs")


def _init_pool_worker(shared_dir: str, started: Any = None) -> None:
    """Pool workers ignore Ctrl-C: the terminal sends SIGINT to the whole process group, and
    only the parent should react (stop submitting, keep what is stored); a child killed by it
    would print a traceback and break the pool. The parent's shutdown still ends the children.
    They read shared payloads from the pool's directory, and report each batch they start on
    ``started``."""
    global _START_QUEUE
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    shared.add_loader(shared.DirectoryStore(shared_dir))
    _START_QUEUE = started
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), name="ctx-parent-watch",
                     daemon=True).start()


#: How often a pool worker checks that the process that started it is alive (seconds).
PARENT_POLL = 1.0


def _exit_with_parent(parent: int) -> None:
    """End this pool worker when its parent is gone (killed, or ended without closing the
    pool): it is then reparented, and a worker left behind would keep its CPU and memory.
    Polled by hand: the stdlib has no portable parent-death signal (``prctl`` is Linux-only)."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL)
    os._exit(1)


class ProcessPoolExecutor(Executor):
    """A local pool of worker processes (the embedded default).

    Workers start with ``spawn`` (a forked torch process can deadlock in its thread pools) and
    build each objective once (see :class:`~ctxcore.objectives.registry.ObjectiveHandle`).

    A batch's future turns *running* when a worker process starts it (the process reports its
    pid on a queue), so the runner's timeout counts from the start of execution, not from when
    the pool queued it. :meth:`abandon` of a started batch kills its process (a hung run does not
    keep it), which breaks the pool: it is replaced, and the other batches it held fail with
    :class:`~ctxcore.errors.BatchLost` (resubmitted without counting: they were not at fault).
    A worker that dies by itself fails the batches it held with
    :class:`~ctxcore.errors.WorkerLost` (a counted attempt) and the pool is replaced too.

    Why by hand: ``concurrent.futures.ProcessPoolExecutor`` reports a batch as running as soon as
    it enters the call queue, cannot cancel a running call, and its ``shutdown`` waits for a hung
    one forever; the start report, the kill and :meth:`close`'s terminate fill those gaps.
    """

    def __init__(self, workers: int | None = None) -> None:
        self.parallelism = max(1, workers or os.cpu_count() or 1)
        self._shared_dir = tempfile.TemporaryDirectory(prefix="ctx-shared-")
        self._store = shared.DirectoryStore(self._shared_dir.name)
        self._closed = False
        self._lock = threading.Lock()
        self._ctx = mp.get_context("spawn")
        self._started: Any = self._ctx.SimpleQueue()  # (token, pid) from the workers
        self._tokens = itertools.count(1)
        self._flight: dict[int, _PoolBatch] = {}
        self._killed_pools: set[int] = set()
        self._retired: list[threading.Thread] = []  # replaced pools' manager threads
        self._pool = self._new_pool()
        self._listener = threading.Thread(target=self._listen, name="ctx-pool-starts",
                                          daemon=True)
        self._listener.start()
        self._start_processes()

    def _start_processes(self) -> None:
        """Start every pool process now, with SIGINT ignored (an ignored signal stays ignored
        in the spawned interpreter until its initializer runs), so that a Ctrl-C on the
        terminal reaches only the parent: a child killed by it would break the pool."""
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            empty = Batch(_no_objective, ())
            futures.wait([self._pool.submit(run_batch, empty) for _ in range(self.parallelism)])
        finally:
            if main:
                signal.signal(signal.SIGINT, previous)

    def _new_pool(self) -> futures.ProcessPoolExecutor:
        return futures.ProcessPoolExecutor(max_workers=self.parallelism, mp_context=self._ctx,
                                           initializer=_init_pool_worker,
                                           initargs=(self._shared_dir.name, self._started))

    def _replace_pool(self, broken: futures.ProcessPoolExecutor) -> None:
        with self._lock:
            if self._pool is broken and not self._closed:
                # keep only threads still ending: a long-lived executor replaces its pool at
                # every timed-out batch, and ended threads need no join
                manager = _manager_thread(broken)
                self._retired = [t for t in [*self._retired, manager]
                                 if t is not None and t.is_alive()]
                broken.shutdown(wait=False, cancel_futures=True)
                self._pool = self._new_pool()

    def _listen(self) -> None:
        while True:
            msg = self._started.get()
            if msg is None:
                return
            token, pid = msg
            with self._lock:
                item = self._flight.get(token)
                if item is None:
                    continue
                item.pid = pid
                if not item.outer.done() and not item.outer.running():
                    item.outer.set_running_or_notify_cancel()

    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        token = next(self._tokens)
        outer: futures.Future[BatchOutcome] = futures.Future()
        with self._lock:
            pool = self._pool
        try:
            inner = pool.submit(_run_reporting, token, batch)
        except BrokenProcessPool:
            # A worker died (killed, out of memory) before this submit: start a fresh pool.
            self._replace_pool(pool)
            with self._lock:
                pool = self._pool
            inner = pool.submit(_run_reporting, token, batch)
        item = _PoolBatch(outer, inner, pool)
        with self._lock:
            self._flight[token] = item

        def relay(f: futures.Future[BatchOutcome]) -> None:
            with self._lock:
                self._flight.pop(token, None)
                killed_here = id(pool) in self._killed_pools
            exc = None if f.cancelled() else f.exception()
            broken = f.cancelled() or isinstance(exc, BrokenProcessPool)
            if broken:
                self._replace_pool(pool)
            with self._lock:  # the listener may be setting it running
                if outer.done():
                    return
                if broken and killed_here:
                    outer.set_exception(BatchLost("its worker pool was restarted to stop a "
                                                  "batch that ran past its timeout"))
                elif broken:
                    outer.set_exception(WorkerLost(
                        f"a worker process of the local pool died: {exc}" if exc else
                        "the local pool was shut down"))
                elif exc is not None:
                    outer.set_exception(exc)
                else:
                    outer.set_result(f.result())

        inner.add_done_callback(relay)
        outer.add_done_callback(lambda o: o.cancelled() and inner.cancel())
        return outer

    def abandon(self, fut: futures.Future[BatchOutcome]) -> None:
        """Stop a batch the runner gave up on: kill its process if it started, else cancel
        it. Its future fails (it is no longer awaited)."""
        with self._lock:
            item = next((i for i in self._flight.values() if i.outer is fut), None)
            if item is None or item.pid is None:
                pid = None
            else:
                pid = item.pid
                self._killed_pools.add(id(item.pool))
        if pid is None:
            fut.cancel()
            return
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self._replace_pool(item.pool)  # what is submitted from now on goes to live processes

    def share(self, payload: Any) -> str:
        shared.put(payload)  # the in-process objective of the same key reads it too
        return self._store.write(payload)

    def ping(self) -> str:
        return "local"

    def close(self) -> None:
        with self._lock:
            self._closed = True
            pool = self._pool
        # the pool's own shutdown would wait for a hung run forever: stop its processes
        processes = list(getattr(pool, "_processes", {}).values())
        manager = _manager_thread(pool)
        pool.shutdown(wait=False, cancel_futures=True)
        for p in processes:
            p.terminate()
        for p in processes:
            p.join(5)
        # CPython 3.11's exit hook wakes each pool's manager thread through a pipe that the
        # thread closes as it ends, without a lock: an exit (a Ctrl-C) while one was ending
        # printed "OSError: [Errno 9] Bad file descriptor" with a traceback. Let them end first.
        for thread in [*self._retired, manager]:
            if thread is not None:
                thread.join(5)
        # a process terminated while reporting its start leaves the queue's write lock held:
        # a plain put would then block this close forever (seen when shutting down while
        # batches run); put from a daemon thread and give up on it after 5 s
        stopper = threading.Thread(target=self._started.put, args=(None,), daemon=True)
        stopper.start()
        stopper.join(5)
        self._listener.join(5)
        self._shared_dir.cleanup()


def _manager_thread(pool: futures.ProcessPoolExecutor) -> threading.Thread | None:
    """The pool's manager thread (``shutdown`` forgets it), ``None`` before its first submit."""
    return getattr(pool, "_executor_manager_thread", None)


@dataclass
class _PoolBatch:
    """A batch in the local pool: the future handed out, the pool's, its pool, its process."""

    outer: futures.Future[BatchOutcome]
    inner: futures.Future[BatchOutcome]
    pool: futures.ProcessPoolExecutor
    pid: int | None = None


_START_QUEUE: Any = None


def _run_reporting(token: int, batch: Batch) -> BatchOutcome:
    """A pool worker's call: report ``(token, pid)`` when the batch starts, then run it."""
    if _START_QUEUE is not None and batch.runs:
        _START_QUEUE.put((token, os.getpid()))
    return run_batch(batch)


def make_local_executor(workers: int | None) -> Executor:
    """The local executor for ``workers`` processes: in-process for 0, a pool otherwise."""
    if workers == 0:
        return InProcessExecutor()
    return ProcessPoolExecutor(workers)


def results_of(outcomes: Mapping[int, BatchOutcome]) -> list[RunResult]:
    """Every run of an evaluation in seed order, from its outcomes by batch index."""
    return [r for i in sorted(outcomes) for r in outcomes[i].runs]
