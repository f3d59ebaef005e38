"""``ctx evaluate``: the paper's Table II protocol (``ctxcore.objectives.cav.table2``) from
the command line.

This module only finds the inputs (a study in the service store, or ``policy.json`` and
``surrogate.json`` files), shows a progress bar and writes the figures; every number comes from
``ctxcore.objectives.cav.table2``.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from ctxcore.errors import ObjectiveError
from ctxcore.objectives.cav.params import CavParams
from ctxcore.objectives.cav.table2 import (
    Controller,
    Table2Setup,
    default_controllers,
    make_scenarios,
    policy_heatmaps,
    refit_policy,
    run_table2,
    scenario_hash,
    trajectory_figures,
    write_report,
)
from ctxcore.policy import Policy
from ctxcore.progress import counter


class EvaluateError(Exception):
    """A user error (bad input files, unknown study): printed without a traceback."""


@dataclass
class Inputs:
    """What an evaluation runs on."""

    policy: dict[str, Any]
    surrogate: dict[str, Any] | None
    params: dict[str, Any]
    policy_source: str
    surrogate_source: str | None


def load_study(study_id: str, database_url: str | None = None) -> Inputs:
    """Latest policy, final surrogate and objective params of a study in the service store."""
    from ctxcore.spec import StudySpec
    from services.api.db import Database
    from services.api.service import study_surrogate
    from services.api.settings import Settings
    from services.api.store import Store

    url = database_url or Settings().database_url
    db = Database(url)
    try:
        store = Store(db)
        row = store.get_study(study_id)
        if row is None:
            raise EvaluateError(f"no study {study_id!r} in the store at {url}")
        spec = StudySpec.model_validate(row.spec)
        if spec.objective.name != "cav_intersection":
            raise EvaluateError(f"study {study_id} optimizes {spec.objective.name!r}; ctx "
                                "evaluate runs the cav_intersection protocol")
        pol = store.policy(study_id)
        if pol is None:
            raise EvaluateError(f"study {study_id} has no policy yet")
        surrogate = study_surrogate(store, study_id, spec)
        return Inputs(pol.artifact, surrogate, dict(spec.objective.params),
                      f"study {study_id} policy v{pol.version}",
                      f"study {study_id} final surrogate" if surrogate else None)
    finally:
        db.dispose()


def load_files(policy_path: Path, surrogate_path: Path | None) -> Inputs:
    """A policy artifact file, an optional ``surrogate.json``; CAV params from a
    ``summary.json`` beside the policy (``ctx run`` writes it) or the defaults."""
    try:
        policy = json.loads(Path(policy_path).read_text())
        Policy(policy)
    except (OSError, ValueError) as exc:
        raise EvaluateError(f"cannot read the policy {policy_path}: {exc}") from None
    surrogate = None
    if surrogate_path is not None:
        try:
            surrogate = json.loads(Path(surrogate_path).read_text())
        except (OSError, ValueError) as exc:
            raise EvaluateError(f"cannot read the surrogate {surrogate_path}: {exc}") from None
    params: dict[str, Any] = {}
    summary = Path(policy_path).parent / "summary.json"
    if summary.exists():
        try:
            params = json.loads(summary.read_text())["spec"]["objective"]["params"] or {}
        except (ValueError, KeyError, TypeError):
            params = {}
    return Inputs(policy, surrogate, params, str(policy_path),
                  str(surrogate_path) if surrogate_path else None)


class _StopOnCtrlC(threading.Event):
    """While active, the first Ctrl-C only sets the flag (the evaluation loop stops between
    batches, so no KeyboardInterrupt lands inside the process pool's own locking, which can
    hang its shutdown); a second one raises KeyboardInterrupt as usual."""

    def __enter__(self) -> _StopOnCtrlC:
        self._installed = threading.current_thread() is threading.main_thread()
        if self._installed:  # signal handlers can only be set from the main thread
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.is_set():
            raise KeyboardInterrupt
        self.set()

    def __exit__(self, *exc: object) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous or signal.SIG_DFL)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def evaluate(inputs: Inputs, *, runs: int, out: Path, workers: int | None, seed: int,
             batch_size: int = 2, max_new_runs: int | None = None,
             controllers: list[str] | None = None, figures: bool = True,
             argmax_tol: float = 1e-3, broker_url: str | None = None,
             console: Console | None = None) -> int:
    """Run (or resume) the evaluation and write the report; returns the exit code.

    ``broker_url``: send the runs to Celery workers (``ctx worker``) instead of a local pool;
    the executor comes from the service's one factory (``build_executor``).
    """
    from services.api.executors import TASK_NAME, build_executor
    from services.api.settings import Settings

    console = console or Console(stderr=True)
    params = CavParams.model_validate(inputs.params).model_dump(mode="json")
    setup = Table2Setup(seed=seed, params=params, policy=inputs.policy,
                      surrogate=inputs.surrogate, argmax_tol=argmax_tol)
    rows = default_controllers(with_surrogate=inputs.surrogate is not None)
    if inputs.surrogate is None:
        console.print("[yellow]no surrogate[/]: adaptive #2 is skipped (give --surrogate "
                      "surrogate.json, or --study ID)")
    if controllers:
        known = {c.name: c for c in default_controllers(True)}
        unknown = [c for c in controllers if c not in known]
        if unknown:
            raise EvaluateError(f"unknown controllers {unknown}; choose from {sorted(known)}")
        if "adaptive2" in controllers and inputs.surrogate is None:
            raise EvaluateError("adaptive2 needs a surrogate (--surrogate or --study)")
        rows = [known[c] for c in controllers]
    lo, hi = setup.theta_box()
    scenarios = make_scenarios(runs, seed, setup.cav_params, lo, hi)
    meta = {"seed": seed, "runs": runs, "scenario_hash": scenario_hash(scenarios),
            "setup_key": setup.key, "policy_source": inputs.policy_source,
            "surrogate_source": inputs.surrogate_source,
            "policy_digest": _digest(inputs.policy),
            "surrogate_digest": _digest(inputs.surrogate) if inputs.surrogate else None,
            "params": params, "controllers": [c.name for c in rows],
            "argmax_rule": f"closed-form μ_o; a run's first step: 41×41 grid of z then L-BFGS-B "
                           f"from the best 3; later: reuse while |Δθ̂|∞ ≤ {argmax_tol}, else "
                           "L-BFGS-B from the previous z and from the best grid point"}
    console.print(f"{runs} scenarios, seed {seed}, hash [bold]{meta['scenario_hash']}[/]; "
                  f"controllers: {', '.join(c.name for c in rows)}")
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # read by the spawned workers: tiny matrices per run
    if broker_url:  # the workers are elsewhere: how many batches to keep in flight
        parallelism = workers or 4
    else:
        parallelism = (os.cpu_count() or 1) if workers is None else workers
    settings = Settings(broker_url=broker_url or None, workers=parallelism)
    executor = build_executor(settings)
    if broker_url:
        console.print(f"sending runs to Celery workers on {broker_url} (task {TASK_NAME})")
    t0 = time.perf_counter()
    stop = _StopOnCtrlC()
    try:
        with stop, counter(runs * len(rows), "runs", console=console) as show:

            def on_progress(p: Any) -> None:
                show(p.done, f"new {p.new}, stored before {p.skipped}")

            records = run_table2(setup, rows, runs, out, executor=executor,
                                     batch_size=batch_size, max_new_runs=max_new_runs,
                                     on_progress=on_progress, meta=meta,
                                     should_stop=stop.is_set)
    except (ValueError, ObjectiveError) as exc:
        raise EvaluateError(str(exc)) from None
    except KeyboardInterrupt:  # a second Ctrl-C: stop at once
        stop.set()
    finally:
        executor.close()
    sizes = executor.message_sizes()
    if sizes:
        console.print(f"{len(sizes)} tasks sent, largest {max(sizes)} bytes (median "
                      f"{sorted(sizes)[len(sizes) // 2]})")
    if stop.is_set():
        console.print(f"[yellow]interrupted[/]: finished runs are stored in {out}; the same "
                      "command resumes")
        return 130
    table = write_report(out, records, rows, runs, meta)
    console.print(f"runs took {time.perf_counter() - t0:.1f} s")
    if figures:
        _figures(setup, inputs, scenarios, out, console)
    complete = all(r["complete"] for r in table["controllers"])
    console.print((out / "table.md").read_text())
    if not complete:
        console.print("[yellow]incomplete[/]: run the same command again to finish")
        return 3
    console.print(f"[green]done[/]: table.md, table.json, timing.json, runs.csv, runs.jsonl "
                  f"and figures in {out}")
    return 0


def _figures(setup: Table2Setup, inputs: Inputs, scenarios: list[Any], out: Path,
             console: Console) -> None:
    """Fig. 2 (Matérn 3/2 and DKL solution models side by side) and four trajectories."""
    policy = Policy(inputs.policy)
    kind = policy.artifact["kernel"]["type"]
    panels = []
    for kernel, title in (("matern32", "Matérn 3/2"), ("dkl", "deep kernel")):
        if kind == kernel:
            panels.append((f"{title} (the study's policy)", policy))
        elif policy.solutions[0].shape[0] >= 2:
            panels.append((f"{title} (refit on the study's (θ_j, z*_j))",
                           refit_policy(policy, kernel, setup.seed)))
    if policy.contexts.dim == 2 and panels:
        policy_heatmaps(panels, out / "policy_heatmaps.png")
    if scenarios:
        trajectory_figures(setup, scenarios, out, Controller("adaptive1", "policy",
                                                             "adaptive #1"))
    console.print("figures: policy_heatmaps.png (" + "; ".join(t for t, _ in panels)
                  + "), trajectory_1..4.png")
