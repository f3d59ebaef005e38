"""``run_study``: drive a study to the end in this process, with any executor."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ctxcore.driver import Request, Solution, StudyDriver
from ctxcore.errors import StudyStateError
from ctxcore.executors import (
    Batch,
    Executor,
    InProcessExecutor,
    ObjectiveLike,
    RunResult,
    aggregate,
    results_of,
    split_batches,
    summarize_runs,
    value_variance,
)
from ctxcore.models.surrogate import Surrogate
from ctxcore.objectives.registry import ObjectiveHandle
from ctxcore.outcomes import score
from ctxcore.policy import Policy
from ctxcore.runner import BatchRunner, Job, MemorySink, RunFailed
from ctxcore.spec import StudySpec


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a finished or running study."""

    request: Request
    value: float | None
    runs: list[RunResult]
    status: str  # "done" or "failed"
    error: str | None
    seconds: float

    @property
    def variance(self) -> float | None:
        """The variance of ``value`` as a mean over its runs (``None`` below two runs)."""
        return value_variance(summarize_runs(self.runs), len(self.runs)) if self.runs else None

    @property
    def outer(self) -> int:
        return self.request.outer

    @property
    def inner(self) -> int:
        return self.request.inner


@dataclass
class StudyResult:
    """What :func:`run_study` returns."""

    spec: StudySpec
    policy: Policy
    evaluations: list[Evaluation]
    solutions: list[Solution]
    surrogate: Surrogate
    seconds: float
    checkpoint: dict[str, Any] = field(default_factory=dict)

    @property
    def best(self) -> Evaluation | None:
        """The best evaluation in the study's own terms (:func:`ctxcore.outcomes.score`: the
        best feasible target of a constrained study)."""
        return self.spec.best(self.evaluations, key=lambda e: score(
            self.spec, e.value, summarize_runs(e.runs) if e.runs else None, len(e.runs)))


ProgressFn = Callable[[StudyDriver, Evaluation], None]


def resolve_objective(spec: StudySpec, objective: ObjectiveLike | None) -> ObjectiveLike:
    """The callable to evaluate: the given one, else the spec's registered or import-path name."""
    if objective is not None:
        return objective
    return ObjectiveHandle(spec.objective.name, spec.objective.params)


def evaluate_request(runner: BatchRunner, objective: ObjectiveLike, request: Request,
                     batch_size: int) -> Evaluation:
    """Run every seed of one request in batches of ``batch_size`` under the runner's failure
    rule (:mod:`ctxcore.runner`); a batch that fails on every attempt gives a ``failed``
    evaluation with the reason."""
    t0 = time.perf_counter()
    jobs = [Job(i, Batch.repeat(objective, request.z, request.theta, seeds))
            for i, seeds in enumerate(split_batches(request.seeds, batch_size))]
    sink: MemorySink[int] = MemorySink()
    try:
        runner.run(jobs, sink)
    except RunFailed as exc:
        return Evaluation(request, None, [], "failed", str(exc), time.perf_counter() - t0)
    runs = results_of(sink.outcomes)
    return Evaluation(request, aggregate(runs), runs, "done", None, time.perf_counter() - t0)


def run_study(spec: StudySpec, objective: ObjectiveLike | None = None,
              executor: Executor | None = None, progress: ProgressFn | None = None,
              study_id: str | None = None, attempts: int = 3,
              batch_timeout: float | None = None) -> StudyResult:
    """Run a whole study (paper Alg. 2 with Alg. 1 inside) and return its policy.

    Args:
        spec: the validated study spec.
        objective: ``f(z, theta, seed) -> float | Mapping``; ``None`` uses ``spec.objective``.
        executor: where runs happen; ``None`` runs them in this process.
        progress: called after every evaluation with the driver and the evaluation.
        attempts, batch_timeout: the batch runner's failure rule (:mod:`ctxcore.runner`), as in
            the service: a batch whose objective raises or returns NaN/inf, or runs longer than
            ``batch_timeout`` seconds, is run again, up to ``attempts`` times in all.

    An evaluation with a batch that failed on every attempt is recorded as ``failed`` with the
    reason and its point is skipped (nothing enters the surrogate); the study goes on.

    Example:
        >>> result = run_study(StudySpec.from_yaml("examples/synthetic.yaml"))  # doctest: +SKIP
        >>> result.policy.predict([5.0, 0.0]).mean                              # doctest: +SKIP
    """
    fn = resolve_objective(spec, objective)
    runner = BatchRunner(executor or InProcessExecutor(), attempts=attempts,
                         timeout=batch_timeout)
    driver = StudyDriver(spec, study_id=study_id)
    evaluations: list[Evaluation] = []
    t0 = time.perf_counter()
    while (req := driver.ask()) is not None:
        ev = evaluate_request(runner, fn, req, spec.objective.batch_size)
        summary = summarize_runs(ev.runs) if ev.runs else None  # once: variance and outcomes
        driver.tell(req, ev.value, value_variance(summary, len(ev.runs)), summary)
        evaluations.append(ev)
        if progress is not None:
            progress(driver, ev)
    if driver.policy is None:
        raise StudyStateError("the study finished without a policy")
    return StudyResult(spec, driver.policy, evaluations, list(driver.solutions),
                       driver.surrogate, time.perf_counter() - t0, driver.checkpoint())
