"""a hardware robot's round waits for the operator to confirm the scene is reset; a round
knows who started it

A round that runs itself on a real robot does not start its next episode when one is
stored: nothing resets the scene but a person, who says so in the console (server/rounds.py).
Until then the round is marked as waiting. The episodes a round starts by itself are
recorded under the person who started the round (rounds from before have none).

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-21 05:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0009'
down_revision: str | None = '0008'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('rounds') as batch:
        batch.add_column(sa.Column('awaiting_reset', sa.Boolean(), nullable=False,
                                   server_default=sa.false()))
        batch.add_column(sa.Column('created_by', sa.String(length=128), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('rounds') as batch:
        batch.drop_column('created_by')
        batch.drop_column('awaiting_reset')
