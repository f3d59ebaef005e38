"""The Celery app of the workers; all of its configuration is here.

Run with ``ctx worker -c N`` or ``celery -A services.worker.celery_app worker``. The broker is
``CTX_BROKER_URL`` (default ``redis://127.0.0.1:6379/0``), the result backend
``CTX_RESULT_BACKEND`` (default: the broker URL, Redis), both read through
:class:`services.api.settings.Settings` like ``CTX_VISIBILITY_TIMEOUT``.

Delivery: tasks are acknowledged late and rejected when their worker process is lost, so a
killed worker's batch is redelivered; that is safe because the orchestrator stores a batch result
at most once (by its key). One task is prefetched at a time, so long batches spread over workers.
The Redis visibility timeout is far above the longest batch, or a slow batch would be redelivered
while still running.
"""

from __future__ import annotations

from celery import Celery

from services.api.settings import DEFAULT_BROKER_URL, Settings

_settings = Settings()
#: ``Settings.visibility_timeout`` (``CTX_VISIBILITY_TIMEOUT``, default 6 h).
VISIBILITY_TIMEOUT = _settings.visibility_timeout

broker_url = _settings.broker_url or DEFAULT_BROKER_URL
result_backend = _settings.result_backend or broker_url

app = Celery("ctx", broker=broker_url, backend=result_backend,
             include=["services.worker.tasks", "services.worker.liveness"])
app.conf.update(
    task_serializer="json",
    result_serializer="json",
    accept_content=["json"],
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    broker_transport_options={"visibility_timeout": VISIBILITY_TIMEOUT},
    result_backend_transport_options={"visibility_timeout": VISIBILITY_TIMEOUT},
    result_expires=24 * 3600,
    task_track_started=True,
    broker_connection_retry_on_startup=True,
    worker_hijack_root_logger=False,
)
