"""Replay record: what else decides a trial, so that `merge-study replay` can re-run it (issue 16).

trials.tiebreak_seed (the seed of the robot's tie-break generator), trials.planner_budget_s (paper
mode's time budget per planner call; NULL in exact mode); ticks.planner_replayable (False: a budgeted
paper-mode call stopped at its deadline, so its result depends on wall time) and ticks.tiebreak_state
(the tie-break generator's state after such a call, so the replay can go on past it).

Revision ID: 0007
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | Sequence[str] | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("tiebreak_seed", sa.BigInteger(), nullable=True))
        batch.add_column(sa.Column("planner_budget_s", sa.Double(), nullable=True))
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("planner_replayable", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("tiebreak_state", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("tiebreak_state")
        batch.drop_column("planner_replayable")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("planner_budget_s")
        batch.drop_column("tiebreak_seed")
