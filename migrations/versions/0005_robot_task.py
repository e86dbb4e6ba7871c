"""the task a robot's control process runs, registered with it

A session whose task differs from the robot's is refused when an episode starts
(server/api/routes/robots.py); before, a "kitchen" session on the pick robot recorded pick
episodes without a word. Robots registered before this have no task until they register
again (every control process does when it starts).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 23:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0005'
down_revision: str | None = '0004'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('robots') as batch:
        batch.add_column(sa.Column('task', sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('robots') as batch:
        batch.drop_column('task')
