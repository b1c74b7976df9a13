"""Safety layer: trials.safety, trials.collision_cause, ticks.safety_override, ticks.safety_rejected (issue 11).

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("safety", sa.String(length=16), nullable=True))
        batch.add_column(sa.Column("collision_cause", sa.String(length=8), nullable=True))
        batch.create_check_constraint(
            op.f("ck_trials_collision_cause"), "collision_cause IS NULL OR collision_cause IN ('robot', 'human', 'both')")
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("safety_override", sa.Boolean(), nullable=True))
        batch.add_column(sa.Column("safety_rejected", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("safety_rejected")
        batch.drop_column("safety_override")
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint(op.f("ck_trials_collision_cause"), type_="check")
        batch.drop_column("collision_cause")
        batch.drop_column("safety")
