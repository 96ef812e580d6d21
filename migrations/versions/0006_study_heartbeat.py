"""a running study's heartbeat, so the supervisor page can tell running from stopped

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18 00:40:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op


revision: str = '0006'
down_revision: str | None = '0005'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # Nullable: reports written before heartbeats were kept have none (a study that is not complete
    # and never beat reads as stopped).
    with op.batch_alter_table('study_reports', schema=None) as batch_op:
        batch_op.add_column(sa.Column('heartbeat_at', sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('study_reports', schema=None) as batch_op:
        batch_op.drop_column('heartbeat_at')
