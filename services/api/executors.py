"""The executor factory and the Celery executor (ctxcore's ``Executor`` over a broker).

:func:`build_executor` is the one place that picks an executor, from the settings: a broker URL
sends batches to Celery workers (``ctx worker``), otherwise they run in ctxcore's local process
pool (``workers`` processes; 0 runs them in the calling thread). The API, ``ctx run`` and
``ctx evaluate`` all call it. The client sends the task ``ctx.run_batch`` by name and imports no
worker code.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import uuid
from collections import deque
from concurrent import futures
from typing import Any

from ctxcore import shared
from ctxcore.errors import BatchLost, ExecutorUnavailable, ObjectiveError, WorkerLost
from ctxcore.executors import (
    Batch,
    BatchOutcome,
    Executor,
    InProcessExecutor,
    make_local_executor,
)
from ctxcore.objectives.registry import ObjectiveHandle
from services.api.settings import Settings
from services.keys import (
    HEARTBEAT_TTL,
    SHARED_TTL,
    WORKERS_KEY,
    alive_key,
    node_key,
    shared_key,
)

log = logging.getLogger("ctx.executors")

TASK_NAME = "ctx.run_batch"
#: Seconds between two checks of the pending tasks' worker heartbeats.
LIVENESS_CHECK = 5.0


def _is_connection_error(exc: BaseException) -> bool:
    """Errors of kombu / redis-py / the socket layer that mean "the broker is not reachable"."""
    from kombu.exceptions import OperationalError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError

    return isinstance(exc, OperationalError | RedisConnectionError | RedisTimeoutError
                      | ConnectionError | OSError)


def encode_batch(batch: Batch) -> list[Any]:
    """The task's arguments: ``[name, params, [[z, θ, seed], ...]]`` (JSON)."""
    objective = batch.objective
    if not isinstance(objective, ObjectiveHandle):
        raise TypeError("the Celery executor sends objectives by name: pass an "
                        "ObjectiveHandle (registered name or 'package.module:callable')")
    return [objective.name, dict(objective.params),
            [[list(r.z), list(r.theta), int(r.seed)] for r in batch.runs]]


class CeleryExecutor(Executor):
    """Runs batches as Celery tasks; ``submit`` returns a future resolved from the result backend.

    Results are awaited through the Redis result backend, not by polling task states: the
    backend stores each state change under ``celery-task-meta-ID`` and publishes it on a channel
    of that name, and one waiter thread listens on the channels of the pending tasks (a GET right
    after each subscription, and one MGET of every pending key a second, catch a result
    published before its subscription or during a reconnection). Celery's own result consumer
    waits on one result set from the calling thread, so it cannot serve futures that come and go;
    this thread is the part it lacks.

    A task reports an objective failure as ``{"error": ...}`` (the future fails with
    :class:`ObjectiveError`); a task that failed otherwise (a killed worker child, a time limit)
    fails it with ``RuntimeError`` (a counted attempt). While the backend is unreachable the
    pending tasks are remembered; once it answers again those whose result is not there fail
    with :class:`BatchLost` (resubmitted without counting). A cancelled future revokes its task.
    Every 5 s the pending tasks' worker nodes are checked against their heartbeats
    (``services/keys.py``): the tasks of a lost worker host fail with :class:`WorkerLost`, and
    so do those a worker took from a Redis broker and died before recording.
    """

    def __init__(self, broker_url: str, backend_url: str | None = None, *,
                 parallelism: int = 1, time_limit: float | None = None,
                 time_limit_grace: float = 5.0) -> None:
        from celery import Celery
        from celery.backends.redis import RedisBackend

        self.app = Celery("ctx-client", broker=broker_url, backend=backend_url or broker_url)
        self.app.conf.update(task_serializer="json", result_serializer="json",
                             accept_content=["json"], broker_connection_retry_on_startup=True,
                             broker_connection_timeout=5)
        self.backend = self.app.backend
        if not isinstance(self.backend, RedisBackend):
            raise ValueError(f"the result backend must be Redis (CTX_RESULT_BACKEND=redis://...), "
                             f"got {type(self.backend).__name__}")
        #: The broker's Redis client (``None`` for another transport), and since when each
        #: pending task with no node record has been known out of the broker's queue, or not
        #: known in ``unacked`` (:meth:`_taken_unrecorded`).
        self._broker = _redis_broker(broker_url, backend_url, self.backend)
        self._out_since: dict[str, float] = {}
        self._unseen_since: dict[str, float] = {}
        self._live: int | None = None  # live worker processes (capacity), None: not counted
        self._counted_at = -math.inf
        self.parallelism = parallelism
        #: Per-task limits sent with each task: ``soft_time_limit`` raises in the task (the
        #: batch fails with "SoftTimeLimitExceeded"), ``time_limit`` kills the worker child.
        self._limits: dict[str, float] = {}
        if time_limit is not None:
            self._limits = {"soft_time_limit": time_limit,
                            "time_limit": time_limit + max(1.0, time_limit_grace)}
        self._pending: dict[str, futures.Future[BatchOutcome]] = {}
        self._lock = threading.Lock()
        self._requests: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        self._closed = threading.Event()
        self._waiter: threading.Thread | None = None
        #: Size in bytes of the last 100,000 task messages this executor published (JSON body
        #: plus headers, as Celery's ``before_task_publish`` signal sees them).
        self.sent_bytes: deque[int] = deque(maxlen=100_000)
        from celery.signals import before_task_publish

        before_task_publish.connect(self._measure, weak=False)

    # -- the contract ------------------------------------------------------------------------
    def submit(self, batch: Batch) -> futures.Future[BatchOutcome]:
        args = encode_batch(batch)
        task_id = str(uuid.uuid4())
        fut: futures.Future[BatchOutcome] = futures.Future()
        with self._lock:
            self._pending[task_id] = fut
            if self._waiter is None:
                self._waiter = threading.Thread(target=self._wait, name="ctx-celery-waiter",
                                                daemon=True)
                self._waiter.start()
        self._requests.put(("subscribe", task_id))
        try:
            self.app.send_task(TASK_NAME, args=args, task_id=task_id, **self._limits)
        except Exception as exc:
            with self._lock:
                self._pending.pop(task_id, None)
            self._requests.put(("unsubscribe", task_id))
            if _is_connection_error(exc):
                raise ExecutorUnavailable(f"broker unreachable: {type(exc).__name__}: {exc}") \
                    from None
            raise
        fut.add_done_callback(lambda f, t=task_id: f.cancelled() and self._requests.put(
            ("revoke", t)))
        return fut

    def message_sizes(self) -> list[int]:
        return list(self.sent_bytes)

    def capacity(self) -> int:
        """The live worker processes: the sum of ``-c`` over the workers whose heartbeat is
        current (``services/keys.py``), counted at most every ``LIVENESS_CHECK`` seconds;
        :attr:`parallelism` (``CTX_WORKERS``) until a count succeeds."""
        now = time.monotonic()
        if now - self._counted_at >= LIVENESS_CHECK:
            self._counted_at = now
            try:
                self._live = self._count_live()
            except Exception as exc:  # noqa: BLE001 - keep the last count through an outage
                if not _is_connection_error(exc):
                    raise
                log.warning("live workers not counted: %s", exc)
        return self.parallelism if self._live is None else self._live

    def _count_live(self) -> int:
        """Sum the process counts the registered workers' current heartbeats carry; forget
        the workers whose heartbeat expired."""
        client = self.backend.client
        names = sorted(n.decode() for n in client.hkeys(WORKERS_KEY))
        if not names:
            return 0
        beats = client.mget([alive_key(n) for n in names])
        gone = [n for n, b in zip(names, beats, strict=True) if b is None]
        if gone:  # a worker that beats again is registered again by its next beat
            client.hdel(WORKERS_KEY, *gone)
        return sum(int(b) for b in beats if b is not None)

    def _measure(self, sender: str | None = None, body: Any = None,
                 headers: dict[str, Any] | None = None, **_: Any) -> None:
        task_id = (headers or {}).get("id")
        with self._lock:
            ours = sender == TASK_NAME and task_id in self._pending
        if ours:
            self.sent_bytes.append(len(json.dumps(body, default=str))
                                   + len(json.dumps(headers, default=str)))

    def share(self, payload: Any) -> str:
        key, text = shared.encode(payload)
        try:
            self.backend.client.set(shared_key(key), text, ex=SHARED_TTL)
        except Exception as exc:
            if _is_connection_error(exc):
                raise ExecutorUnavailable(f"result backend unreachable: {exc}") from None
            raise
        return key

    def ping(self) -> str:
        """``"ok"``, or raise if the broker cannot be reached."""
        with self.app.connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        return "ok"

    def close(self) -> None:
        from celery.signals import before_task_publish

        before_task_publish.disconnect(self._measure)
        self._closed.set()
        with self._lock:
            pending = list(self._pending.items())
            self._pending.clear()
        for task_id, fut in pending:
            fut.cancel()
            try:
                self.app.control.revoke(task_id)
            except Exception:  # noqa: BLE001 - best effort at shutdown
                log.debug("could not revoke %s", task_id)
        if self._waiter is not None:
            self._waiter.join(5)

    # -- the waiter thread -------------------------------------------------------------------
    def _key(self, task_id: str) -> bytes:
        return bytes(self.backend.get_key_for_task(task_id))

    def _wait(self) -> None:
        pubsub = None
        outage: set[str] = set()
        last_sweep = last_liveness = time.monotonic()
        while not self._closed.is_set():
            try:
                if pubsub is None:
                    pubsub = self.backend.client.pubsub(ignore_subscribe_messages=True)
                    with self._lock:
                        ids = list(self._pending)
                    for task_id in ids:
                        pubsub.subscribe(self._key(task_id))
                    self._sweep(ids)
                    if outage:  # back after an outage: what has no result now is lost
                        self._fail_lost(outage)
                        outage.clear()
                self._serve_requests(pubsub)
                msg = pubsub.get_message(timeout=0.05)
                while msg is not None:
                    if msg.get("type") == "message":
                        task_id = msg["channel"].decode().removeprefix("celery-task-meta-")
                        self._handle(task_id, msg["data"], pubsub)
                    msg = pubsub.get_message(timeout=0)
                if time.monotonic() - last_sweep > 1.0:
                    last_sweep = time.monotonic()
                    with self._lock:
                        ids = list(self._pending)
                    self._sweep(ids, pubsub)
                if time.monotonic() - last_liveness > LIVENESS_CHECK:
                    last_liveness = time.monotonic()
                    self._check_liveness()
            except Exception as exc:  # noqa: BLE001 - the waiter must outlive any hiccup
                if not _is_connection_error(exc):
                    log.exception("result waiter step failed")
                else:
                    log.warning("result backend unreachable: %s", exc)
                    with self._lock:
                        outage.update(self._pending)
                try:
                    if pubsub is not None:
                        pubsub.close()
                except Exception:  # noqa: BLE001
                    pass
                pubsub = None
                self._closed.wait(0.5)
        if pubsub is not None:
            pubsub.close()

    def _serve_requests(self, pubsub: Any) -> None:
        while True:
            try:
                action, task_id = self._requests.get_nowait()
            except queue.Empty:
                return
            if action == "subscribe":
                pubsub.subscribe(self._key(task_id))
                data = self.backend.client.get(self._key(task_id))  # published before subscribe
                if data is not None:
                    self._handle(task_id, data, pubsub)
            elif action == "unsubscribe":
                pubsub.unsubscribe(self._key(task_id))
            elif action == "revoke":
                pubsub.unsubscribe(self._key(task_id))
                with self._lock:
                    self._pending.pop(task_id, None)
                self.app.control.revoke(task_id)

    def _sweep(self, ids: list[str], pubsub: Any = None) -> None:
        """One MGET of every pending task's key: results whose message was missed."""
        if not ids:
            return
        for task_id, data in zip(ids, self.backend.client.mget([self._key(t) for t in ids]),
                                 strict=True):
            if data is not None:
                self._handle(task_id, data, pubsub)

    def _check_liveness(self) -> None:
        """Fail the pending tasks lost with their worker host (a :class:`WorkerLost`):

        * those whose worker node (``services/keys.py``) stopped its heartbeat, found within
          about ``HEARTBEAT_TTL + LIVENESS_CHECK`` seconds;
        * those a worker took from a Redis broker and never recorded: the host died in the
          moment between taking the message and recording its node (:meth:`_taken_unrecorded`;
          found as fast when the message is in ``unacked``, within about twice that when it is
          in no key). Without this such a task waited for the visibility timeout (6 h), or for
          ever.
        """
        with self._lock:
            ids = list(self._pending)
        if not ids:
            self._out_since.clear()
            self._unseen_since.clear()
            return
        client = self.backend.client
        nodes = {t: n.decode() for t, n in zip(ids, client.mget([node_key(t) for t in ids]),
                                                strict=True) if n is not None}
        lost: list[tuple[str, str]] = []
        names = sorted(set(nodes.values()))
        if names:
            alive = {n for n, a in zip(names, client.mget([alive_key(n) for n in names]),
                                       strict=True) if a is not None}
            lost = [(t, f"worker {n} stopped its heartbeat (lost for more than "
                        f"{HEARTBEAT_TTL} s)") for t, n in nodes.items() if n not in alive]
        lost += self._taken_unrecorded([t for t in ids if t not in nodes])
        for task_id, reason in lost:
            with self._lock:
                fut = self._pending.pop(task_id, None)
            self._requests.put(("revoke", task_id))  # its redelivery, hours later, is skipped
            if fut is not None and not fut.done():
                log.warning("task %s lost: %s", task_id, reason)
                fut.set_exception(WorkerLost(reason))

    def _taken_unrecorded(self, ids: list[str]) -> list[tuple[str, str]]:
        """Of ``ids`` (pending, no node record), those a worker host took from a Redis broker
        and died with before recording them, with the reason. Times are this client's clock
        (worker clocks may differ). Two moments of that death leave two states:

        * the message is in the broker's unacknowledged messages (kombu's ``unacked`` hash):
          kombu put it there after taking it;
        * the message is nowhere: kombu's ``BRPOP`` had taken it off the queue and the host died
          before kombu wrote it to ``unacked`` (or Redis sent it to a consumer already dead).
          Seen in a ``make test`` run: the study waited with every worker idle.

        A live worker records a task within milliseconds of taking it, so a task out of the
        queue with no node record for ``HEARTBEAT_TTL`` seconds is lost. Out of the queue is
        known at once for one in ``unacked``; for the others the queue is read (``LRANGE``,
        every priority's list) once such a task has gone ``HEARTBEAT_TTL`` seconds unrecorded
        and out of ``unacked``, and again ``HEARTBEAT_TTL`` later before one not found there
        is failed; every task found queued waits that long again, so a backlog costs one read
        of the queue per ``HEARTBEAT_TTL``, not one per check. A broker that is not Redis has
        no such states (AMQP requeues a dead consumer's messages itself).
        """
        if self._broker is None or not ids:
            self._out_since.clear()
            self._unseen_since.clear()
            return []
        now = time.monotonic()
        try:
            fetched = _task_ids(self._broker.hvals(UNACKED_KEY))
            out = {t: self._out_since.get(t, now) for t in ids
                   if t in fetched or t in self._out_since}
            unseen = {t: self._unseen_since.get(t, now) for t in ids if t not in out}
            due = [t for t, since in unseen.items() if now - since >= HEARTBEAT_TTL]
            # out of the queue by a read, and as long again unrecorded: read again to be sure
            # (a publish that reached the broker late is waiting after all)
            expiring = [t for t, since in out.items()
                        if t not in fetched and now - since >= HEARTBEAT_TTL]
            if due or expiring:
                queued = self._queued_ids()
                for t in unseen:  # every waiting task's clock restarts: one read per TTL
                    if t in queued:
                        unseen[t] = now
                for t in due:
                    if t not in queued:  # from here it must stay out and unrecorded a TTL
                        out[t] = now
                        del unseen[t]
                for t in expiring:
                    if t in queued:
                        del out[t]
                        unseen[t] = now
        except Exception as exc:  # noqa: BLE001 - the broker's outage is the runner's business
            if not _is_connection_error(exc):
                raise
            log.warning("broker unreachable for the liveness check: %s", exc)
            return []
        self._out_since, self._unseen_since = out, unseen
        return [(t, f"a worker took it from the broker and stopped before recording it "
                    f"({'in' if t in fetched else 'out of'} the broker's unacknowledged "
                    f"messages, unrecorded for {HEARTBEAT_TTL} s)")
                for t, since in out.items() if now - since >= HEARTBEAT_TTL]

    def _queued_ids(self) -> set[str]:
        """The task ids of every message waiting in this client's queue on a Redis broker
        (kombu keeps one list per priority step: the queue's name, then ``name␆␖N``)."""
        from kombu.transport.redis import Channel

        queue = self.app.conf.task_default_queue
        keys = [queue] + [f"{queue}{Channel.sep}{p}" for p in Channel.priority_steps if p]
        pipe = self._broker.pipeline(transaction=False)
        for key in keys:
            pipe.lrange(key, 0, -1)
        return _task_ids([raw for chunk in pipe.execute() for raw in chunk], unacked=False)

    def _fail_lost(self, ids: set[str]) -> None:
        with self._lock:
            lost = [(t, self._pending.pop(t)) for t in ids if t in self._pending]
        for task_id, fut in lost:
            if not fut.done():
                fut.set_exception(BatchLost(f"task {task_id} was pending while the result "
                                            "backend was unreachable"))

    def _handle(self, task_id: str, data: bytes, pubsub: Any) -> None:
        meta = self.backend.decode_result(data)
        state = meta.get("status")
        with self._lock:
            fut = self._pending.get(task_id)
        if fut is None:
            return
        if state == "STARTED":
            if not fut.running() and not fut.done():
                fut.set_running_or_notify_cancel()
            return
        if state not in ("SUCCESS", "FAILURE", "REVOKED"):
            return
        with self._lock:
            self._pending.pop(task_id, None)
        if pubsub is not None:
            pubsub.unsubscribe(self._key(task_id))
        self.backend.client.delete(self._key(task_id))  # forget: results are read once
        if fut.done():
            return
        payload = meta.get("result")
        if state == "SUCCESS" and isinstance(payload, dict) and "error" in payload:
            fut.set_exception(ObjectiveError(payload["error"]))
        elif state == "SUCCESS" and isinstance(payload, dict):
            fut.set_result(BatchOutcome(payload["runs"], str(payload.get("worker") or "celery"),
                                        float(payload.get("seconds") or 0.0)))
        else:
            fut.set_exception(RuntimeError(f"task {task_id} {state}: {payload!r}"))


#: kombu's Redis transport keeps each message a consumer fetched and has not acknowledged in
#: this hash (delivery tag → ``[message, exchange, routing key]``) until it is acknowledged.
UNACKED_KEY = "unacked"


def _redis_broker(broker_url: str, backend_url: str | None, backend: Any) -> Any:
    """A client of the broker when it is Redis (the backend's own when they are one URL)."""
    if broker_url.partition("://")[0] not in ("redis", "rediss", "unix"):
        return None
    if backend_url in (None, broker_url):
        return backend.client
    import redis

    return redis.Redis.from_url(broker_url, socket_timeout=5, socket_connect_timeout=5)


def _task_ids(messages: list[bytes], unacked: bool = True) -> set[str]:
    """The Celery task ids of raw kombu messages (protocol 2: the id is a header): values of
    the ``unacked`` hash (``[message, exchange, routing key]``), or with ``unacked=False`` a
    queue's entries (the message alone)."""
    ids = set()
    for raw in messages:
        try:
            message = json.loads(raw)
            ids.add((message[0] if unacked else message)["headers"]["id"])
        except (ValueError, KeyError, IndexError, TypeError):
            continue  # not a Celery task message
    return ids


def build_executor(settings: Settings) -> Executor:
    """The one place that picks the executor: none for a serving-only replica (it runs no
    batches: an in-process executor that is never given one), Celery with a broker URL, else
    the local pool (in-process for ``workers = 0``)."""
    if not settings.orchestrate:
        return InProcessExecutor()
    if settings.broker_url:
        return CeleryExecutor(settings.broker_url, settings.result_backend,
                              parallelism=max(1, settings.workers),
                              time_limit=settings.batch_timeout,
                              time_limit_grace=settings.batch_timeout_grace)
    return make_local_executor(settings.workers)


def broker_status(executor: Executor) -> str:
    """``ok``, ``local`` (no broker configured) or the error reaching the broker."""
    try:
        return executor.ping()
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return f"error: {type(exc).__name__}: {exc}"
