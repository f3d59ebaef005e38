"""Alembic migrations against the ORM models, on SQLite and PostgreSQL: no drift, and 0002's data
move (one checkpoint per study, one run per (evaluation, run index)) up and down."""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from service_fixtures import db_url, pg_url  # noqa: F401
from sqlalchemy import JSON, Integer, String, column, create_engine, inspect, select, table

from services.api.db import downgrade, upgrade
from services.api.models import Base


@pytest.mark.timeout(120)
def test_models_and_migrations_agree(db_url: str) -> None:  # noqa: F811
    """``upgrade head`` makes exactly the schema of the models (``alembic check``'s comparison:
    tables, columns, types, nullability, indexes, unique constraints, foreign keys)."""
    upgrade(db_url)
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            diff = compare_metadata(ctx, Base.metadata)
    finally:
        engine.dispose()
    assert diff == []


_studies = table("studies", column("id", String), column("name", String), column("spec", JSON),
                 column("status", String), column("evaluations_done", Integer),
                 column("simulations_done", Integer), column("policy_version", Integer),
                 column("current_outer", Integer), column("current_inner", Integer),
                 column("created_at"), column("updated_at"))
_evals = table("evaluations", column("id", Integer), column("study_id", String),
               column("seq", Integer), column("outer", Integer), column("inner", Integer),
               column("kind", String), column("z", JSON), column("theta", JSON),
               column("seeds", JSON), column("status", String), column("checkpoint", JSON),
               column("started_at"))
_batches = table("batches", column("id", Integer), column("evaluation_id", Integer),
                 column("batch_index", Integer), column("seeds", JSON), column("status", String),
                 column("attempts", Integer))
_runs = table("runs", column("id", Integer), column("evaluation_id", Integer),
              column("batch_id", Integer), column("run_index", Integer), column("seed", Integer),
              column("value"), column("metrics", JSON))
_checkpoints = table("checkpoints", column("study_id", String), column("evaluation_id", Integer),
                     column("checkpoint", JSON))


@pytest.mark.timeout(120)
def test_0002_moves_the_last_checkpoint_and_back(db_url: str) -> None:  # noqa: F811
    import datetime as dt

    upgrade(db_url, "0001")
    now = dt.datetime.now(dt.UTC)
    engine = create_engine(db_url)
    try:
        with engine.begin() as conn:
            conn.execute(_studies.insert().values(
                id="s1", name="s", spec={}, status="running", evaluations_done=3,
                simulations_done=0, policy_version=0, current_outer=0, current_inner=3,
                created_at=now, updated_at=now))
            for i, (status, cp) in enumerate([("done", {"n": 0}), ("failed", {"n": 1}),
                                              ("done", {"n": 2}), ("running", None)]):
                conn.execute(_evals.insert().values(
                    id=i + 1, study_id="s1", seq=i, outer=0, inner=i, kind="sobol", z=[0.1],
                    theta=[0.2], seeds=[1], status=status, checkpoint=cp, started_at=now))
            conn.execute(_batches.insert().values(id=1, evaluation_id=1, batch_index=0,
                                                  seeds=[1], status="done", attempts=1))
            for rid in (1, 2):  # a duplicated run: 0002 keeps the first
                conn.execute(_runs.insert().values(id=rid, evaluation_id=1, batch_id=1,
                                                   run_index=0, seed=1, value=float(rid),
                                                   metrics={}))
        upgrade(db_url)
        with engine.connect() as conn:
            assert conn.execute(select(_checkpoints)).all() == [("s1", 3, {"n": 2})]
            assert conn.execute(select(_runs.c.id)).scalars().all() == [1]
        assert "checkpoint" not in {c["name"] for c in inspect(engine).get_columns("evaluations")}
        downgrade(db_url, "0001")
        with engine.connect() as conn:
            got = conn.execute(select(_evals.c.id, _evals.c.checkpoint).order_by(_evals.c.id))
            # the kept checkpoint is back on its evaluation; the older ones were dropped
            assert got.all() == [(1, None), (2, None), (3, {"n": 2}), (4, None)]
        assert "checkpoints" not in inspect(engine).get_table_names()
    finally:
        engine.dispose()
