"""each robot's key for signing its 3D view's operator logins

The server signs short-lived view tokens for an operator's console with the robot's key,
which the control process gets when it registers and checks tokens with, offline
(contract/view_token.py). Robots registered before this get a key when they register
again (every control process does when it starts).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-21 02:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0007'
down_revision: str | None = '0006'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('robots') as batch:
        batch.add_column(sa.Column('view_key', sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('robots') as batch:
        batch.drop_column('view_key')
