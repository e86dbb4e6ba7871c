"""the console may ask a robot to replay a stored episode in its 3D view

A new robot command, `replay_episode` (server/api/routes/robots.py): the control process
fetches the episode and plays the follower, the leader and the proposal in its Viser view.
Command kinds are a checked VARCHAR, so the check is replaced; the column is untouched.

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-21 08:30:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = '0010'
down_revision: str | None = '0009'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

CHECK = 'ck_robot_commands_commandkind'
BEFORE = ('start_episode', 'stop_episode', 'take_over', 'release', 'load_policy', 'estop')
AFTER = (*BEFORE, 'replay_episode')


def _check(kinds: tuple[str, ...]) -> None:
    with op.batch_alter_table('robot_commands') as batch:
        batch.drop_constraint(op.f(CHECK), type_='check')
        batch.create_check_constraint(op.f(CHECK), "kind IN (" + ", ".join(
            f"'{k}'" for k in kinds) + ")")


def upgrade() -> None:
    _check(AFTER)


def downgrade() -> None:
    # Commands of the new kind cannot stay under the old check: they were one-off requests
    # to show an episode, and are dropped.
    op.execute("DELETE FROM robot_commands WHERE kind = 'replay_episode'")
    _check(BEFORE)
