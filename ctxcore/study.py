"""``run_study``: drive a study to the end in this process, with any executor."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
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
from ctxcore.runner import BatchRunner, Job, MemorySink, RunFailed, by_request, request_failure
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


class _RequestsSink(MemorySink[tuple[int, int]]):
    """Outcomes keyed ``(request index, batch index)``; calls ``complete(i)`` the moment the
    last batch of request ``i`` is stored."""

    def __init__(self, complete: Callable[[int], None]) -> None:
        super().__init__()
        self.complete = complete
        self.sizes: list[int] = []  # batches of each request, appended as it is drawn
        self.count: Counter[int] = Counter()

    def stored(self, key: tuple[int, int], outcome: Any) -> None:
        if key in self.outcomes:
            return
        super().stored(key, outcome)
        i = key[0]
        self.count[i] += 1
        if self.count[i] == self.sizes[i]:
            self.complete(i)


def evaluate_requests(runner: BatchRunner, objective: ObjectiveLike,
                      requests: Iterable[Request | None], batch_size: int,
                      on_done: Callable[[Evaluation], None] | None = None) -> list[Evaluation]:
    """Run every seed of one or several requests at once, in batches of ``batch_size``: all
    their batches go to the runner together (its window), and ``on_done(evaluation)`` is
    called as each request completes, in completion order. ``requests`` may be lazy
    (:meth:`StudyDriver.stream`): each request's batches are dispatched as it is drawn, while
    the next is chosen. A batch that fails on every attempt (:mod:`ctxcore.runner`) fails its
    own request only, with the reason; the other requests' batches go on undisturbed. Returns
    the evaluations in request order."""
    t0 = time.perf_counter()
    drawn: list[Request] = []
    done: dict[int, Evaluation] = {}

    def finish(ev: Evaluation, i: int) -> None:
        done[i] = ev
        if on_done is not None:
            on_done(ev)

    def complete(i: int) -> None:
        runs = results_of({b: sink.outcomes[(i, b)] for b in range(sink.sizes[i])})
        finish(Evaluation(drawn[i], aggregate(runs), runs, "done", None,
                          time.perf_counter() - t0), i)

    def failed(key: tuple[int, int], exc: RunFailed) -> None:
        finish(Evaluation(drawn[key[0]], None, [], "failed", request_failure(key, exc),
                          time.perf_counter() - t0), key[0])

    sink = _RequestsSink(complete)

    def jobs() -> Iterator[Job[tuple[int, int]] | None]:
        for req in requests:
            if req is None:  # an asynchronous driver with every slot in flight
                yield None
                continue
            i = len(drawn)
            drawn.append(req)
            batches = split_batches(req.seeds, batch_size)
            sink.sizes.append(len(batches))
            for b, seeds in enumerate(batches):
                yield Job((i, b), Batch.repeat(objective, req.z, req.theta, seeds))

    runner.run(jobs(), sink, on_failed=failed, group=by_request)
    return [done[i] for i in range(len(drawn))]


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

    With ``parallel`` settings every request of a batch is dispatched as the driver chooses
    it (all their simulation batches through one :class:`BatchRunner`, the next request
    chosen while the first ones run), each told as it completes; the driver refits when the
    last one is told.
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

    def tell(ev: Evaluation) -> None:
        summary = summarize_runs(ev.runs) if ev.runs else None  # once: variance and outcomes
        driver.tell(ev.request, ev.value, value_variance(summary, len(ev.runs)), summary)
        evaluations.append(ev)
        if progress is not None:
            progress(driver, ev)

    while not driver.done:  # sequential specs: a batch of one request
        evaluate_requests(runner, fn, driver.stream(), spec.objective.batch_size, on_done=tell)
    if driver.policy is None:
        raise StudyStateError("the study finished without a policy")
    return StudyResult(spec, driver.policy, evaluations, list(driver.solutions),
                       driver.surrogate, time.perf_counter() - t0, driver.checkpoint())
