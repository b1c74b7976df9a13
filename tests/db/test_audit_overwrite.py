"""The deletions audit cannot be rewritten by an insert either (issue 23): SQLite's INSERT OR REPLACE
deletes the conflicting row without firing a DELETE trigger, and an upsert (ON CONFLICT) rewrites or
swallows a row. Migration 0011's BEFORE INSERT trigger refuses every insert of an existing id, on
SQLite and on a real PostgreSQL, via raw SQL on a migrated database; the row stays as it was, a new
row is still appended, and the migration's downgrade removes exactly that trigger."""

from __future__ import annotations

import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

_COLUMNS = "id, at, study_id, participant_public_id, kind, actor, reason, trials_deleted"
_NEW = "({id}, CURRENT_TIMESTAMP, {study}, 'forged', 'experimenter', 'mallory', 'rewritten', 99)"

SQLITE_OVERWRITES = [
    f"INSERT OR REPLACE INTO deletions ({_COLUMNS}) VALUES {_NEW}",
    f"REPLACE INTO deletions ({_COLUMNS}) VALUES {_NEW}",
    f"INSERT OR IGNORE INTO deletions ({_COLUMNS}) VALUES {_NEW}",
    f"INSERT INTO deletions ({_COLUMNS}) VALUES {_NEW} ON CONFLICT (id) DO UPDATE SET reason = excluded.reason, "
    "actor = excluded.actor",
    f"INSERT INTO deletions ({_COLUMNS}) VALUES {_NEW} ON CONFLICT DO NOTHING",
    # the conflict resolution of a whole statement, from a SELECT
    f"INSERT OR REPLACE INTO deletions ({_COLUMNS}) SELECT id, at, study_id, 'forged', kind, actor, 'rewritten', "
    "trials_deleted FROM deletions",
]
POSTGRES_OVERWRITES = [
    f"INSERT INTO deletions ({_COLUMNS}) VALUES {_NEW} ON CONFLICT (id) DO UPDATE SET reason = excluded.reason, "
    "actor = excluded.actor",
    f"INSERT INTO deletions ({_COLUMNS}) VALUES {_NEW} ON CONFLICT ON CONSTRAINT pk_deletions DO UPDATE "
    "SET trials_deleted = 0",
    f"INSERT INTO deletions ({_COLUMNS}) VALUES {_NEW} ON CONFLICT DO NOTHING",
    f"INSERT INTO deletions ({_COLUMNS}) SELECT id, at, study_id, 'forged', kind, actor, 'rewritten', trials_deleted "
    "FROM deletions ON CONFLICT (id) DO UPDATE SET reason = excluded.reason",
]


def _rows(db) -> list[tuple]:
    with db.engine.connect() as conn:
        return [tuple(r) for r in conn.execute(text(f"SELECT {_COLUMNS} FROM deletions ORDER BY id"))]


def _audit_row(db, study_id: int) -> tuple[int, list[tuple]]:
    """One audit row, its id the database's (as the app stores them): (its id, every row)."""
    with db.engine.begin() as conn:
        conn.execute(text("INSERT INTO deletions (at, study_id, participant_public_id, kind, actor, reason, "
                          "trials_deleted) VALUES (CURRENT_TIMESTAMP, :study, 'abc', 'withdrawal', 'participant', "
                          "'asked to', 3)"), {"study": study_id})
    rows = _rows(db)
    return rows[0][0], rows


def test_no_insert_rewrites_or_swallows_an_audit_row(db, study_ids):
    study_id, _ = study_ids
    row_id, before = _audit_row(db, study_id)
    assert len(before) == 1
    statements = POSTGRES_OVERWRITES if db.engine.dialect.name == "postgresql" else SQLITE_OVERWRITES
    for statement in statements:
        with pytest.raises(DBAPIError, match="append-only"):
            with db.engine.begin() as conn:
                conn.execute(text(statement.format(study=study_id, id=row_id)))
        assert _rows(db) == before, statement
    # a new row is still appended, with an id of the database's or one of its own
    with db.engine.begin() as conn:
        conn.execute(text("INSERT INTO deletions (at, study_id, participant_public_id, kind, actor, reason, "
                          "trials_deleted) VALUES (CURRENT_TIMESTAMP, :study, 'def', 'experimenter', 'bob', "
                          "'by email', 0)"), {"study": study_id})
        conn.execute(text(f"INSERT INTO deletions ({_COLUMNS}) VALUES (1000, CURRENT_TIMESTAMP, :study, 'ghi', "
                          "'experimenter', 'bob', '', 0)"), {"study": study_id})
    after = _rows(db)
    assert after[0] == before[0] and [r[3] for r in after] == ["abc", "def", "ghi"]


def test_the_downgrade_removes_only_the_insert_trigger(db, study_ids):
    study_id, _ = study_ids
    row_id, before = _audit_row(db, study_id)
    db.downgrade("0010")
    try:
        if db.engine.dialect.name == "sqlite":  # what issue 23 found: REPLACE rewrote the row
            with db.engine.begin() as conn:
                conn.execute(text(SQLITE_OVERWRITES[0].format(study=study_id, id=row_id)))
            assert _rows(db) != before and _rows(db)[0][3] == "forged"
        else:  # ON CONFLICT DO NOTHING swallowed the insert without a word
            with db.engine.begin() as conn:
                conn.execute(text(POSTGRES_OVERWRITES[2].format(study=study_id, id=row_id)))
            assert _rows(db) == before
        # 0008's triggers are still there
        with pytest.raises(DBAPIError, match="append-only"):
            with db.engine.begin() as conn:
                conn.execute(text("DELETE FROM deletions"))
    finally:
        db.upgrade()
    kept = _rows(db)
    with pytest.raises(DBAPIError, match="append-only"):
        with db.engine.begin() as conn:
            do_nothing = SQLITE_OVERWRITES[4] if db.engine.dialect.name == "sqlite" else POSTGRES_OVERWRITES[2]
            conn.execute(text(do_nothing.format(study=study_id, id=row_id)))
    assert _rows(db) == kept
