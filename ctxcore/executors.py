"""Executors: where the runs of one evaluation ``J(z, θ)`` happen.

An evaluation is split into batches of seeds; each batch is one unit of work (a pool task here, a
Celery task in the service). Results come back in any order and are put back in seed order, so
the aggregate never depends on arrival order (DESIGN.md §6).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import traceback
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from ctxcore.errors import ObjectiveError
from ctxcore.objectives.registry import normalize_result

RunResult = dict[str, float]
ObjectiveLike = Callable[[np.ndarray, np.ndarray, int], Any]


def run_batch(objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
              seeds: Sequence[int]) -> list[RunResult]:
    """Evaluate one batch: one normalized result per seed, in seed order.

    Any exception of the objective becomes an :class:`ObjectiveError` carrying the seed and the
    original message, so executors report *which* run failed and why.
    """
    z_arr, t_arr = np.asarray(z, float), np.asarray(theta, float)
    out = []
    for seed in seeds:
        try:
            out.append(normalize_result(objective(z_arr, t_arr, int(seed))))
        except ObjectiveError as exc:
            raise ObjectiveError(f"seed {seed}: {exc}") from None
        except Exception as exc:  # the user's code: report it, never crash the executor
            tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
            raise ObjectiveError(f"objective raised at seed {seed}: {tb}") from None
    return out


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
        vals = np.array([r[key] for r in runs if key in r], float)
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
    """Runs batches of seeds for one ``(z, θ)``, possibly in parallel.

    Guarantees: :meth:`evaluate` returns one result per seed in seed order whatever the order of
    completion; an objective failure surfaces as :class:`ObjectiveError`.
    """

    #: How many batches can run at once (for progress display and sizing).
    parallelism: int = 1

    @abstractmethod
    def submit(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> futures.Future[list[RunResult]]:
        """Start one batch; the future resolves to its results in seed order."""

    def evaluate_batches(
        self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
        batches: Sequence[Sequence[int]],
    ) -> Iterator[tuple[int, list[RunResult]]]:
        """Yield ``(batch_index, results)`` as batches complete."""
        pending = {self.submit(objective, z, theta, b): i for i, b in enumerate(batches)}
        try:
            for fut in futures.as_completed(pending):
                yield pending[fut], fut.result()
        finally:
            for fut in pending:
                fut.cancel()

    def evaluate(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
                 seeds: Sequence[int], batch_size: int) -> list[RunResult]:
        """Every run of one evaluation, in seed order."""
        batches = split_batches(seeds, batch_size)
        results: list[list[RunResult] | None] = [None] * len(batches)
        for i, res in self.evaluate_batches(objective, z, theta, batches):
            results[i] = res
        return [r for batch in results for r in batch]  # type: ignore[union-attr]

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op for executors without workers
        """Release workers."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class InProcessExecutor(Executor):
    """Runs every batch in the calling thread (tests, debugging, unpicklable objectives)."""

    def submit(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> futures.Future[list[RunResult]]:
        fut: futures.Future[list[RunResult]] = futures.Future()
        try:
            fut.set_result(run_batch(objective, z, theta, seeds))
        except ObjectiveError as exc:
            fut.set_exception(exc)
        return fut


def _ignore_sigint() -> None:
    """Pool workers ignore Ctrl-C: the terminal sends SIGINT to the whole process group, and
    only the parent should react (stop submitting, keep what is stored); a child killed by it
    would print a traceback and break the pool. The parent's shutdown still ends the children."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class ProcessPoolExecutor(Executor):
    """A local pool of worker processes (the embedded default).

    Workers start with ``spawn`` (a forked torch process can deadlock in its thread pools) and
    build each objective once (see :class:`~ctxcore.objectives.registry.ObjectiveHandle`).
    """

    def __init__(self, workers: int | None = None) -> None:
        self.parallelism = max(1, workers or os.cpu_count() or 1)
        self._pool = self._new_pool()

    def _new_pool(self) -> futures.ProcessPoolExecutor:
        return futures.ProcessPoolExecutor(max_workers=self.parallelism,
                                           mp_context=mp.get_context("spawn"),
                                           initializer=_ignore_sigint)

    def submit(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> futures.Future[list[RunResult]]:
        args = (objective, list(map(float, z)), list(map(float, theta)), list(map(int, seeds)))
        try:
            return self._pool.submit(run_batch, *args)
        except BrokenProcessPool:
            # A worker died (killed, out of memory): start a fresh pool; the batch is retried.
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return self._pool.submit(run_batch, *args)

    def evaluate_batches(
        self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
        batches: Sequence[Sequence[int]], attempts: int = 3,
    ) -> Iterator[tuple[int, list[RunResult]]]:
        """As :meth:`Executor.evaluate_batches`; a batch lost with a dead worker is resubmitted
        (up to ``attempts`` times) on a fresh pool."""
        pending = {self.submit(objective, z, theta, b): (i, 1) for i, b in enumerate(batches)}
        try:
            while pending:
                done, _ = futures.wait(pending, return_when=futures.FIRST_COMPLETED)
                for fut in done:
                    i, attempt = pending.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        if attempt >= attempts:
                            raise
                        pending[self.submit(objective, z, theta, batches[i])] = (i, attempt + 1)
                        continue
                    yield i, result
        finally:
            for fut in pending:
                fut.cancel()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_executor(workers: int | None) -> Executor:
    """The local executor for ``workers`` processes: in-process for 0, a pool otherwise."""
    if workers == 0:
        return InProcessExecutor()
    return ProcessPoolExecutor(workers)
