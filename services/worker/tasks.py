"""The one task: deserialize a batch, run it with ctxcore, return a small JSON result."""

from __future__ import annotations

import time
from typing import Any

from celery import Task

from ctxcore import shared
from ctxcore.errors import ObjectiveError
from ctxcore.executors import Batch, Run, run_batch
from ctxcore.objectives.registry import ObjectiveHandle
from services.keys import SHARED_PREFIX
from services.worker.celery_app import app


def _load_shared(key: str) -> str | bytes | None:
    """A payload the client shared (``CeleryExecutor.share``), from the result backend."""
    return app.backend.client.get(SHARED_PREFIX + key)  # type: ignore[no-any-return]


shared.add_loader(_load_shared)


@app.task(name="ctx.run_batch", bind=True)
def run_batch_task(self: Task, objective: str, params: dict[str, Any],
                   runs: list[list[Any]]) -> dict[str, Any]:
    """Run one batch: ``runs`` is ``[[z, θ, seed], ...]`` of the objective ``objective`` with
    ``params`` (a registered name or an import path; params may hold keys of shared payloads).

    Returns ``{"runs": [{"value": ..., ...}, ...] (batch order), "worker", "seconds"}``, or
    ``{"error": message, "worker", "seconds"}`` when the objective failed (a user error; the
    client's runner decides about retrying). Idempotent: results are keyed by the caller.
    """
    t0 = time.perf_counter()
    worker = f"{self.request.hostname or 'celery'}"
    batch = Batch(ObjectiveHandle(objective, params),
                  tuple(Run(tuple(z), tuple(t), int(s)) for z, t, s in runs))
    try:
        out = run_batch(batch)
    except ObjectiveError as exc:
        return {"error": str(exc), "worker": worker, "seconds": time.perf_counter() - t0}
    return {"runs": out.runs, "worker": f"{worker}/{out.worker.rpartition('/')[2]}",
            "seconds": out.seconds}
