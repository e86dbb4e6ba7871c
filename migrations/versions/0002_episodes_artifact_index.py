"""index episodes by their archive's hash

An upload retried with the same bytes is answered by finding the episode stored from them
(server/api/routes/episodes.py), without unpacking the archive again.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17 18:45:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = '0002'
down_revision: str | None = '0001'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index(op.f('ix_episodes_artifact_sha256'), 'episodes', ['artifact_sha256'],
                    unique=False)


def downgrade() -> None:
    op.drop_index(op.f('ix_episodes_artifact_sha256'), table_name='episodes')
