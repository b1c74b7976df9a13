"""Human partners (issue 29): who drove the other car of each trial ("robot", "human": another
participant, "fallback": the robot after the lobby's timeout), the partner's participant id, the
second participant's link to the pair's drive (whose ticks hold both participants' keys:
ticks.partner_keys), the ticks at which a participant left a pair's drive, the lobby's wait; and the
participant's partner kind in a design with partners between participants. Rows stored before are
robot trials ("robot"), the rest NULL.

Revision ID: 0017
Revises: 0016
Create Date: 2026-12-23
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0017"
down_revision: str | Sequence[str] | None = "0016"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("partner", sa.String(length=16), nullable=True))
        batch.create_check_constraint(op.f("ck_participants_partner"), "partner IS NULL OR partner IN ('robot', 'human')")
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("partner", sa.String(length=16), nullable=False, server_default="robot"))
        batch.add_column(sa.Column("partner_participant_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("drive_trial_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("partner_left_tick", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("left_tick", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("lobby_wait_s", sa.Double(), nullable=True))
        batch.create_check_constraint(op.f("ck_trials_partner"), "partner IN ('robot', 'human', 'fallback')")
        batch.create_foreign_key(op.f("fk_trials_drive_trial_id_trials"), "trials", ["drive_trial_id"], ["id"],
                                 ondelete="SET NULL")
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("partner_keys", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("partner_keys")
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint(op.f("fk_trials_drive_trial_id_trials"), type_="foreignkey")
        batch.drop_constraint(op.f("ck_trials_partner"), type_="check")
        for column in ("lobby_wait_s", "left_tick", "partner_left_tick", "drive_trial_id", "partner_participant_id",
                       "partner"):
            batch.drop_column(column)
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(op.f("ck_participants_partner"), type_="check")
        batch.drop_column("partner")
