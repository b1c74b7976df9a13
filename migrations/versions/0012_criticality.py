"""Criticality measures per trial (trials.min_ttc_s, min_time_headway_s, pet_s, min_lateral_gap_m,
min_longitudinal_gap_m, max_drac_mps2; server/sim/criticality.py) and the safety layer's proper
response per tick (ticks.safety_response) (issue 22).

Trials stored before keep NULL measures; `merge-study criticality --db URL` computes them from their
stored ticks.

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-19
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | Sequence[str] | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

MEASURES = ("min_ttc_s", "min_time_headway_s", "pet_s", "min_lateral_gap_m", "min_longitudinal_gap_m",
            "max_drac_mps2")


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        for name in MEASURES:
            batch.add_column(sa.Column(name, sa.Double(), nullable=True))
    with op.batch_alter_table("ticks") as batch:
        batch.add_column(sa.Column("safety_response", sa.String(length=32), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("ticks") as batch:
        batch.drop_column("safety_response")
    with op.batch_alter_table("trials") as batch:
        for name in reversed(MEASURES):
            batch.drop_column(name)
