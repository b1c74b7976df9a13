"""Several server nodes on one PostgreSQL (issue 15): node heartbeats, the node of each trial, the
admin login attempts and the live-session registry shared by all nodes.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | Sequence[str] | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "nodes",
        sa.Column("id", sa.String(length=64), nullable=False),
        sa.Column("host", sa.String(length=255), nullable=False),
        sa.Column("pid", sa.Integer(), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_nodes")),
    )
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("node_id", sa.String(length=64), nullable=True))
        batch.create_index(batch.f("ix_trials_node_id"), ["node_id"])
    op.create_table(
        "login_attempts",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_login_attempts")),
    )
    op.create_index(op.f("ix_login_attempts_key"), "login_attempts", ["key"])
    op.create_table(
        "live_sessions",
        sa.Column("participant_id", sa.Integer(), nullable=False),
        sa.Column("node_id", sa.String(length=64), nullable=False),
        sa.Column("trial_id", sa.Integer(), nullable=False),
        sa.Column("public_id", sa.String(length=32), nullable=False),
        sa.Column("state", sa.String(length=16), nullable=False),
        sa.Column("connected", sa.Boolean(), nullable=False),
        sa.Column("spectators", sa.Integer(), nullable=False),
        sa.Column("tick", sa.Integer(), nullable=True),
        sa.Column("t_s", sa.Double(), nullable=True),
        sa.Column("lateness_last_ms", sa.Double(), nullable=True),
        sa.Column("lateness_mean_ms", sa.Double(), nullable=True),
        sa.Column("lateness_max_ms", sa.Double(), nullable=True),
        sa.Column("lateness_samples", sa.Integer(), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"],
                                name=op.f("fk_live_sessions_participant_id_participants")),
        sa.ForeignKeyConstraint(["trial_id"], ["trials.id"], name=op.f("fk_live_sessions_trial_id_trials")),
        sa.PrimaryKeyConstraint("participant_id", name=op.f("pk_live_sessions")),
    )
    op.create_index(op.f("ix_live_sessions_node_id"), "live_sessions", ["node_id"])


def downgrade() -> None:
    op.drop_index(op.f("ix_live_sessions_node_id"), table_name="live_sessions")
    op.drop_table("live_sessions")
    op.drop_index(op.f("ix_login_attempts_key"), table_name="login_attempts")
    op.drop_table("login_attempts")
    with op.batch_alter_table("trials") as batch:
        batch.drop_index(batch.f("ix_trials_node_id"))
        batch.drop_column("node_id")
    op.drop_table("nodes")
