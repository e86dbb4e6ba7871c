"""a demonstration is not an intervention: stored take-over segments lose the human run
that started an episode

Interventions count the take-overs of a policy (contract.episode.intervention_segments).
Episodes stored before counted a human run from the first step, a demonstration, as one,
so a warm-up round read "100 % intervened" and a demonstration "1 intervention".

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20 23:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = '0004'
down_revision: str | None = '0003'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

episodes = sa.table("episodes", sa.column("id", sa.String), sa.column("interventions", sa.JSON))


def upgrade() -> None:
    bind = op.get_bind()
    rows = bind.execute(sa.select(episodes.c.id, episodes.c.interventions)).all()
    for episode_id, segments in rows:
        kept = [s for s in segments or [] if s[0] > 0]
        if kept != (segments or []):
            bind.execute(episodes.update().where(episodes.c.id == episode_id)
                         .values(interventions=kept))


def downgrade() -> None:
    # The demonstrations' runs are not recorded here (their length is in steps.parquet);
    # going back leaves the take-overs as they are, which the older code reads fine.
    pass
