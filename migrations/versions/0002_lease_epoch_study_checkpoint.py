"""lease epoch, one checkpoint per study, one run per (evaluation, run index)

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15 16:00:00.000000

* ``studies.lease_epoch``: the fencing token, incremented by every lease acquisition;
* ``checkpoints``: a study's latest driver checkpoint, once; filled from the checkpoint of each
  study's last told evaluation, then ``evaluations.checkpoint`` is dropped;
* ``UNIQUE(evaluation_id, run_index)`` on ``runs`` (duplicates, if any, keep their first row).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0002'
down_revision: str | None = '0001'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_evaluations = sa.table('evaluations', sa.column('id', sa.Integer()),
                        sa.column('study_id', sa.String()), sa.column('seq', sa.Integer()),
                        sa.column('status', sa.String()), sa.column('checkpoint', sa.JSON()))
_checkpoints = sa.table('checkpoints', sa.column('study_id', sa.String()),
                        sa.column('evaluation_id', sa.Integer()),
                        sa.column('checkpoint', sa.JSON()),
                        sa.column('updated_at', sa.DateTime(timezone=True)))
_runs = sa.table('runs', sa.column('id', sa.Integer()), sa.column('evaluation_id', sa.Integer()),
                 sa.column('run_index', sa.Integer()))


def upgrade() -> None:
    """Apply this revision."""

    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.add_column(sa.Column('lease_epoch', sa.Integer(), server_default='0',
                                      nullable=False))

    op.create_table('checkpoints',
    sa.Column('study_id', sa.String(length=36), nullable=False),
    sa.Column('evaluation_id', sa.Integer(), nullable=False),
    sa.Column('checkpoint', sa.JSON(), nullable=False),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['study_id'], ['studies.id'], ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('study_id')
    )
    # the checkpoint of each study's last told evaluation that has one
    bind = op.get_bind()
    told = _evaluations.c.status.in_(('done', 'failed')) & _evaluations.c.checkpoint.isnot(None)
    last = (sa.select(_evaluations.c.study_id, sa.func.max(_evaluations.c.seq).label('seq'))
            .where(told).group_by(_evaluations.c.study_id).subquery())
    rows = bind.execute(sa.select(_evaluations.c.study_id, _evaluations.c.id,
                                  _evaluations.c.checkpoint)
                        .join(last, (last.c.study_id == _evaluations.c.study_id)
                              & (last.c.seq == _evaluations.c.seq))
                        .where(told)).all()
    for study_id, evaluation_id, checkpoint in rows:
        bind.execute(_checkpoints.insert().values(study_id=study_id, evaluation_id=evaluation_id,
                                                  checkpoint=checkpoint,
                                                  updated_at=sa.func.current_timestamp()))
    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.drop_column('checkpoint')

    first = (sa.select(sa.func.min(_runs.c.id))
             .group_by(_runs.c.evaluation_id, _runs.c.run_index).scalar_subquery())
    bind.execute(_runs.delete().where(_runs.c.id.notin_(first)))
    with op.batch_alter_table('runs', schema=None) as batch_op:
        batch_op.create_unique_constraint('uq_run_index', ['evaluation_id', 'run_index'])


def downgrade() -> None:
    """Revert this revision (the checkpoint goes back to the evaluation it was told with)."""

    with op.batch_alter_table('runs', schema=None) as batch_op:
        batch_op.drop_constraint('uq_run_index', type_='unique')

    with op.batch_alter_table('evaluations', schema=None) as batch_op:
        batch_op.add_column(sa.Column('checkpoint', sa.JSON(), nullable=True))
    bind = op.get_bind()
    for evaluation_id, checkpoint in bind.execute(
            sa.select(_checkpoints.c.evaluation_id, _checkpoints.c.checkpoint)).all():
        bind.execute(_evaluations.update().where(_evaluations.c.id == evaluation_id)
                     .values(checkpoint=checkpoint))
    op.drop_table('checkpoints')

    with op.batch_alter_table('studies', schema=None) as batch_op:
        batch_op.drop_column('lease_epoch')
