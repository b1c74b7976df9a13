"""Participants' rights, quotas, the client's measurements and the experimenter's pilot (issue 16 B):
participants.pilot / withdrawn_at / data_deleted_at, the client_measurements table, and the append-only
deletions audit table, whose UPDATE and DELETE are refused by triggers on SQLite and PostgreSQL.

Revision ID: 0008
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | Sequence[str] | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_REFUSED = "deletions is an append-only audit table"


def upgrade() -> None:
    with op.batch_alter_table("participants") as batch:
        batch.add_column(sa.Column("pilot", sa.Boolean(), nullable=False, server_default=sa.false()))
        batch.add_column(sa.Column("withdrawn_at", sa.DateTime(timezone=True), nullable=True))
        batch.add_column(sa.Column("data_deleted_at", sa.DateTime(timezone=True), nullable=True))
    op.create_table(
        "client_measurements",
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("received_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("user_agent", sa.String(length=512), nullable=False),
        sa.Column("viewport_w", sa.Integer(), nullable=False),
        sa.Column("viewport_h", sa.Integer(), nullable=False),
        sa.Column("device_pixel_ratio", sa.Double(), nullable=False),
        sa.Column("tz_offset_min", sa.Integer(), nullable=False),
        sa.Column("keyboard_used", sa.Boolean(), nullable=False),
        sa.Column("touch_only", sa.Boolean(), nullable=False),
        sa.Column("frames", sa.Integer(), nullable=False),
        sa.Column("fps_median", sa.Double(), nullable=True),
        sa.Column("fps_p5", sa.Double(), nullable=True),
        sa.Column("frame_gaps", sa.Integer(), nullable=False),
        sa.Column("max_frame_gap_ms", sa.Double(), nullable=True),
        sa.Column("rtt_median_ms", sa.Double(), nullable=True),
        sa.Column("rtt_max_ms", sa.Double(), nullable=True),
        sa.Column("rtt_samples", sa.Integer(), nullable=False),
        sa.Column("blur_count", sa.Integer(), nullable=False),
        sa.Column("blur_s", sa.Double(), nullable=False),
        sa.Column("hidden_s", sa.Double(), nullable=False),
        sa.Column("focus_events", sa.Text(), nullable=False),
        sa.ForeignKeyConstraint(["trial_id"], ["trials.id"], name=op.f("fk_client_measurements_trial_id_trials")),
        sa.PrimaryKeyConstraint("trial_id", name=op.f("pk_client_measurements")),
    )
    op.create_table(
        "deletions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("study_id", sa.Integer(), nullable=False),
        sa.Column("participant_public_id", sa.String(length=32), nullable=False),
        sa.Column("kind", sa.String(length=16), nullable=False),
        sa.Column("actor", sa.String(length=100), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("trials_deleted", sa.Integer(), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"], name=op.f("fk_deletions_study_id_studies")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_deletions")),
    )
    op.create_index(op.f("ix_deletions_study_id"), "deletions", ["study_id"])
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"""CREATE FUNCTION deletions_append_only() RETURNS trigger AS $$
            BEGIN RAISE EXCEPTION '{_REFUSED}'; END; $$ LANGUAGE plpgsql""")
        op.execute("CREATE TRIGGER deletions_append_only BEFORE UPDATE OR DELETE OR TRUNCATE ON deletions "
                   "FOR EACH STATEMENT EXECUTE FUNCTION deletions_append_only()")
    else:
        for verb in ("UPDATE", "DELETE"):
            op.execute(f"CREATE TRIGGER deletions_no_{verb.lower()} BEFORE {verb} ON deletions "
                       f"BEGIN SELECT RAISE(ABORT, '{_REFUSED}'); END")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER deletions_append_only ON deletions")
        op.execute("DROP FUNCTION deletions_append_only()")
    else:
        op.execute("DROP TRIGGER deletions_no_update")
        op.execute("DROP TRIGGER deletions_no_delete")
    op.drop_index(op.f("ix_deletions_study_id"), table_name="deletions")
    op.drop_table("deletions")
    op.drop_table("client_measurements")
    with op.batch_alter_table("participants") as batch:
        batch.drop_column("data_deleted_at")
        batch.drop_column("withdrawn_at")
        batch.drop_column("pilot")
