"""The newest migration on a database that holds a study: down to the revision before it and up again,
on SQLite and PostgreSQL, with every row kept.

On SQLite a migration that adds a constraint by a batch rebuild drops the old table, which the
connection's enforced foreign keys refuse as soon as any row points at it (0017 did, and so every
study stored before could not be upgraded); an empty database never shows it.
"""

from __future__ import annotations

import pytest
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from tests.db.test_round_trip import write_participant

TABLES = ("studies", "participants", "trials", "ticks", "responses", "events")


def _counts(db) -> dict[str, int]:
    with db.engine.connect() as c:
        return {t: c.execute(text(f"SELECT count(*) FROM {t}")).scalar_one() for t in TABLES}


def test_the_partners_migration_keeps_a_stored_study_down_and_up(db, protocol):
    written = write_participant(db, protocol)
    before = _counts(db)
    assert before["ticks"] > 0 and before["trials"] == len(written["trials"])
    db.downgrade("0016")
    assert db.current_revision() == "0016"
    assert _counts(db) == before
    db.upgrade()
    assert db.is_current() and _counts(db) == before
    with db.engine.connect() as c:
        kinds = c.execute(text("SELECT DISTINCT partner FROM trials")).scalars().all()
        assert kinds == ["robot"]  # every trial stored before partners had the robot
        assert c.execute(text("SELECT count(*) FROM ticks WHERE partner_keys IS NOT NULL")).scalar_one() == 0
        assert c.execute(text("SELECT count(*) FROM participants WHERE partner IS NOT NULL")).scalar_one() == 0
    # and the constraint holds on the migrated table
    with pytest.raises(IntegrityError), db.engine.begin() as c:
        c.execute(text("UPDATE trials SET partner = 'nobody'"))
