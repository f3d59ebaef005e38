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
_node: list[str] = []  # this worker's node name, once it is ready
_beating: list[threading.Thread] = []


def _beat(node: str, processes: int) -> None:
    client = app.backend.client
    while True:
        try:
            client.pipeline().set(alive_key(node), processes, ex=HEARTBEAT_TTL) \
                .hset(WORKERS_KEY, node, processes).execute()
        except Exception as exc:  # noqa: BLE001 - the backend may be away for a while
            log.warning("heartbeat not written: %s", exc)
        if _stop.wait(HEARTBEAT):
            return


@worker_ready.connect
def _start_heartbeat(sender: Any = None, **_: Any) -> None:
    node = sender.hostname  # the consumer's node name, e.g. ctx-123@host
    processes = int(getattr(sender.controller, "concurrency", None) or 1)  # its -c
    _node[:] = [node]
    thread = threading.Thread(target=_beat, args=(node, processes), name="ctx-heartbeat",
                              daemon=True)
    _beating[:] = [thread]
    thread.start()


@worker_shutdown.connect
def _stop_heartbeat(**_: Any) -> None:
    """Stop beating and unregister: sent after a warm shutdown has finished the running
    tasks (prefork pools are signal-safe), so clients count this worker's processes out at
    once instead of when its heartbeat expires (:data:`~services.keys.HEARTBEAT_TTL`)."""
    _stop.set()
    for thread in _beating:  # a beat being written now would register the node again
        thread.join(10)
    for node in _node:
        try:
            app.backend.client.pipeline().delete(alive_key(node)).hdel(WORKERS_KEY, node) \
                .execute()
        except Exception as exc:  # noqa: BLE001 - the heartbeat then expires as for a lost host
            log.warning("worker %s not unregistered: %s", node, exc)


@task_received.connect
def _record_node(request: Any = None, **_: Any) -> None:
    try:
        app.backend.client.set(node_key(request.id), request.hostname, ex=NODE_TTL)
    except Exception as exc:  # noqa: BLE001 - the client then counts the task lost after
        # HEARTBEAT_TTL and resubmits it: run twice, stored once (by its key)
        log.warning("node of task %s not recorded: %s", getattr(request, "id", "?"), exc)
