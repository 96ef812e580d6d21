"""furthest milestone of episodes and evaluation trials

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14 10:00:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0003'
down_revision: str | None = '0002'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Nullable, no default: rows recorded before milestones were tracked stay NULL ("not tracked").
    with op.batch_alter_table('episodes', schema=None) as batch_op:
        batch_op.add_column(sa.Column('milestone', sa.Integer(), nullable=True))
    with op.batch_alter_table('evaluation_trials', schema=None) as batch_op:
        batch_op.add_column(sa.Column('milestone', sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('evaluation_trials', schema=None) as batch_op:
        batch_op.drop_column('milestone')
    with op.batch_alter_table('episodes', schema=None) as batch_op:
        batch_op.drop_column('milestone')
