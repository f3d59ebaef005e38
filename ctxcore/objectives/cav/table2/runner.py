"""The evaluation loop: every missing run through ctxcore's batch runner, each stored in
``runs.jsonl`` as it arrives (resumable), and the registered objective a worker runs.

A Table II run is an ordinary objective call ``f(z, θ, seed)`` of :class:`Table2Run`: ``θ`` is
the HDV's true weights and ``seed`` the scenario's simulation seed (its initial state is
``initial_state(params, seed)``), so a batch carries each scenario as what it is. The setup the
runs share (the policy, the surrogate, the CAV params) reaches the workers once, by key
(:meth:`ctxcore.executors.Executor.share`); a task carries that key and a controller name.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field

from ctxcore.errors import ObjectiveError
from ctxcore.executors import Batch, BatchOutcome, Executor, InProcessExecutor, Run
from ctxcore.objectives.cav.table2.controllers import (
    Controller,
    Table2Setup,
    default_controllers,
    run_one,
)
from ctxcore.objectives.cav.table2.records import (
    RUNS_FILE,
    append_run,
    drop_torn_line,
    flatten_record,
    read_runs,
    unflatten_record,
)
from ctxcore.objectives.cav.table2.scenarios import Scenario
from ctxcore.objectives.registry import ObjectiveHandle, register
from ctxcore.runner import BatchRunner, CountingSink, Job, RunFailed

META_FILE = "meta.json"
#: The registered name of one Table II run (imported by ``ctxcore.objectives.cav``).
OBJECTIVE = "cav_table2_run"
CONTROLLERS = {c.name: c for c in default_controllers(with_surrogate=True)}


class Table2RunParams(BaseModel):
    """The params of :data:`OBJECTIVE`: a shared setup's key and a controller of the table."""

    setup: str = Field(pattern=r"^[0-9a-f]{20}$", description="key of the shared Table2Setup")
    controller: Literal[tuple(CONTROLLERS)]  # type: ignore[valid-type]


@dataclass(frozen=True)
class Table2Run:
    """``f(z, θ, seed)``: one closed-loop run of ``controller`` with the HDV's true weights
    ``θ`` from the initial state of simulation seed ``seed``; ``z`` is unused (the controller
    picks it). Returns the run's record flattened to floats (without its scenario index, which
    only the caller knows)."""

    setup: Table2Setup
    controller: Controller

    def __call__(self, z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
        scenario = Scenario.of_seed(int(seed), tuple(map(float, theta)), self.setup.cav_params)
        _, rec = run_one(self.setup, self.controller, scenario)
        del rec["index"]
        return flatten_record(rec)


@register(OBJECTIVE, params_model=Table2RunParams,
          description="one run of ctx evaluate's Table II protocol (a shared setup, a controller)")
def make_table2_run(setup: str, controller: str) -> Table2Run:
    """The registered factory: the setup from its shared key (:func:`ctxcore.shared.load`)."""
    from ctxcore import shared

    payload = shared.load(setup)
    return Table2Run(Table2Setup(**payload), CONTROLLERS[controller])


def setup_payload(setup: Table2Setup) -> dict[str, Any]:
    """What :meth:`Executor.share` sends of a setup (its key is recomputed on the worker)."""
    d = asdict(setup)
    del d["key"]
    return d


@dataclass
class Table2Progress:
    """What :func:`run_table2` reports after each stored batch."""

    done: int
    total: int
    new: int
    skipped: int


class _JsonlSink(CountingSink[tuple[str, tuple[int, ...]]]):
    """The batch runner's sink: each run's record appended to ``runs.jsonl`` (flushed and
    fsynced) and kept by ``(controller, index)``; attempts are counted in memory."""

    def __init__(self, fh: Any, records: dict[tuple[str, int], dict[str, Any]],
                 on_stored: Callable[[int], None]) -> None:
        super().__init__()
        self.fh, self.records, self.on_stored = fh, records, on_stored

    def stored(self, key: tuple[str, tuple[int, ...]], outcome: BatchOutcome) -> None:
        name, indices = key
        new = 0
        for i, flat in zip(indices, outcome.runs, strict=True):
            if (name, i) in self.records:
                continue
            rec = unflatten_record({**flat, "index": float(i)}, name)
            self.records[(name, i)] = rec
            append_run(self.fh, rec)
            new += 1
        self.on_stored(new)

    def attempt_failed(self, key: tuple[str, tuple[int, ...]], attempt: int, reason: str) -> None:
        """Logged by the runner; nothing to keep."""


def run_table2(setup: Table2Setup, controllers: Sequence[Controller], n: int, out: Path, *,
                   executor: Executor | None = None, batch_size: int = 2,
                   max_new_runs: int | None = None,
                   on_progress: Callable[[Table2Progress], None] | None = None,
                   meta: Mapping[str, Any] | None = None,
                   should_stop: Callable[[], bool] | None = None, attempts: int = 3,
                   ) -> dict[tuple[str, int], dict[str, Any]]:
    """Run every missing ``(controller, index < n)`` and append its record to ``runs.jsonl``.

    ``executor``: a ctxcore :class:`~ctxcore.executors.Executor` (default in-process). Work is
    ordered scenario-major (a block of ``batch_size`` scenarios for every controller, then the
    next block) so that a partial evaluation covers every controller evenly, at most twice the
    executor's parallelism in flight. Failures follow the batch runner's rule
    (:mod:`ctxcore.runner`, ``attempts`` per batch); a batch that fails on every attempt raises
    :class:`~ctxcore.errors.ObjectiveError` with the reason (stored runs are kept). Stops after
    ``max_new_runs`` new runs, or once ``should_stop()`` is true (the batches in flight are
    dropped, stored runs are kept). ``meta`` is stored in ``meta.json`` on the first call and
    must match on a resume (same scenarios and models), else ``ValueError``.
    """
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
    ex = executor or InProcessExecutor()
    key = ex.share(setup_payload(setup)) if todo else ""
    jobs = []
    for c, idx in todo:
        handle = ObjectiveHandle(OBJECTIVE, {"setup": key, "controller": c.name})
        z = tuple(c.z or ())
        runs = []
        for i in idx:
            s = setup.scenario(i)
            runs.append(Run(z, s.theta, s.seed))
        jobs.append(Job((c.name, tuple(idx)), Batch(handle, tuple(runs))))
    new = 0

    def stored(k: int) -> None:
        nonlocal new
        new += k
        if on_progress:
            on_progress(Table2Progress(skipped + new, total, new, skipped))

    if on_progress:
        on_progress(Table2Progress(skipped, total, 0, skipped))
    runner = BatchRunner(ex, attempts=attempts, window=max(1, 2 * ex.parallelism),
                         should_stop=should_stop)
    with runs_path.open("a") as fh:
        try:
            runner.run(jobs, _JsonlSink(fh, records, stored))
        except RunFailed as exc:
            raise ObjectiveError(f"{exc.key[0]} runs {list(exc.key[1])}: batch failed "
                                 f"{exc.attempts} times; last: {exc.reason}") from None
    return records
