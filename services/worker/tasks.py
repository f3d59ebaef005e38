"""Thin tasks: deserialize, call ctxcore, return a small JSON result."""

from __future__ import annotations

import os
import time
from typing import Any

from celery import Task

from ctxcore.errors import ObjectiveError
from ctxcore.executors import run_batch
from ctxcore.objectives.registry import ObjectiveHandle
from services.worker.celery_app import app


@app.task(name="ctx.evaluate_batch", bind=True)
def evaluate_batch(self: Task, objective: str, params: dict[str, Any], z: list[float],
                   theta: list[float], seeds: list[int]) -> dict[str, Any]:
    """Run one batch of seeds of ``J(z, θ)``.

    Returns ``{"runs": [{"value": ..., ...}, ...] (seed order), "worker", "seconds"}``, or
    ``{"error": message, "worker", "seconds"}`` when the objective failed (a user error, not
    retried). Idempotent: the orchestrator keys results by (evaluation, batch index).
    """
    t0 = time.perf_counter()
    worker = f"{self.request.hostname or 'celery'}/{os.getpid()}"
    try:
        runs = run_batch(ObjectiveHandle(objective, params), z, theta, seeds)
    except ObjectiveError as exc:
        return {"error": str(exc), "worker": worker, "seconds": time.perf_counter() - t0}
    return {"runs": runs, "worker": worker, "seconds": time.perf_counter() - t0}


@app.task(name="ctx.evaluate_runs", bind=True)
def evaluate_runs(self: Task, task: dict[str, Any], indices: list[int]) -> dict[str, Any]:
    """Run scenarios ``indices`` of one controller of ``ctx evaluate``
    (``ctxcore.objectives.cav.table2``).

    ``task`` is ``RunTask.to_dict()``. Returns ``{"runs": [flat record, ...] (index order),
    "worker", "seconds"}`` or ``{"error": message, ...}``. Idempotent: the client keys runs by
    (controller, scenario index) and stores each once.
    """
    from ctxcore.objectives.cav.table2 import RunTask

    t0 = time.perf_counter()
    worker = f"{self.request.hostname or 'celery'}/{os.getpid()}"
    try:
        runs = RunTask.from_dict(task).run_many(indices)
    except Exception as exc:  # report it to the client, which stops with the message
        return {"error": f"{type(exc).__name__}: {exc}", "worker": worker,
                "seconds": time.perf_counter() - t0}
    return {"runs": runs, "worker": worker, "seconds": time.perf_counter() - t0}
