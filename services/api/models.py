"""SQLAlchemy 2.0 typed ORM models of the store (one schema for SQLite and PostgreSQL).

Every simulation run is kept (``runs``); a study's latest driver checkpoint (taken right after
its last tell) is kept once, in ``checkpoints``, so a restarted orchestrator restores its driver
without refitting and without reading one checkpoint per evaluation. The Alembic migrations in
``migrations/versions`` create exactly these tables (``tests/test_migrations.py`` checks it).
"""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from ctxcore.rest import ACTIVE_STATUSES, STUDY_STATUSES  # noqa: F401 - shared with clients


def utcnow() -> dt.datetime:
    """The current time, timezone-aware UTC."""
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator[dt.datetime]):
    """A timestamp stored as UTC and always read back timezone-aware (SQLite drops the zone)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is not None:
            value = value.astimezone(dt.UTC)
        return value

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is not None and value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        return value


class Base(DeclarativeBase):
    """Declarative base of every table."""

    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, dt.datetime: UTCDateTime}


class StudyRow(Base):
    """A study: its spec, lifecycle status, orchestrator lease and progress counters.

    The lease is ``(lease_owner, lease_epoch)``: every successful acquisition increments
    ``lease_epoch``, and every fenced write checks both, so a runner that lost the lease, even to
    a runner of its own process (same owner), writes nothing."""

    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    spec: Mapped[dict[str, Any]]
    status: Mapped[str] = mapped_column(String(16), index=True)
    error: Mapped[str | None] = mapped_column(Text)
    lease_owner: Mapped[str | None] = mapped_column(String(200))
    #: Seconds since 1970 on the DATABASE's clock (never a host's); another orchestrator may
    #: take the study only after this.
    lease_expires: Mapped[float | None] = mapped_column(Float)
    #: Incremented by every successful lease acquisition (the fencing token).
    lease_epoch: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    evaluations_done: Mapped[int] = mapped_column(Integer, default=0)
    simulations_done: Mapped[int] = mapped_column(Integer, default=0)
    policy_version: Mapped[int] = mapped_column(Integer, default=0)
    current_outer: Mapped[int] = mapped_column(Integer, default=0)
    current_inner: Mapped[int] = mapped_column(Integer, default=0)
    best_value: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]


class EvaluationRow(Base):
    """One evaluation ``J(z, θ)`` (the driver checkpoint is kept per study: ``CheckpointRow``)."""

    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("study_id", "outer", "inner", name="uq_evaluation_pos"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(Integer)  # order of the request in the study
    outer: Mapped[int] = mapped_column(Integer)
    inner: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(16))
    z: Mapped[list[Any]]
    theta: Mapped[list[Any]]
    seeds: Mapped[list[Any]]
    value: Mapped[float | None] = mapped_column(Float)
    status: Mapped[str] = mapped_column(String(16))  # running | done | failed
    error: Mapped[str | None] = mapped_column(Text)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)  # {metric: {mean, min, max}}
    workers: Mapped[list[Any] | None] = mapped_column(JSON)
    started_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    finished_at: Mapped[dt.datetime | None]
    seconds: Mapped[float | None] = mapped_column(Float)


class CheckpointRow(Base):
    """A study's latest driver checkpoint, written with the tell of ``evaluation_id``."""

    __tablename__ = "checkpoints"

    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"),
                                          primary_key=True)
    evaluation_id: Mapped[int] = mapped_column(Integer)
    checkpoint: Mapped[dict[str, Any]]
    updated_at: Mapped[dt.datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class BatchRow(Base):
    """One unit of work: a batch of seeds of one evaluation; its key is (evaluation, index)."""

    __tablename__ = "batches"
    __table_args__ = (UniqueConstraint("evaluation_id", "batch_index", name="uq_batch_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    evaluation_id: Mapped[int] = mapped_column(ForeignKey("evaluations.id", ondelete="CASCADE"))
    batch_index: Mapped[int] = mapped_column(Integer)
    seeds: Mapped[list[Any]]
    status: Mapped[str] = mapped_column(String(16))  # pending | dispatched | done | failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[str | None] = mapped_column(String(200))
    error: Mapped[str | None] = mapped_column(Text)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]
    seconds: Mapped[float | None] = mapped_column(Float)
    results: Mapped[list[Any] | None] = mapped_column(JSON)


class RunRow(Base):
    """One simulation run with every metric it returned."""

    __tablename__ = "runs"
    __table_args__ = (Index("ix_runs_evaluation", "evaluation_id"),
                      UniqueConstraint("evaluation_id", "run_index", name="uq_run_index"))

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    evaluation_id: Mapped[int] = mapped_column(ForeignKey("evaluations.id", ondelete="CASCADE"))
    batch_id: Mapped[int] = mapped_column(ForeignKey("batches.id", ondelete="CASCADE"))
    run_index: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    value: Mapped[float] = mapped_column(Float)
    metrics: Mapped[dict[str, Any]]


class SolutionRow(Base):
    """One outer-loop result ``(θ_j, z*_j)``."""

    __tablename__ = "solutions"
    __table_args__ = (UniqueConstraint("study_id", "outer", name="uq_solution_outer"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    outer: Mapped[int] = mapped_column(Integer)
    theta: Mapped[list[Any]]
    z: Mapped[list[Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class PolicyRow(Base):
    """One published policy version (the numpy artifact of ``ctxcore.Policy``)."""

    __tablename__ = "policies"
    __table_args__ = (UniqueConstraint("study_id", "version", name="uq_policy_version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    study_id: Mapped[str] = mapped_column(ForeignKey("studies.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(Integer)
    artifact: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
