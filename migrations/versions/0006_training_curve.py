"""a training job's curve, reported by its worker as structured points

Heartbeats carry the curve's new points (step, total, loss, validation loss, seconds
since training started); the console plots them and shows the rate and the time left.
Before, the console parsed the loss out of the log text, with a pattern the worker's lines
did not match ("no data" beside `step 1/3000 loss 1.16689`).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-20 23:50:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0006'
down_revision: str | None = '0005'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('training_jobs') as batch:
        batch.add_column(sa.Column('curve', sa.JSON(), nullable=False,
                                   server_default=sa.text("'[]'")))


def downgrade() -> None:
    with op.batch_alter_table('training_jobs') as batch:
        batch.drop_column('curve')
