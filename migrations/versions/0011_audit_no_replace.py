"""The deletions audit is append-only against REPLACE and ON CONFLICT too; the live registry carries
each drive's missed ticks and storage backlog, for the dashboard's node load (issue 23).

Migration 0008's triggers refuse UPDATE and DELETE on ``deletions``, but SQLite's ``INSERT OR REPLACE``
(and ``REPLACE INTO``) removes the row it conflicts with without firing a DELETE trigger (SQLite fires
those for REPLACE only with ``recursive_triggers`` on), so it rewrote an audit row. A BEFORE INSERT
trigger now refuses any insert whose ``id`` (the table's one unique key) already exists: that covers
``INSERT OR REPLACE``, ``REPLACE``, ``INSERT OR IGNORE`` and ``INSERT ... ON CONFLICT DO UPDATE / DO
NOTHING`` alike, on both backends. On PostgreSQL ``ON CONFLICT DO UPDATE`` already fired 0008's
statement-level UPDATE trigger; the row trigger here refuses ``DO NOTHING`` as well, so the same
statement is refused with the same message on either backend. A new row (a new id) is appended as before.

``live_sessions.lateness_missed`` (of the drive's recent ticks, those that started a whole tick or more
late) and ``live_sessions.store_backlog`` (its worker's ticks not stored yet) let every node's dashboard
say when another node is overloaded (server/runtime/nodes.py).

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-19
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | Sequence[str] | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_REFUSED = "deletions is an append-only audit table: a row with this id exists"


def upgrade() -> None:
    with op.batch_alter_table("live_sessions") as batch:
        batch.add_column(sa.Column("lateness_missed", sa.Integer(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("store_backlog", sa.Integer(), nullable=False, server_default="0"))
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"""CREATE FUNCTION deletions_no_overwrite() RETURNS trigger AS $$
            BEGIN
                IF EXISTS (SELECT 1 FROM deletions WHERE id = NEW.id) THEN
                    RAISE EXCEPTION '{_REFUSED}';
                END IF;
                RETURN NEW;
            END; $$ LANGUAGE plpgsql""")
        op.execute("CREATE TRIGGER deletions_no_overwrite BEFORE INSERT ON deletions "
                   "FOR EACH ROW EXECUTE FUNCTION deletions_no_overwrite()")
    else:
        # NEW.id is NULL (SQLite: -1) when the id is left to the database: nothing exists with it.
        op.execute("CREATE TRIGGER deletions_no_overwrite BEFORE INSERT ON deletions "
                   "WHEN EXISTS (SELECT 1 FROM deletions WHERE id = NEW.id) "
                   f"BEGIN SELECT RAISE(ABORT, '{_REFUSED}'); END")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER deletions_no_overwrite ON deletions")
        op.execute("DROP FUNCTION deletions_no_overwrite()")
    else:
        op.execute("DROP TRIGGER deletions_no_overwrite")
    with op.batch_alter_table("live_sessions") as batch:
        batch.drop_column("store_backlog")
        batch.drop_column("lateness_missed")
