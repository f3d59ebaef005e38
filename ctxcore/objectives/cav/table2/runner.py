"""The evaluation loop: every missing run on an executor, each stored as it arrives
(resumable), and the task an executor runs."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ctxcore.objectives.cav.table2.controllers import Controller, EvalSetup, run_one
from ctxcore.objectives.cav.table2.records import (
    RUNS_FILE,
    append_run,
    drop_torn_line,
    flatten_record,
    read_runs,
    unflatten_record,
)

META_FILE = "meta.json"


@dataclass(frozen=True)
class RunTask:
    """A picklable ``f(z, theta, index)`` for ctxcore's executors: one run of one controller.

    The executor's ``seed`` is the scenario index; ``z`` and ``theta`` are ignored (the scenario
    holds θ, the controller z). Returns the run's record flattened to floats.
    """

    setup: EvalSetup
    controller: Controller

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
        _, rec = run_one(self.setup, self.controller, self.setup.scenario(int(seed)))
        return flatten_record(rec)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (a Celery task's arguments)."""
        return {"setup": asdict(self.setup), "controller": asdict(self.controller)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunTask:
        c = dict(d["controller"])
        if c.get("z") is not None:
            c["z"] = tuple(float(v) for v in c["z"])
        return cls(EvalSetup(**d["setup"]), Controller(**c))

    def run_many(self, indices: Sequence[int]) -> list[dict[str, float]]:
        """The flat records of scenarios ``indices``, in order (one worker task)."""
        return [self(np.zeros(0), np.zeros(0), int(i)) for i in indices]


class LostRuns(RuntimeError):
    """An executor lost a batch of runs through no fault of theirs (a worker died); the batch
    is submitted again (at most 3 attempts)."""


@dataclass
class Progress:
    """What :func:`run_evaluation` reports after each stored batch."""

    done: int
    total: int
    new: int
    skipped: int


def run_evaluation(setup: EvalSetup, controllers: Sequence[Controller], n: int, out: Path, *,
                   executor: Any = None, batch_size: int = 2, max_new_runs: int | None = None,
                   on_progress: Callable[[Progress], None] | None = None,
                   meta: Mapping[str, Any] | None = None,
                   should_stop: Callable[[], bool] | None = None,
                   ) -> dict[tuple[str, int], dict[str, Any]]:
    """Run every missing ``(controller, index < n)`` and append its record to ``runs.jsonl``.

    ``executor``: a ctxcore :class:`~ctxcore.executors.Executor` (default in-process). Work is
    ordered scenario-major (a block of ``batch_size`` scenarios for every controller, then the
    next block) so that a partial evaluation covers every controller evenly. Stops after
    ``max_new_runs`` new runs, or once ``should_stop()`` is true (checked between batches;
    the batches in flight are dropped, stored runs are kept). ``meta`` is stored in
    ``meta.json`` on the first call and must match on a resume (same scenarios and models),
    else ``ValueError``.
    """
    from ctxcore.executors import InProcessExecutor

    out.mkdir(parents=True, exist_ok=True)
    meta_path = out / META_FILE
    if meta is not None:
        keyed = {k: meta[k] for k in ("seed", "setup_key") if k in meta}
        if meta_path.exists():
            old = json.loads(meta_path.read_text())
            stale = {k: (old.get(k), v) for k, v in keyed.items() if old.get(k) != v}
            if stale:
                raise ValueError(f"{out} holds another evaluation ({stale}); use another --out")
        meta_path.write_text(json.dumps(dict(meta), indent=2) + "\n")
    runs_path = out / RUNS_FILE
    records = read_runs(runs_path)
    drop_torn_line(runs_path)
    todo: list[tuple[Controller, list[int]]] = []
    for start in range(0, n, batch_size):
        for c in controllers:
            idx = [i for i in range(start, min(n, start + batch_size))
                   if (c.name, i) not in records]
            if idx:
                todo.append((c, idx))
    if max_new_runs is not None:
        budget, capped = max_new_runs, []
        for c, idx in todo:
            if budget <= 0:
                break
            capped.append((c, idx[:budget]))
            budget -= len(capped[-1][1])
        todo = capped
    total = n * len(controllers)
    skipped = sum(1 for c in controllers for i in range(n) if (c.name, i) in records)
    new = 0
    ex = executor or InProcessExecutor()
    width = max(1, 2 * getattr(ex, "parallelism", 1))
    tasks = {c.name: RunTask(setup, c) for c in controllers}
    queue = list(reversed(todo))
    pending: dict[futures.Future[Any], tuple[Controller, list[int]]] = {}
    lost: dict[tuple[str, int], int] = {}

    def submit(c: Controller, idx: list[int]) -> None:
        z = list(c.z) if c.z is not None else [0.0, 0.0]
        pending[ex.submit(tasks[c.name], z, [0.0, 0.0], idx)] = (c, idx)

    if on_progress:
        on_progress(Progress(skipped, total, 0, skipped))
    with runs_path.open("a") as fh:
        try:
            while queue or pending:
                if should_stop is not None and should_stop():
                    break
                while queue and len(pending) < width:
                    submit(*queue.pop())
                done, _ = futures.wait(pending, return_when=futures.FIRST_COMPLETED)
                for fut in done:
                    c, idx = pending.pop(fut)
                    try:
                        results = fut.result()
                    except (BrokenProcessPool, LostRuns):  # a dead worker: run them again
                        lost[(c.name, idx[0])] = lost.get((c.name, idx[0]), 0) + 1
                        if lost[(c.name, idx[0])] >= 3:
                            raise
                        queue.append((c, idx))
                        continue
                    for i, flat in zip(idx, results, strict=True):
                        rec = unflatten_record(flat, c.name)
                        records[(c.name, i)] = rec
                        append_run(fh, rec)
                        new += 1
                    if on_progress:
                        on_progress(Progress(skipped + new, total, new, skipped))
        finally:
            for fut in pending:
                fut.cancel()
    return records
