"""heatmap artifacts

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12 12:40:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0002'
down_revision: str | None = '0001'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table('heatmap_artifacts',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('experiment_id', sa.Integer(), nullable=False),
    sa.Column('round_id', sa.Integer(), nullable=False),
    sa.Column('tracker', sa.Enum('sim', 'sam2', name='heatmap_tracker', native_enum=False, create_constraint=True, length=32), nullable=False),
    sa.Column('params', sa.JSON(), nullable=False),
    sa.Column('path', sa.Text(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['experiment_id'], ['experiments.id'], name=op.f('fk_heatmap_artifacts_experiment_id_experiments'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['round_id'], ['rounds.id'], name=op.f('fk_heatmap_artifacts_round_id_rounds'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_heatmap_artifacts'))
    )
    with op.batch_alter_table('heatmap_artifacts', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_heatmap_artifacts_experiment_id'), ['experiment_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_heatmap_artifacts_round_id'), ['round_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('heatmap_artifacts', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_heatmap_artifacts_round_id'))
        batch_op.drop_index(batch_op.f('ix_heatmap_artifacts_experiment_id'))

    op.drop_table('heatmap_artifacts')
