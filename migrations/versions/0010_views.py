"""Views: trials.view (the view each trial was driven in) and participants.view (a participant's view in
a design with the view between participants) (issue 18).

Revision ID: 0010
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | Sequence[str] | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

VIEWS = "('top-down', 'first-person')"


def upgrade() -> None:
    # Every trial stored before views existed was driven top-down: the server default says so.
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("view", sa.String(length=16), nullable=False, server_default="top-down"))
        batch.create_check_constraint(op.f("ck_trials_view"), f"view IN {VIEWS}")
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("view", sa.String(length=16), nullable=True))
        batch.create_check_constraint(op.f("ck_participants_view"), f"view IS NULL OR view IN {VIEWS}")


def downgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(op.f("ck_participants_view"), type_="check")
        batch.drop_column("view")
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint(op.f("ck_trials_view"), type_="check")
        batch.drop_column("view")
