"""rounds that run themselves: a round's episodes, its robot and its training

A round given a number of episodes and a robot starts them one after another and closes
when it holds them; its training is enqueued from the session's training plan (preset by
name, continual or batched) and recorded on the round (server/rounds.py). Rounds and
sessions from before have none of these and are run by hand, as they were.

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-21 03:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0008'
down_revision: str | None = '0007'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table('teaching_sessions') as batch:
        batch.add_column(sa.Column('training', sa.JSON(), nullable=True))
    with op.batch_alter_table('rounds') as batch:
        batch.add_column(sa.Column('target_episodes', sa.Integer(), nullable=True))
        batch.add_column(sa.Column('robot_id', sa.String(length=36), nullable=True))
        batch.add_column(sa.Column('training_job_id', sa.String(length=36), nullable=True))
        batch.create_foreign_key('fk_rounds_robot_id_robots', 'robots', ['robot_id'], ['id'],
                                 ondelete='SET NULL')
        batch.create_foreign_key('fk_rounds_training_job_id_training_jobs', 'training_jobs',
                                 ['training_job_id'], ['id'], ondelete='SET NULL')


def downgrade() -> None:
    with op.batch_alter_table('rounds') as batch:
        batch.drop_constraint('fk_rounds_training_job_id_training_jobs', type_='foreignkey')
        batch.drop_constraint('fk_rounds_robot_id_robots', type_='foreignkey')
        batch.drop_column('training_job_id')
        batch.drop_column('robot_id')
        batch.drop_column('target_episodes')
    with op.batch_alter_table('teaching_sessions') as batch:
        batch.drop_column('training')
