"""Screen-out: participants who do not meet the protocol's eligibility rules (issue 12).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa  # noqa: F401
from alembic import op  # noqa: F401

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    # No column is needed: participants.step (String(32)) holds "screened_out", participants.completion_code
    # the screened-out code, and the event log ("screened_out", with the unmet rule) says why and when.
    pass


def downgrade() -> None:
    pass
