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

from celery.states import READY_STATES

from ctxcore.errors import ObjectiveError
from ctxcore.executors import Executor, ObjectiveLike, RunResult, make_executor
from ctxcore.objectives.registry import ObjectiveHandle
from services.api.settings import Settings

log = logging.getLogger("ctx.executors")

TASK_NAME = "ctx.evaluate_batch"


class BatchLost(RuntimeError):
    """The executor lost a batch through no fault of the batch (the broker went away while it
    was queued or running). The orchestrator resubmits it without counting an attempt."""


class ExecutorUnavailable(RuntimeError):
    """The executor cannot take work right now (the broker is unreachable); try again later."""


#: Errors of kombu / redis-py / the socket layer that mean "the broker is not reachable".
def _is_connection_error(exc: BaseException) -> bool:
    from kombu.exceptions import OperationalError

    try:
        from redis.exceptions import ConnectionError as RedisConnectionError
        from redis.exceptions import TimeoutError as RedisTimeoutError
    except ImportError:  # pragma: no cover - redis is a dependency
        RedisConnectionError = RedisTimeoutError = OSError  # noqa: N806
    return isinstance(exc, OperationalError | RedisConnectionError | RedisTimeoutError
                      | ConnectionError | OSError)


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
                 parallelism: int = 1, poll_interval: float = 0.02,
                 time_limit: float | None = None, time_limit_grace: float = 5.0) -> None:
        from celery import Celery

        self.app = Celery("ctx-client", broker=broker_url, backend=backend_url or broker_url)
        self.app.conf.update(task_serializer="json", result_serializer="json",
                             accept_content=["json"], broker_connection_retry_on_startup=True,
                             broker_connection_timeout=5)
        self.parallelism = parallelism
        self._poll_interval = poll_interval
        #: Per-task limits sent with each task: ``soft_time_limit`` raises in the task (the
        #: batch fails with "SoftTimeLimitExceeded"), ``time_limit`` kills the worker child.
        self._limits: dict[str, float] = {}
        if time_limit is not None:
            self._limits = {"soft_time_limit": time_limit,
                            "time_limit": time_limit + max(1.0, time_limit_grace)}
        #: Task ids pending while the broker/backend was unreachable; failed with BatchLost
        #: once it answers again (a broker restarted without persistence lost their messages).
        self._outage: set[str] = set()
        self._pending: dict[str, tuple[Any, futures.Future[list[RunResult]]]] = {}
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._poller: threading.Thread | None = None

    def submit(self, objective: ObjectiveLike, z: Sequence[float], theta: Sequence[float],
               seeds: Sequence[int]) -> futures.Future[list[RunResult]]:
        if not isinstance(objective, ObjectiveHandle):
            raise TypeError("the Celery executor sends objectives by name: pass an "
                            "ObjectiveHandle (registered name or 'package.module:callable')")
        try:
            result = self.app.send_task(TASK_NAME, args=[
                objective.name, dict(objective.params), [float(v) for v in z],
                [float(v) for v in theta], [int(s) for s in seeds]], **self._limits)
        except Exception as exc:
            if _is_connection_error(exc):
                raise ExecutorUnavailable(f"broker unreachable: {type(exc).__name__}: {exc}") \
                    from None
            raise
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
            reachable = True
            for task_id, (result, fut) in items:
                try:
                    if fut.cancelled():
                        result.revoke()
                    else:
                        state = result.state
                        if state == "STARTED" and not fut.running() and not fut.done():
                            if not fut.set_running_or_notify_cancel():
                                continue  # cancelled meanwhile: revoked on the next poll
                        if state not in READY_STATES:
                            continue
                        self._resolve(result, fut)
                except Exception as exc:  # noqa: BLE001 - backend hiccup
                    if _is_connection_error(exc):
                        # The broker/backend is down: keep waiting; once it answers again the
                        # batches pending during the outage are reported lost (resubmitted).
                        reachable = False
                        with self._lock:
                            self._outage.update(t for t, _ in items)
                        log.warning("result backend unreachable: %s", exc)
                        break
                    if not fut.done():
                        fut.set_exception(RuntimeError(f"result of task {task_id}: {exc}"))
                with self._lock:
                    self._pending.pop(task_id, None)
            if reachable and self._outage:
                self._fail_outage()
            if not reachable:
                self._closed.wait(0.5)

    def _fail_outage(self) -> None:
        """The backend answers again: report every batch pending during the outage as lost
        (its message or result may be gone); a result that did arrive is kept by the store's
        idempotence, so a resubmission never counts twice."""
        with self._lock:
            lost = [(t, self._pending.pop(t)) for t in list(self._outage) if t in self._pending]
            self._outage.clear()
        for task_id, (_result, fut) in lost:
            if not fut.done():
                fut.set_exception(BatchLost(f"task {task_id} was pending while the broker was "
                                            "unreachable"))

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
                              parallelism=max(1, settings.workers),
                              time_limit=settings.batch_timeout,
                              time_limit_grace=settings.batch_timeout_grace)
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
