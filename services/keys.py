"""Redis key names shared by the Celery client (``services/api/executors.py``) and the workers
(``services/worker/``), so that neither imports the other.

* ``ctx-shared-KEY``: a payload shared with the workers (``Executor.share``), for
  :data:`SHARED_TTL` seconds.
* ``ctx-alive-NODE``: a worker's heartbeat, rewritten every :data:`HEARTBEAT` seconds by the
  worker's main process and expiring after :data:`HEARTBEAT_TTL`: a worker host that died (its
  whole process group killed, its machine gone) stops rewriting it. Its value is the worker's
  number of processes (``-c``).
* ``ctx-workers``: a hash of every worker node that beat lately → its number of processes, so
  that a client counts the live worker processes without scanning the keyspace (a node whose
  heartbeat expired is dropped from it by the client that finds it so).
* ``ctx-node-TASK``: the worker node that received a task (written when the task reaches it).

A pending task whose node's heartbeat has expired was lost with its worker: the client fails it
(:class:`~ctxcore.errors.WorkerLost`), and the batch runner resubmits it, without waiting for
Redis's visibility timeout (6 h by default) to redeliver it. So is a pending task that a worker
took from the broker (it is in kombu's unacknowledged messages) and has had no node record for
:data:`HEARTBEAT_TTL` seconds: its host died between taking it and recording it.
"""

from __future__ import annotations

SHARED_PREFIX = "ctx-shared-"
SHARED_TTL = 7 * 24 * 3600

ALIVE_PREFIX = "ctx-alive-"
WORKERS_KEY = "ctx-workers"
NODE_PREFIX = "ctx-node-"
#: Seconds between two heartbeats of a worker.
HEARTBEAT = 5.0
#: Seconds after the last heartbeat when a worker counts as lost (three missed beats).
HEARTBEAT_TTL = 15
#: Seconds a task's node record is kept (longer than any batch).
NODE_TTL = 24 * 3600


def shared_key(key: str) -> str:
    return SHARED_PREFIX + key


def alive_key(node: str) -> str:
    return ALIVE_PREFIX + node


def node_key(task_id: str) -> str:
    return NODE_PREFIX + task_id
