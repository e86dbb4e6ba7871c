"""leases that belong to someone: a running job's lease token hash and its holder

A claim issues a random lease token bound to the claiming credential; heartbeats,
completions and failures carry it (server/queue.py). Jobs running when this applies have
no lease recorded: their holders' next report is refused, and the job goes back to the
queue when its lease expires.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 23:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0003'
down_revision: str | None = '0002'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('training_jobs') as batch:
        batch.add_column(sa.Column('lease_token_hash', sa.String(length=64), nullable=True))
        batch.add_column(sa.Column('lease_holder', sa.String(length=36), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('training_jobs') as batch:
        batch.drop_column('lease_holder')
        batch.drop_column('lease_token_hash')
