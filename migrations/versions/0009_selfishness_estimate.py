"""Online estimate of the human's selfishness and adaptive conditions (issue 17): ticks.estimate_mean,
ticks.estimate (the posterior on the grid, JSON), ticks.estimate_updated, ticks.estimator_ms,
ticks.robot_alpha; trials.adaptive_rule; participants.human_alpha (a simulated participant's own alpha).

Revision ID: 0009
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | Sequence[str] | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("estimate_mean", sa.Double(), nullable=True))
        batch.add_column(sa.Column("estimate", sa.Text(), nullable=True))
        batch.add_column(sa.Column("estimate_updated", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("estimator_ms", sa.Double(), nullable=True))
        batch.add_column(sa.Column("robot_alpha", sa.Double(), nullable=True))
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("adaptive_rule", sa.String(length=16), nullable=True))
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("human_alpha", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("human_alpha")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("adaptive_rule")
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("robot_alpha")
        batch.drop_column("estimator_ms")
        batch.drop_column("estimate_updated")
        batch.drop_column("estimate")
        batch.drop_column("estimate_mean")
