"""protocol ``dagger``: an experiment's protocol may be the simulator's oracle arm

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-24 10:00:00.000000
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op


revision: str = '0007'
down_revision: str | None = '0006'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_BEFORE = ('rac', 'hg_dagger', 'batched_demos')
_AFTER = (*_BEFORE, 'dagger')


def _check(values: tuple[str, ...]) -> str:
    return "protocol IN (" + ", ".join(f"'{v}'" for v in values) + ")"


def _replace_check(values: tuple[str, ...]) -> None:
    # The column's CHECK is the string enum's (storage.models.str_enum), named by the naming
    # convention; op.f keeps the name as it is. SQLite rebuilds the table (batch mode).
    with op.batch_alter_table('experiments', schema=None) as batch_op:
        batch_op.drop_constraint(op.f('ck_experiments_protocol'), type_='check')
        batch_op.create_check_constraint(op.f('ck_experiments_protocol'), _check(values))


def upgrade() -> None:
    _replace_check(_AFTER)


def downgrade() -> None:
    # refuses (the CHECK fails) while an experiment of protocol dagger exists
    _replace_check(_BEFORE)
