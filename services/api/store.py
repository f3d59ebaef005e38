"""The study store: every query of the service, over one :class:`~services.api.db.Database`.

Guarantees (the same on SQLite and PostgreSQL):

* every method is one transaction (``Database.session``) and is safe to call from any thread;
  a method that reads then writes is atomic: on SQLite it begins ``BEGIN IMMEDIATE``
  (``Database.session(write=True)``), on PostgreSQL it first locks the study row
  (``SELECT … FOR UPDATE``), so two processes run such methods of one study one after the other;
* state changes are compare-and-set ``UPDATE … WHERE state = …`` checked by row count, so two
  processes racing for one transition see exactly one winner;
* leases use the database's clock (never a host's) and carry an epoch, incremented by every
  acquisition; a fenced write (``owner`` and ``epoch`` given) is refused unless the study's lease
  is still ``(owner, epoch)``;
* a told (``done`` or ``failed``) evaluation is never deleted or replaced;
* a batch result is stored at most once: a second result for a stored batch key
  ``(evaluation, batch index)`` is ignored (:meth:`Store.store_batch_result` returns ``False``;
  :meth:`Store.store_batch_results` stores the batches of one runner poll in one transaction);
* returned rows are detached snapshots; changing them changes nothing in the database.
"""

from __future__ import annotations

import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import (
    ColumnElement,
    Float,
    and_,
    case,
    cast,
    func,
    insert,
    or_,
    select,
    type_coerce,
    update,
)
from sqlalchemy.orm import Session

from ctxcore.driver import Observation, Request
from ctxcore.executors import value_variance
from services.api.db import Database
from services.api.models import (
    ACTIVE_STATUSES,
    BatchRow,
    CheckpointRow,
    EvaluationRow,
    PolicyRow,
    RunRow,
    SolutionRow,
    StudyRow,
    utcnow,
)


class EvaluationConflict(Exception):
    """A request at a position whose evaluation is already told (it is never replaced)."""


@dataclass(frozen=True)
class BatchResult:
    """One finished batch to store (:meth:`Store.store_batch_results`): its evaluation row and
    index, its runs' results, which worker ran it and how long, and the index of its first
    run within the evaluation."""

    evaluation_id: int
    batch_index: int
    results: list[dict[str, float]]
    worker: str | None
    seconds: float | None
    run_offset: int


@dataclass(frozen=True)
class EvaluationOutcome:
    """Everything written when an evaluation is told, in one transaction."""

    value: float | None
    status: str  # done | failed
    error: str | None
    metrics: dict[str, Any] | None
    workers: list[str]
    checkpoint: dict[str, Any]
    next_position: tuple[int, int]
    best_value: float | None
    solution: tuple[int, list[float], list[float]] | None = None  # (outer, θ, z*)
    policy: tuple[int, dict[str, Any]] | None = None  # (version, artifact)
    #: further solutions finished by the same tell (a batch of parallel inner loops)
    more_solutions: tuple[tuple[int, list[float], list[float]], ...] = ()
    #: the evaluation's place in the order of tells (parallel settings: a batch's requests
    #: are opened together and told in the order they complete); None keeps the opened seq
    seq: int | None = None


class Store:
    """Studies, evaluations, batches, runs, solutions and policies (see the module docstring)."""

    def __init__(self, db: Database) -> None:
        self.db = db

    # -- studies ---------------------------------------------------------------------------
    def create_study(self, name: str, spec: dict[str, Any]) -> StudyRow:
        """Store a new study in status ``queued``."""
        row = StudyRow(id=str(uuid.uuid4()), name=name, spec=spec, status="queued",
                       evaluations_done=0, simulations_done=0, policy_version=0,
                       current_outer=0, current_inner=0)
        with self.db.session() as s:
            s.add(row)
        return row

    def get_study(self, study_id: str) -> StudyRow | None:
        with self.db.session() as s:
            return s.get(StudyRow, study_id)

    def list_studies(self, limit: int, offset: int) -> tuple[list[StudyRow], int]:
        """A page of studies, newest first, and the total count."""
        with self.db.session() as s:
            rows = s.scalars(select(StudyRow).order_by(StudyRow.created_at.desc(), StudyRow.id)
                             .limit(limit).offset(offset)).all()
            count = s.scalar(select(func.count()).select_from(StudyRow)) or 0
            return list(rows), int(count)

    def transition(self, study_id: str, from_statuses: Sequence[str], to_status: str,
                   **fields: Any) -> bool:
        """Compare-and-set the status; ``True`` when this call made the change."""
        values: dict[str, Any] = {"status": to_status, "updated_at": utcnow(), **fields}
        if to_status in ("completed", "failed", "cancelled"):
            values.setdefault("finished_at", utcnow())
        with self.db.session() as s:
            res = s.execute(update(StudyRow).where(StudyRow.id == study_id,
                                                   StudyRow.status.in_(list(from_statuses)))
                            .values(**values))
            return res.rowcount == 1

    def status_of(self, study_id: str) -> str | None:
        with self.db.session() as s:
            return s.scalar(select(StudyRow.status).where(StudyRow.id == study_id))

    def active_studies(self) -> list[StudyRow]:
        """Studies an orchestrator should be driving (``queued`` or ``running``)."""
        with self.db.session() as s:
            return list(s.scalars(select(StudyRow).where(StudyRow.status.in_(ACTIVE_STATUSES))
                                  .order_by(StudyRow.created_at)).all())

    def counts_by_status(self) -> dict[str, int]:
        with self.db.session() as s:
            rows = s.execute(select(StudyRow.status, func.count()).group_by(StudyRow.status))
            return {status: int(n) for status, n in rows}

    # -- leases ----------------------------------------------------------------------------
    def db_now(self) -> ColumnElement[float]:
        """Now on the database's clock, in seconds since 1970: the one clock of every lease
        (hosts' clocks may be skewed; the database's is the same for all of them)."""
        if self.db.engine.dialect.name == "postgresql":
            return cast(func.extract("epoch", func.clock_timestamp()), Float)
        return type_coerce((func.julianday("now") - 2440587.5) * 86400.0, Float)

    def acquire_lease(self, study_id: str, owner: str, ttl: float,
                      dead_owner: str | None = None) -> int | None:
        """Take the orchestrator lease of an active study and mark it ``running``; returns the
        new lease epoch, ``None`` when the lease is held by another live owner.

        Succeeds when the lease is free, ours, expired on the database's clock, or held by
        ``dead_owner`` (an owner known to be dead). Every success increments the epoch, also a
        re-acquisition by the same owner: the earlier holder's fenced writes are refused.
        """
        now = self.db_now()
        free = [StudyRow.lease_owner.is_(None), StudyRow.lease_owner == owner,
                StudyRow.lease_expires < now]
        if dead_owner is not None:
            free.append(StudyRow.lease_owner == dead_owner)
        with self.db.session(write=True) as s:
            res = s.execute(
                update(StudyRow)
                .where(StudyRow.id == study_id, StudyRow.status.in_(ACTIVE_STATUSES), or_(*free))
                .values(lease_owner=owner, lease_expires=now + ttl,
                        lease_epoch=StudyRow.lease_epoch + 1, status="running",
                        started_at=func.coalesce(StudyRow.started_at, utcnow()),
                        updated_at=utcnow()))
            if res.rowcount != 1:
                return None
            return int(s.scalar(select(StudyRow.lease_epoch).where(StudyRow.id == study_id)))

    def renew_leases(self, leases: Mapping[str, int], owner: str, ttl: float) -> set[str]:
        """Extend our leases (``{study id: epoch}``) by ``ttl`` from the database's now;
        returns the ids still ours at that epoch (a missing id was lost)."""
        if not leases:
            return set()
        held = or_(*(and_(StudyRow.id == i, StudyRow.lease_epoch == e)
                     for i, e in leases.items()))
        with self.db.session(write=True) as s:
            s.execute(update(StudyRow).where(held, StudyRow.lease_owner == owner)
                      .values(lease_expires=self.db_now() + ttl))
            kept = s.scalars(select(StudyRow.id).where(held, StudyRow.lease_owner == owner)).all()
            return set(kept)

    def release_lease(self, study_id: str, owner: str, epoch: int) -> bool:
        with self.db.session(write=True) as s:
            res = s.execute(update(StudyRow).where(StudyRow.id == study_id,
                                                   StudyRow.lease_owner == owner,
                                                   StudyRow.lease_epoch == epoch)
                            .values(lease_owner=None, lease_expires=None))
            return res.rowcount == 1

    def active_leases(self, owner: str) -> list[tuple[StudyRow, bool]]:
        """Every active study and whether ``owner`` may take it now: its lease is free, ours,
        or expired on the database's clock (a holder known dead is the caller's call)."""
        free = case((or_(StudyRow.lease_owner.is_(None), StudyRow.lease_owner == owner,
                         StudyRow.lease_expires < self.db_now()), True), else_=False)
        with self.db.session() as s:
            rows = s.execute(select(StudyRow, free).where(StudyRow.status.in_(ACTIVE_STATUSES))
                             .order_by(StudyRow.created_at)).all()
            return [(row, bool(ok)) for row, ok in rows]

    @staticmethod
    def _lock_study(s: Session, study_id: str, owner: str | None, epoch: int | None) -> bool:
        """Lock the study row for the rest of the transaction (PostgreSQL ``FOR UPDATE``; on
        SQLite the ``IMMEDIATE`` transaction already excludes other writers) and, with
        ``owner``, check the lease is ``(owner, epoch)``: ``False`` when it is not (or no such
        study)."""
        q = select(StudyRow.id).where(StudyRow.id == study_id)
        if owner is not None:
            if epoch is None:
                raise ValueError("a fenced write needs the lease epoch with its owner")
            q = q.where(StudyRow.lease_owner == owner, StudyRow.lease_epoch == epoch)
        return s.scalar(q.with_for_update()) is not None

    # -- evaluations -----------------------------------------------------------------------
    def told_evaluations(self, study_id: str) -> list[EvaluationRow]:
        """Finished (done or failed) evaluations in the order they were told."""
        with self.db.session() as s:
            return list(s.scalars(
                select(EvaluationRow).where(EvaluationRow.study_id == study_id,
                                            EvaluationRow.status.in_(("done", "failed")))
                .order_by(EvaluationRow.seq)).all())

    def checkpoint(self, study_id: str) -> CheckpointRow | None:
        """The study's latest driver checkpoint (written with its last tell)."""
        with self.db.session() as s:
            return s.get(CheckpointRow, study_id)

    def told_observations(
        self, study_id: str
    ) -> tuple[list[Observation], dict[str, Any] | None]:
        """The told evaluations as the driver's observations (value and its variance, from
        the stored run summary) and the study's latest checkpoint, consistent with them (the
        observations end at the evaluation the checkpoint was written with): what
        ``StudyDriver.restore`` takes. Reads one checkpoint, not one per evaluation."""
        cp = self.checkpoint(study_id)  # first: evaluations told after it are cut off below
        told = self.told_evaluations(study_id)
        if cp is not None:
            ids = [e.id for e in told]
            if cp.evaluation_id in ids:
                told = told[:ids.index(cp.evaluation_id) + 1]
        obs = [Observation(Request(e.outer, e.inner, tuple(e.theta), tuple(e.z), tuple(e.seeds),
                                   e.kind), e.value, value_variance(e.metrics, len(e.seeds)),
                           e.metrics)
               for e in told]
        return obs, (cp.checkpoint if cp is not None and told else None)

    def running_requests(self, study_id: str) -> list[Request]:
        """The requests of the study's running (opened, not told) evaluations, in the order
        they were opened: what an asynchronous study had in flight (``StudyDriver.restore``'s
        ``in_flight``)."""
        with self.db.session() as s:
            rows = s.scalars(select(EvaluationRow).where(EvaluationRow.study_id == study_id,
                                                         EvaluationRow.status == "running")
                             .order_by(EvaluationRow.seq, EvaluationRow.id)).all()
            return [Request(e.outer, e.inner, tuple(e.theta), tuple(e.z), tuple(e.seeds),
                            e.kind) for e in rows]

    def open_evaluation(self, study_id: str, seq: int, outer: int, inner: int, kind: str,
                        z: list[float], theta: list[float], seeds: list[int],
                        batches: list[list[int]], owner: str | None = None,
                        epoch: int | None = None) -> tuple[int, dict[int, BatchRow]] | None:
        """Get or create the running evaluation at ``(outer, inner)`` and its batch rows;
        ``None`` (nothing written) when fenced by ``(owner, epoch)`` and the lease is not that.

        A restarted orchestrator finds the evaluation it was running, with the batches already
        stored; a stale running (or cancelled) row whose request differs (another spec) is
        replaced. A told row is never touched: :class:`EvaluationConflict`.
        """
        with self.db.session(write=True) as s:
            if not self._lock_study(s, study_id, owner, epoch):
                return None
            ev = s.scalar(select(EvaluationRow).where(EvaluationRow.study_id == study_id,
                                                      EvaluationRow.outer == outer,
                                                      EvaluationRow.inner == inner))
            if ev is not None and ev.status in ("done", "failed"):
                raise EvaluationConflict(
                    f"study {study_id}: evaluation ({outer}, {inner}) is already told "
                    f"({ev.status}); a told evaluation is never replaced")
            if ev is not None and (ev.status != "running" or ev.seeds != seeds
                                   or not _close(ev.z, z) or not _close(ev.theta, theta)):
                s.delete(ev)
                s.flush()
                ev = None
            if ev is None:
                ev = EvaluationRow(study_id=study_id, seq=seq, outer=outer, inner=inner,
                                   kind=kind, z=z, theta=theta, seeds=seeds, status="running")
                s.add(ev)
                s.flush()
                for i, b in enumerate(batches):
                    s.add(BatchRow(evaluation_id=ev.id, batch_index=i, seeds=b,
                                   status="pending", attempts=0))
                s.flush()
            rows = s.scalars(select(BatchRow).where(BatchRow.evaluation_id == ev.id)).all()
            return ev.id, {b.batch_index: b for b in rows}

    def mark_dispatched(self, evaluation_id: int, batch_index: int, counted: bool = True) -> int:
        """Record one more attempt of a batch (``counted=False``: a resubmission after the
        executor lost it, not an attempt); returns the attempt count."""
        return self.mark_dispatched_many([(evaluation_id, batch_index, counted)])[0]

    def mark_dispatched_many(self, batches: Sequence[tuple[int, int, bool]]) -> list[int]:
        """:meth:`mark_dispatched` for ``(evaluation id, batch index, counted)`` of several
        batches in one transaction (the batches a runner submits in one turn); their attempt
        counts, in order."""
        now = utcnow()
        attempts: list[int] = []
        with self.db.session(write=True) as s:
            for evaluation_id, batch_index, counted in batches:
                n = s.execute(update(BatchRow)
                              .where(BatchRow.evaluation_id == evaluation_id,
                                     BatchRow.batch_index == batch_index,
                                     BatchRow.status != "done")
                              .values(status="dispatched",
                                      attempts=BatchRow.attempts + (1 if counted else 0),
                                      started_at=now)
                              .returning(BatchRow.attempts)).scalar_one_or_none()
                if n is None:  # stored already (a late duplicate): its count as it stands
                    n = s.scalar(select(BatchRow.attempts).where(
                        BatchRow.evaluation_id == evaluation_id,
                        BatchRow.batch_index == batch_index))
                attempts.append(int(n or 0))
        return attempts

    def store_batch_result(self, study_id: str, evaluation_id: int, batch_index: int,
                           results: list[dict[str, float]], worker: str | None,
                           seconds: float | None, run_offset: int, owner: str | None = None,
                           epoch: int | None = None) -> bool:
        """Store a batch's runs once; ``False`` (and nothing written) if already stored, or
        when fenced by ``(owner, epoch)`` and the lease is not that."""
        return self.store_batch_results(
            study_id, [BatchResult(evaluation_id, batch_index, results, worker, seconds,
                                   run_offset)], owner=owner, epoch=epoch)[0]

    def store_batch_results(self, study_id: str, batches: Sequence[BatchResult],
                            owner: str | None = None, epoch: int | None = None) -> list[bool]:
        """:meth:`store_batch_result` for several batches of one study in one transaction
        (the batches a runner's poll found finished): whether each was stored; all ``False``
        (nothing written) when fenced. A batch already stored, also earlier in ``batches``,
        is ignored."""
        now = utcnow()
        stored = [False] * len(batches)
        with self.db.session(write=True) as s:
            if not self._lock_study(s, study_id, owner, epoch):
                return stored
            runs: list[dict[str, Any]] = []
            for i, b in enumerate(batches):
                # compare-and-set on "not stored yet", returning what the run rows need
                row = s.execute(update(BatchRow)
                                .where(BatchRow.evaluation_id == b.evaluation_id,
                                       BatchRow.batch_index == b.batch_index,
                                       BatchRow.status != "done")
                                .values(status="done", results=b.results, worker=b.worker,
                                        seconds=b.seconds, finished_at=now, error=None)
                                .returning(BatchRow.id, BatchRow.seeds)).one_or_none()
                if row is None:
                    continue
                runs += [{"evaluation_id": b.evaluation_id, "batch_id": row.id,
                          "run_index": b.run_offset + k, "seed": int(seed),
                          "value": float(r["value"]), "metrics": r}
                         for k, (seed, r) in enumerate(zip(row.seeds, b.results, strict=True))]
                stored[i] = True
            if runs:
                s.execute(insert(RunRow), runs)
                s.execute(update(StudyRow).where(StudyRow.id == study_id)
                          .values(simulations_done=StudyRow.simulations_done + len(runs)))
            return stored

    def batch_failed(self, evaluation_id: int, batch_index: int, error: str) -> None:
        with self.db.session(write=True) as s:
            s.execute(update(BatchRow)
                      .where(BatchRow.evaluation_id == evaluation_id,
                             BatchRow.batch_index == batch_index, BatchRow.status != "done")
                      .values(status="failed", error=error, finished_at=utcnow()))

    def finish_evaluation(self, study_id: str, evaluation_id: int,
                          outcome: EvaluationOutcome, owner: str | None = None,
                          epoch: int | None = None) -> bool:
        """Tell an evaluation: its value, the study's progress and latest checkpoint, and a
        solution and a policy version when an outer iteration ended. One transaction;
        compare-and-set on the evaluation being ``running`` and, with ``owner``, on the study's
        lease being ``(owner, epoch)`` (a fencing check: a runner that lost its lease, also to
        a newer runner of its own process, writes nothing)."""
        now = utcnow()
        with self.db.session(write=True) as s:
            if not self._lock_study(s, study_id, owner, epoch):
                return False
            ev = s.get(EvaluationRow, evaluation_id)
            if ev is None:
                return False
            res = s.execute(update(EvaluationRow)
                            .where(EvaluationRow.id == evaluation_id,
                                   EvaluationRow.status == "running")
                            .values(value=outcome.value, status=outcome.status,
                                    error=outcome.error, metrics=outcome.metrics,
                                    workers=outcome.workers, finished_at=now,
                                    seconds=(now - ev.started_at).total_seconds(),
                                    **({} if outcome.seq is None else {"seq": outcome.seq})))
            if res.rowcount != 1:
                return False
            # the one checkpoint of the study (the row is locked above: no racing insert)
            cp = s.execute(update(CheckpointRow).where(CheckpointRow.study_id == study_id)
                           .values(evaluation_id=evaluation_id, checkpoint=outcome.checkpoint,
                                   updated_at=now))
            if cp.rowcount == 0:
                s.add(CheckpointRow(study_id=study_id, evaluation_id=evaluation_id,
                                    checkpoint=outcome.checkpoint, updated_at=now))
            study_values: dict[str, Any] = {
                "evaluations_done": StudyRow.evaluations_done + 1,
                "current_outer": outcome.next_position[0],
                "current_inner": outcome.next_position[1],
                "best_value": outcome.best_value, "updated_at": now,
            }
            for j, theta, z in (*outcome.more_solutions,
                                *(() if outcome.solution is None else (outcome.solution,))):
                s.add(SolutionRow(study_id=study_id, outer=j, theta=theta, z=z))
            if outcome.policy is not None:
                version, artifact = outcome.policy
                s.add(PolicyRow(study_id=study_id, version=version, artifact=artifact))
                study_values["policy_version"] = version
            s.execute(update(StudyRow).where(StudyRow.id == study_id).values(**study_values))
            return True

    def cancel_open_evaluations(self, study_id: str) -> int:
        """Mark a study's running evaluations ``cancelled`` (their late results are ignored)."""
        with self.db.session() as s:
            res = s.execute(update(EvaluationRow)
                            .where(EvaluationRow.study_id == study_id,
                                   EvaluationRow.status == "running")
                            .values(status="cancelled", finished_at=utcnow()))
            return int(res.rowcount)

    def all_evaluations(self, study_id: str, page: int = 1000) -> list[EvaluationRow]:
        """Every evaluation of a study in request order, read page by page."""
        rows: list[EvaluationRow] = []
        while True:
            got, count = self.evaluations(study_id, page, len(rows))
            rows += got
            if not got or len(rows) >= count:
                return rows

    def evaluations(self, study_id: str, limit: int, offset: int
                    ) -> tuple[list[EvaluationRow], int]:
        """A page of a study's evaluations in request order, and the total count."""
        with self.db.session() as s:
            rows = s.scalars(select(EvaluationRow).where(EvaluationRow.study_id == study_id)
                             .order_by(EvaluationRow.seq).limit(limit).offset(offset)).all()
            count = s.scalar(select(func.count()).select_from(EvaluationRow)
                             .where(EvaluationRow.study_id == study_id)) or 0
            return list(rows), int(count)

    def batches(self, evaluation_id: int) -> list[BatchRow]:
        with self.db.session() as s:
            return list(s.scalars(select(BatchRow).where(BatchRow.evaluation_id == evaluation_id)
                                  .order_by(BatchRow.batch_index)).all())

    def runs(self, evaluation_id: int) -> list[RunRow]:
        with self.db.session() as s:
            return list(s.scalars(select(RunRow).where(RunRow.evaluation_id == evaluation_id)
                                  .order_by(RunRow.run_index)).all())

    # -- solutions and policies ------------------------------------------------------------
    def solutions(self, study_id: str) -> list[SolutionRow]:
        with self.db.session() as s:
            return list(s.scalars(select(SolutionRow).where(SolutionRow.study_id == study_id)
                                  .order_by(SolutionRow.outer)).all())

    def policy(self, study_id: str, version: int | None = None) -> PolicyRow | None:
        """The latest policy of a study, or version ``version``."""
        with self.db.session() as s:
            q = select(PolicyRow).where(PolicyRow.study_id == study_id)
            if version is None:
                q = q.order_by(PolicyRow.version.desc()).limit(1)
            else:
                q = q.where(PolicyRow.version == version)
            return s.scalar(q)

    def policy_version(self, study_id: str) -> int | None:
        """The latest version number (``0``: none yet), ``None`` for an unknown study."""
        with self.db.session() as s:
            return s.scalar(select(StudyRow.policy_version).where(StudyRow.id == study_id))

    # -- metrics ---------------------------------------------------------------------------
    def totals(self) -> dict[str, int]:
        """Evaluations done, runs stored and batches waiting, across every study."""
        with self.db.session() as s:
            evals = s.scalar(select(func.count()).select_from(EvaluationRow)
                             .where(EvaluationRow.status.in_(("done", "failed")))) or 0
            runs = s.scalar(select(func.count()).select_from(RunRow)) or 0
            waiting = s.scalar(select(func.count()).select_from(BatchRow)
                               .where(BatchRow.status.in_(("pending", "dispatched")))) or 0
            return {"evaluations": int(evals), "runs": int(runs), "batches_waiting": int(waiting)}

    def ping(self) -> None:
        """Raise if the database cannot be reached."""
        with self.db.session() as s:
            s.execute(select(1))


def _close(a: Sequence[float], b: Sequence[float], tol: float = 1e-9) -> bool:
    return len(a) == len(b) and all(abs(float(x) - float(y)) <= tol for x, y in zip(a, b,
                                                                                   strict=True))


__all__ = ["EvaluationConflict", "EvaluationOutcome", "Store"]
