"""the console may mark the end of a take-over's recovery

A new robot command, `mark_correction`: in a take-over, the person has undone the policy's
mistake and now carries on with the task (contract.episode.Segment); the control process
presses the handle's button for it. Command kinds are a checked VARCHAR, so the check is
replaced; the column is untouched.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-21 15:10:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = '0011'
down_revision: str | None = '0010'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

CHECK = 'ck_robot_commands_commandkind'
BEFORE = ('start_episode', 'stop_episode', 'take_over', 'release', 'load_policy', 'estop',
          'replay_episode')
AFTER = (*BEFORE, 'mark_correction')


def _check(kinds: tuple[str, ...]) -> None:
    with op.batch_alter_table('robot_commands') as batch:
        batch.drop_constraint(op.f(CHECK), type_='check')
        batch.create_check_constraint(op.f(CHECK), "kind IN (" + ", ".join(
            f"'{k}'" for k in kinds) + ")")


def upgrade() -> None:
    _check(AFTER)


def downgrade() -> None:
    # A mark is a one-off press for a take-over long over: dropped with the kind.
    op.execute("DELETE FROM robot_commands WHERE kind = 'mark_correction'")
    _check(BEFORE)
