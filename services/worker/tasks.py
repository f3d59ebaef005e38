"""The one task: deserialize a batch, run it with ctxcore, return a small JSON result."""

from __future__ import annotations

import time
from typing import Any

from celery import Task

from ctxcore import shared
from ctxcore.errors import ObjectiveError
from ctxcore.executors import Batch, Run, run_batch
from ctxcore.objectives.registry import ObjectiveHandle, load_builtins
from services.api.limits import objective_refusal
from services.api.settings import Settings
from services.keys import shared_key
from services.worker.celery_app import app


def _load_shared(key: str) -> str | bytes | None:
    """A payload the client shared (``CeleryExecutor.share``), from the result backend."""
    return app.backend.client.get(shared_key(key))  # type: ignore[no-any-return]


shared.add_loader(_load_shared)

#: ``CTX_OBJECTIVE_MODULES`` of this worker: the module prefixes whose import-path objectives
#: it runs (the API checks the same list; a worker does not trust whoever wrote to the broker).
ALLOWED_MODULES = Settings().objective_module_prefixes

# The built-in objectives imported here, in the worker's parent process, before Celery forks its
# pool: every child then starts with them (scipy.special, CasADi, ...) imported, where each would
# otherwise spend 0.3-0.5 s of CPU on the imports of its first batch: with 16 children on 2
# cores, seconds of a short study's critical path (docs/scaling.md, "Objectives imported
# before the pool forks").
load_builtins()


@app.task(name="ctx.run_batch", bind=True)
def run_batch_task(self: Task, objective: str, params: dict[str, Any],
                   runs: list[list[Any]]) -> dict[str, Any]:
    """Run one batch: ``runs`` is ``[[z, θ, seed], ...]`` of the objective ``objective`` with
    ``params`` (a registered name or an import path; params may hold keys of shared payloads).

    Returns ``{"runs": [{"value": ..., ...}, ...] (batch order), "worker", "seconds"}``, or
    ``{"error": message, "worker", "seconds"}`` when the objective failed (a user error; the
    client's runner decides about retrying); an import-path objective outside this worker's
    ``CTX_OBJECTIVE_MODULES`` is such an error, before anything is imported. Idempotent:
    results are keyed by the caller.
    """
    t0 = time.perf_counter()
    worker = f"{self.request.hostname or 'celery'}"
    reason = objective_refusal(objective, ALLOWED_MODULES, where="worker")
    if reason is not None:  # nothing imported
        return {"error": reason, "worker": worker, "seconds": time.perf_counter() - t0}
    batch = Batch(ObjectiveHandle(objective, params),
                  tuple(Run(tuple(z), tuple(t), int(s)) for z, t, s in runs))
    try:
        out = run_batch(batch)
    except ObjectiveError as exc:
        return {"error": str(exc), "worker": worker, "seconds": time.perf_counter() - t0}
    return {"runs": out.runs, "worker": f"{worker}/{out.worker.rpartition('/')[2]}",
            "seconds": out.seconds}
