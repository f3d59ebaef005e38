"""The study service: every operation behind the REST routes (one call per route).

Routes validate input and shape output; this class holds the logic: lifecycle transitions as
compare-and-set updates (a refused transition is a 409), reads for the views, and the /policy
predictions from the cache.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from concurrent import futures

from ctxcore.errors import SpecError
from ctxcore.outcomes import score
from ctxcore.plots import policy_png
from ctxcore.policy import Policy
from ctxcore.rest import named, policy_answers
from ctxcore.spec import StudySpec
from services.api import schemas
from services.api.errors import Conflict, Invalid, NotFound, failure_message
from services.api.executors import broker_status
from services.api.limits import check_objective_allowed
from services.api.metrics import ServiceMetrics
from services.api.models import ACTIVE_STATUSES, EvaluationRow, StudyRow
from services.api.orchestrator import Orchestrator
from services.api.policy_cache import PolicyCache
from services.api.store import Store


def study_public(row: StudyRow) -> schemas.StudyPublic:
    """The public view of a study row, with its progress."""
    spec = row.spec
    # the stored spec's loop counts, without re-validating all of it (which would import the
    # objective's module on every listing)
    budget = StudySpec.budget_of(spec)
    outer_total = budget.outer.iterations
    j = min(row.current_outer, outer_total - 1)
    complete = row.current_outer >= outer_total
    inner_total = budget.inner_total(j)
    sims = int(spec["objective"]["simulations"])
    evaluations_total = budget.total_evaluations
    progress = schemas.Progress(
        outer=j + 1, outer_total=outer_total,
        inner=inner_total if complete else row.current_inner, inner_total=inner_total,
        evaluations=row.evaluations_done, evaluations_total=evaluations_total,
        simulations=row.simulations_done, simulations_total=evaluations_total * sims)
    return schemas.StudyPublic(
        id=row.id, name=row.name, status=row.status, progress=progress,
        policy_version=row.policy_version, best_value=row.best_value, error=row.error,
        created_at=row.created_at, updated_at=row.updated_at, started_at=row.started_at,
        finished_at=row.finished_at, spec=spec)


#: Seconds ``/healthz`` waits for the database before reporting it unresponsive.
HEALTH_DB_TIMEOUT = 2.0


class StudyService:
    """Operations on studies over a store, an orchestrator and a policy cache."""

    def __init__(self, store: Store, orchestrator: Orchestrator, cache: PolicyCache,
                 metrics: ServiceMetrics) -> None:
        self.store = store
        self.orchestrator = orchestrator
        self.cache = cache
        self.metrics = metrics
        # one database ping at a time: a stalled database holds one thread, not one per check
        self._ping: futures.Future[None] | None = None
        self._ping_lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------
    def create(self, spec: StudySpec, allowed_modules: Sequence[str] | None = None
               ) -> schemas.StudyCreated:
        """Store a study and start driving it.

        ``allowed_modules``: module prefixes an import-path objective must be under (the REST
        API passes ``CTX_OBJECTIVE_MODULES``; see :mod:`services.api.limits`); ``None`` allows
        any (``ctx run``, the user's own code).
        """
        if allowed_modules is not None:
            check_objective_allowed(spec.objective.name, allowed_modules)
        row = self.store.create_study(spec.name, spec.model_dump(mode="json"))
        self.orchestrator.drive(row.id)
        return schemas.StudyCreated(id=row.id, status=row.status)

    def _row(self, study_id: str) -> StudyRow:
        row = self.store.get_study(study_id)
        if row is None:
            raise NotFound(f"no study {study_id}")
        return row

    def get(self, study_id: str) -> schemas.StudyPublic:
        return study_public(self._row(study_id))

    def list(self, limit: int, offset: int) -> schemas.StudiesPublic:
        rows, count = self.store.list_studies(limit, offset)
        return schemas.StudiesPublic(data=[study_public(r) for r in rows], count=count)

    def _transition(self, study_id: str, allowed: Sequence[str], to: str, verb: str) -> None:
        if not self.store.transition(study_id, allowed, to):
            status = self._row(study_id).status
            raise Conflict(f"cannot {verb} a study that is {status} (only when "
                           f"{' or '.join(allowed)})")

    def pause(self, study_id: str) -> schemas.StudyPublic:
        """Pause after the evaluation in flight (queued or running → paused)."""
        self._transition(study_id, ACTIVE_STATUSES, "paused", "pause")
        return self.get(study_id)

    def resume(self, study_id: str) -> schemas.StudyPublic:
        """Resume a paused study (→ queued, then running when an orchestrator takes it)."""
        self._transition(study_id, ("paused",), "queued", "resume")
        self.orchestrator.drive(study_id)
        return self.get(study_id)

    def cancel(self, study_id: str) -> schemas.StudyPublic:
        """Cancel: stop at once, also while waiting on batches; the study cannot resume."""
        self._transition(study_id, (*ACTIVE_STATUSES, "paused"), "cancelled", "cancel")
        self.orchestrator.interrupt(study_id, "cancelled")
        self.store.cancel_open_evaluations(study_id)
        return self.get(study_id)

    # -- views -----------------------------------------------------------------------------
    def _names(self, study_id: str) -> tuple[list[str], list[str]]:
        """The context and variable names of a study (404 when there is none)."""
        spec = self._row(study_id).spec
        return [c["name"] for c in spec["contexts"]], [v["name"] for v in spec["variables"]]

    def evaluations(self, study_id: str, limit: int, offset: int) -> schemas.EvaluationsPublic:
        ctx, var = self._names(study_id)
        evs, count = self.store.evaluations(study_id, limit, offset)
        return schemas.EvaluationsPublic(data=[self._evaluation(e, ctx, var) for e in evs],
                                         count=count, limit=limit, offset=offset)

    def all_evaluations(self, study_id: str) -> list[schemas.EvaluationPublic]:
        """Every evaluation of a study (``ctx run``'s summary), not one page."""
        ctx, var = self._names(study_id)
        return [self._evaluation(e, ctx, var) for e in self.store.all_evaluations(study_id)]

    @staticmethod
    def _evaluation(e: EvaluationRow, ctx: Sequence[str], var: Sequence[str]
                    ) -> schemas.EvaluationPublic:
        runs = len(e.seeds) if e.status == "done" else 0
        return schemas.EvaluationPublic(
            outer=e.outer, inner=e.inner, kind=e.kind, context=named(ctx, e.theta),
            variables=named(var, e.z), value=e.value, metrics=e.metrics, status=e.status,
            error=e.error, runs=runs, workers=e.workers or [], started_at=e.started_at,
            finished_at=e.finished_at, seconds=e.seconds)

    def solutions(self, study_id: str) -> schemas.SolutionsPublic:
        ctx, var = self._names(study_id)
        sols = self.store.solutions(study_id)
        return schemas.SolutionsPublic(data=[schemas.SolutionPublic(
            outer=s.outer, context=named(ctx, s.theta), variables=named(var, s.z))
            for s in sols], count=len(sols))

    def policy_artifact(self, study_id: str, version: int | None) -> dict:
        """The stored artifact (latest or ``version``)."""
        row = self.store.policy(study_id, version)
        if row is None:
            self._row(study_id)
            if version is None:
                raise Conflict(f"study {study_id} has no policy yet")
            raise NotFound(f"study {study_id} has no policy version {version}")
        return row.artifact

    def surrogate(self, study_id: str) -> dict:
        """The final surrogate ``GP_o`` (``Surrogate.to_dict()``, adaptive #2's input), rebuilt
        from the stored evaluations and the last checkpoint; 409 before the first one."""
        row = self._row(study_id)
        surrogate = study_surrogate(self.store, study_id, StudySpec.model_validate(row.spec))
        if surrogate is None:
            raise Conflict(f"study {study_id} has no surrogate yet")
        return surrogate

    def summary(self, study_id: str) -> schemas.StudySummary:
        """Status, progress, the best evaluation by the spec's sense, solutions and duration."""
        st = self.get(study_id)
        spec = StudySpec.model_validate(st.spec)
        best = spec.best(self.all_evaluations(study_id), key=lambda e: score(
            spec, e.value, {k: m.model_dump(exclude_none=True) for k, m in e.metrics.items()}
            if e.metrics else None, e.runs))
        seconds = ((st.finished_at - st.started_at).total_seconds()
                   if st.finished_at and st.started_at else None)
        return schemas.StudySummary(
            study_id=st.id, name=st.name, status=st.status, error=st.error,
            progress=st.progress, policy_version=st.policy_version, best=best,
            solutions=self.solutions(study_id).data, seconds=seconds, spec=st.spec)

    def plot(self, study_id: str) -> bytes:
        """PNG of the latest policy (see :func:`ctxcore.plots.policy_png`)."""
        return policy_png(self.cache.get(study_id))

    # -- health ----------------------------------------------------------------------------
    def health(self) -> schemas.Health:
        """Reachability of the database and the broker."""
        database = self._database_status(HEALTH_DB_TIMEOUT)
        broker = broker_status(self.orchestrator.executor)
        ok = database == "ok" and broker in ("ok", "local")
        return schemas.Health(status="ok" if ok else "degraded", database=database, broker=broker)

    def _database_status(self, timeout: float) -> str:
        """``ok``, or ``error: ...`` when the ping fails or has no answer within ``timeout``
        seconds (a stalled server: the check waits on the ping already in flight)."""
        with self._ping_lock:
            if self._ping is None or self._ping.done():
                self._ping = _in_daemon_thread(self.store.ping, "ctx-health-ping")
            ping = self._ping
        try:
            ping.result(timeout)
        except futures.TimeoutError:
            return f"error: no answer within {timeout:g} s"
        except Exception as exc:  # noqa: BLE001 - reported, not raised
            return f"error: {failure_message(exc)}"
        return "ok"

    # -- /policy ---------------------------------------------------------------------------
    def predict(self, study_id: str, contexts: Sequence[Sequence[float]],
                version: int | None = None) -> schemas.PolicyBatchAnswer:
        """Adapted parameters for each context, from the cached numpy policy."""
        t0 = time.perf_counter()
        policy = self.cache.get(study_id, version)
        answers = _predict(policy, study_id, contexts)
        self.metrics.policy_seconds.observe(time.perf_counter() - t0)
        return schemas.PolicyBatchAnswer(study_id=study_id, policy_version=policy.version,
                                         results=answers)

    def predict_one(self, study_id: str, context: str, version: int | None = None
                    ) -> schemas.PolicyAnswer:
        """``GET /policy/{id}?context=a,b``: parse the comma-separated context, predict."""
        try:
            values = [float(v) for v in context.split(",")]
        except ValueError:
            raise Invalid(f"context: {context!r} is not a comma-separated list of numbers") \
                from None
        return self.predict(study_id, [values], version).results[0]


def _in_daemon_thread(fn: Callable[[], None], name: str) -> futures.Future[None]:
    """``fn()`` in a daemon thread (one that never holds up the process's exit), as a future."""
    fut: futures.Future[None] = futures.Future()

    def body() -> None:
        try:
            fut.set_result(fn())
        except BaseException as exc:  # noqa: BLE001 - handed to the waiter
            fut.set_exception(exc)

    threading.Thread(target=body, name=name, daemon=True).start()
    return fut


def study_surrogate(store: Store, study_id: str, spec: StudySpec) -> dict | None:
    """The final surrogate of a study (``Surrogate.to_dict()``) of its driver rebuilt from SQL
    (:func:`~services.api.orchestrator.restore_driver`); ``None`` before the first evaluation."""
    from services.api.orchestrator import restore_driver

    driver = restore_driver(store, study_id, spec)
    return driver.surrogate.to_dict() if driver.history else None


def _predict(policy: Policy, study_id: str, contexts: Sequence[Sequence[float]]
             ) -> list[schemas.PolicyAnswer]:
    d = policy.contexts.dim
    for i, c in enumerate(contexts):
        if len(c) != d:
            raise Invalid(f"contexts.{i}: expected {d} values "
                          f"({', '.join(policy.contexts.names)}), got {len(c)}")
    try:
        return policy_answers(policy, study_id, contexts)
    except SpecError as exc:
        raise Invalid(f"context: {exc}") from None
