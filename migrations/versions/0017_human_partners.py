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


PARTNERS = "('robot', 'human')"
PARTNER_KINDS = "('robot', 'human', 'fallback')"


def upgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        _upgrade_sqlite()
        return
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("partner", sa.String(length=16), nullable=True))
        batch.create_check_constraint(op.f("ck_participants_partner"), f"partner IS NULL OR partner IN {PARTNERS}")
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("partner", sa.String(length=16), nullable=False, server_default="robot"))
        batch.add_column(sa.Column("partner_participant_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("drive_trial_id", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("partner_left_tick", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("left_tick", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("lobby_wait_s", sa.Double(), nullable=True))
        batch.create_check_constraint(op.f("ck_trials_partner"), f"partner IN {PARTNER_KINDS}")
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("partner_keys", sa.String(length=64), nullable=True))


def _upgrade_sqlite() -> None:
    """SQLite: each column added with its CHECK inline (ALTER TABLE ADD COLUMN takes one).
    A batch operation with a constraint would rebuild the table, and dropping the old `participants` or
    `trials` fails under the foreign keys the connection enforces as soon as any row points at it (every
    study with data)."""
    for sql in (
        "ALTER TABLE participants ADD COLUMN partner VARCHAR(16) "
        f"CONSTRAINT ck_participants_partner CHECK (partner IS NULL OR partner IN {PARTNERS})",
        "ALTER TABLE trials ADD COLUMN partner VARCHAR(16) DEFAULT 'robot' NOT NULL "
        f"CONSTRAINT ck_trials_partner CHECK (partner IN {PARTNER_KINDS})",
        "ALTER TABLE trials ADD COLUMN partner_participant_id INTEGER",
        "ALTER TABLE trials ADD COLUMN drive_trial_id INTEGER",
        "ALTER TABLE trials ADD COLUMN partner_left_tick INTEGER",
        "ALTER TABLE trials ADD COLUMN left_tick INTEGER",
        "ALTER TABLE trials ADD COLUMN lobby_wait_s DOUBLE",
        "ALTER TABLE ticks ADD COLUMN partner_keys VARCHAR(64)",
    ):
        op.execute(sql)


def downgrade() -> None:
    if op.get_bind().dialect.name == "sqlite":
        # ALTER TABLE DROP COLUMN (SQLite 3.35+) takes a column whose CHECK is its own: no rebuild either
        for table, column in (("ticks", "partner_keys"), ("trials", "lobby_wait_s"), ("trials", "left_tick"),
                              ("trials", "partner_left_tick"), ("trials", "drive_trial_id"),
                              ("trials", "partner_participant_id"), ("trials", "partner"),
                              ("participants", "partner")):
            op.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
        return
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("partner_keys")
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint(op.f("ck_trials_partner"), type_="check")
        for column in ("lobby_wait_s", "left_tick", "partner_left_tick", "drive_trial_id", "partner_participant_id",
                       "partner"):
            batch.drop_column(column)
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(op.f("ck_participants_partner"), type_="check")
        batch.drop_column("partner")
