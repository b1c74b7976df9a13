"""Immersive VR as a view ('vr' in trials.view and participants.view) and the first-person view's glances
over the shoulder in the client measurements (issue 24).

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-19
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0013"
down_revision: str | Sequence[str] | None = "0012"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OLD_VIEWS = "('top-down', 'first-person')"
NEW_VIEWS = "('top-down', 'first-person', 'vr')"


def _views(values: str) -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_constraint(op.f("ck_trials_view"), type_="check")
        batch.create_check_constraint(op.f("ck_trials_view"), f"view IN {values}")
    with op.batch_alter_table("participants") as batch:
        batch.drop_constraint(op.f("ck_participants_view"), type_="check")
        batch.create_check_constraint(op.f("ck_participants_view"), f"view IS NULL OR view IN {values}")


def upgrade() -> None:
    _views(NEW_VIEWS)
    with op.batch_alter_table("client_measurements") as batch:
        # null: a drive without glances on a key (top-down, or a protocol without them), or stored before
        batch.add_column(sa.Column("glances", sa.Integer(), nullable=True))
        batch.add_column(sa.Column("glance_s", sa.Double(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("client_measurements") as batch:
        batch.drop_column("glance_s")
        batch.drop_column("glances")
    # a VR trial would break the old constraint: downgrading refuses while there is one
    bind = op.get_bind()
    n = bind.execute(sa.text("SELECT count(*) FROM trials WHERE view = 'vr'")).scalar()
    m = bind.execute(sa.text("SELECT count(*) FROM participants WHERE view = 'vr'")).scalar()
    if n or m:
        raise RuntimeError(f"{n} trials and {m} participants are in the view 'vr': downgrading would lose it")
    _views(OLD_VIEWS)
