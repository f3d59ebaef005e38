"""The executor factory and the Celery executor (ctxcore's ``Executor`` over a broker).

The executor is picked once, at start-up, from the settings: no broker URL runs batches in
ctxcore's local ``ProcessPoolExecutor``; a broker URL sends them to Celery workers. The API sends
the task ``ctx.evaluate_batch`` by name and imports no worker code.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from concurrent import futures
from typing import Any

from ctxcore.errors import ObjectiveError
from ctxcore.executors import Executor, ObjectiveLike, RunResult, make_executor
from ctxcore.objectives.registry import ObjectiveHandle
from services.api.settings import Settings

log = logging.getLogger("ctx.executors")

TASK_NAME = "ctx.evaluate_batch"


class BatchResult(list):  # type: ignore[type-arg]
    """A batch's runs (a list of result dicts, seed order) with the worker that ran them."""

    def __init__(self, runs: Sequence[RunResult], worker: str | None = None,
                 seconds: float | None = None) -> None:
        super().__init__(runs)
        self.worker = worker
        self.seconds = seconds


class CeleryExecutor(Executor):
    """Runs batches as Celery tasks; ``submit`` returns a future resolved from the AsyncResult.

    One poller thread watches the pending results (the Redis result backend); a cancelled
    future revokes its task. A task reports an objective failure as ``{"error": ...}``, which
    resolves the future with :class:`ObjectiveError`; a task that failed otherwise (a lost
    worker) resolves it with a ``RuntimeError`` so the orchestrator retries the batch.
    """

    def __init__(self, broker_url: str, backend_url: str | None = None, *,
                 parallelism: int = 1, poll_interval: float = 0.02) -> None:
        from celery import Celery

        self.app = Celery("ctx-client", broker=broker_url, backend=backend_url or broker_url)
        self.app.conf.update(task_serializer="json", result_serializer="json",
                             accept_content=["json"], broker_connection_retry_on_startup=True,
                             broker_connection_timeout=5)
        self.parallelism = parallelism
        self._poll_interval = poll_interval
        self._pending: dict[str, tuple[Any, futures.Future[list[RunResult]]]] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._poller: threading.Thread | None = None

    def submit(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> futures.Future[list[RunResult]]:
        if not isinstance(objective, ObjectiveHandle):
            raise TypeError("the Celery executor sends objectives by name: pass an "
                            "ObjectiveHandle (registered name or 'package.module:callable')")
        result = self.app.send_task(TASK_NAME, args=[
            objective.name, dict(objective.params), [float(v) for v in z],
            [float(v) for v in theta], [int(s) for s in seeds]])
        fut: futures.Future[list[RunResult]] = futures.Future()
        with self._lock:
            self._pending[result.id] = (result, fut)
            if self._poller is None:
                self._poller = threading.Thread(target=self._poll, name="ctx-celery-poller",
                                                daemon=True)
                self._poller.start()
        return fut

    def _poll(self) -> None:
        while not self._closed.wait(self._poll_interval):
            with self._lock:
                items = list(self._pending.items())
            for task_id, (result, fut) in items:
                try:
                    if fut.cancelled():
                        result.revoke()
                    elif result.ready():
                        self._resolve(result, fut)
                    else:
                        continue
                except Exception as exc:  # noqa: BLE001 - backend hiccup: fail this batch only
                    if not fut.done():
                        fut.set_exception(RuntimeError(f"result of task {task_id}: {exc}"))
                with self._lock:
                    self._pending.pop(task_id, None)

    @staticmethod
    def _resolve(result: Any, fut: futures.Future[list[RunResult]]) -> None:
        if fut.done():
            return
        if result.successful():
            payload = result.result
            if "error" in payload:
                fut.set_exception(ObjectiveError(payload["error"]))
            else:
                fut.set_result(BatchResult(payload["runs"], payload.get("worker"),
                                           payload.get("seconds")))
        else:
            fut.set_exception(RuntimeError(f"task {result.id} {result.state}: {result.result!r}"))
        result.forget()

    def ping(self) -> None:
        """Raise if the broker cannot be reached."""
        with self.app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            pending = list(self._pending.values())
            self._pending.clear()
        for result, fut in pending:
            fut.cancel()
            try:
                result.revoke()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                log.debug("could not revoke %s", result.id)


def build_executor(settings: Settings) -> Executor:
    """The one place that picks the executor: Celery with a broker URL, else the local pool."""
    if settings.broker_url:
        return CeleryExecutor(settings.broker_url, settings.result_backend,
                              parallelism=max(1, settings.workers))
    return make_executor(settings.workers)


def broker_status(executor: Executor) -> str:
    """``ok``, ``local`` (no broker configured) or the error reaching the broker."""
    ping = getattr(executor, "ping", None)
    if ping is None:
        return "local"
    try:
        ping()
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return f"error: {type(exc).__name__}: {exc}"
    return "ok"
