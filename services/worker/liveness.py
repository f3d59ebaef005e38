"""Worker liveness: a heartbeat of the worker's main process and a record of which node
received each task (the key names and the rule are in :mod:`services.keys`)."""

from __future__ import annotations

import logging
import threading
from typing import Any

from celery.signals import task_received, worker_ready, worker_shutdown

from services.keys import HEARTBEAT, HEARTBEAT_TTL, NODE_TTL, WORKERS_KEY, alive_key, node_key
from services.worker.celery_app import app

log = logging.getLogger("ctx.worker")
_stop = threading.Event()
_beating: list[threading.Thread] = []  # the heartbeat thread, once the worker is ready


def _beat(node: str, processes: int) -> None:
    """Beat every :data:`HEARTBEAT` seconds until the worker shuts down, then unregister
    (this thread writes the last beat, so nothing registers the node again after it)."""
    client = app.backend.client
    while True:
        try:
            client.pipeline().set(alive_key(node), processes, ex=HEARTBEAT_TTL) \
                .hset(WORKERS_KEY, node, processes).execute()
        except Exception as exc:  # noqa: BLE001 - the backend may be away for a while
            log.warning("heartbeat not written: %s", exc)
        if _stop.wait(HEARTBEAT):
            break
    try:
        client.pipeline().delete(alive_key(node)).hdel(WORKERS_KEY, node).execute()
    except Exception as exc:  # noqa: BLE001 - the heartbeat then expires as for a lost host
        log.warning("worker %s not unregistered: %s", node, exc)


@worker_ready.connect
def _start_heartbeat(sender: Any = None, **_: Any) -> None:
    node = sender.hostname  # the consumer's node name, e.g. ctx-123@host
    processes = int(getattr(sender.controller, "concurrency", None) or 1)  # its -c
    thread = threading.Thread(target=_beat, args=(node, processes), name="ctx-heartbeat",
                              daemon=True)
    _beating[:] = [thread]
    thread.start()


@worker_shutdown.connect
def _stop_heartbeat(**_: Any) -> None:
    """Stop beating and unregister: sent after a warm shutdown has finished the running
    tasks (prefork pools are signal-safe), so clients count this worker's processes out at
    once instead of when its heartbeat expires (:data:`~services.keys.HEARTBEAT_TTL`). The
    heartbeat thread unregisters as it ends; waited for, since it is a daemon thread."""
    _stop.set()
    for thread in _beating:
        thread.join(10)


@task_received.connect
def _record_node(request: Any = None, **_: Any) -> None:
    try:
        app.backend.client.set(node_key(request.id), request.hostname, ex=NODE_TTL)
    except Exception as exc:  # noqa: BLE001 - the client then counts the task lost after
        # HEARTBEAT_TTL and resubmits it: run twice, stored once (by its key)
        log.warning("node of task %s not recorded: %s", getattr(request, "id", "?"), exc)
