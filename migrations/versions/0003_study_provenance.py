"""Study provenance: the package version and git commit recorded with every study (issue 12).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

Two nullable columns on studies: software_version (the package version, e.g. 0.1.0) and
software_commit (the git commit when the server ran from a checkout). Studies created before this
migration keep NULL in both: which code created them is not known. batch_alter_table lets SQLite
drop the columns again on downgrade.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.add_column(sa.Column("software_version", sa.String(length=64), nullable=True))
        batch.add_column(sa.Column("software_commit", sa.String(length=64), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("studies") as batch:
        batch.drop_column("software_commit")
        batch.drop_column("software_version")
