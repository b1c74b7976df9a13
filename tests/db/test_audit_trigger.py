"""The deletions audit is append-only in the database itself: on SQLite and on PostgreSQL a trigger of
migration 0008 refuses every UPDATE and DELETE of its rows (whatever code or person sends them), while
deleting a participant's data adds one row and removes everything of theirs."""

from __future__ import annotations

import pytest
from sqlalchemy import func, select, text
from sqlalchemy.exc import DBAPIError

from server.db import queries as q
from server.db import rights
from server.db.models import Deletion, Event, Participant, Trial
from server.runtime import flow


def test_the_audit_refuses_update_and_delete_and_a_deletion_leaves_only_a_tombstone(db, study_ids):
    study_id, pid = study_ids
    with db.session() as s:
        p = s.get(Participant, pid)
        flow.consent(s, p, True)
        flow.demographics(s, p, gender="male", age=40, driving_licence=True)
        flow.instructions_read(s, p)
        flow.begin_trial(s, p, planner_mode="exact", world="kinematic")
        other = q.create_participant(s, p.study, label="P02")
        q.log_event(s, other, "joined")
    with db.session() as s:
        row = rights.delete_data(s, s.get(Participant, pid), kind=rights.EXPERIMENTER, actor="bob",
                                 reason="asked by email")
        assert row.trials_deleted == 1
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.external_id, p.gender, p.age, p.consent_at) == ("removed", None, None, None, None)
        assert s.scalar(select(func.count()).select_from(Trial).where(Trial.participant_id == pid)) == 0
        assert s.scalar(select(func.count()).select_from(Event).where(Event.participant_id == pid)) == 0
        assert s.scalar(select(func.count()).select_from(Event)) == 1  # the other participant's
        audit = s.scalars(select(Deletion)).all()
        assert [(d.participant_public_id, d.actor, d.reason, d.study_id) for d in audit] == [
            (p.public_id, "bob", "asked by email", study_id)]
    for statement in ("UPDATE deletions SET reason = 'changed'", "DELETE FROM deletions"):
        with pytest.raises(DBAPIError, match="append-only"):
            with db.engine.begin() as conn:
                conn.execute(text(statement))
    if db.engine.dialect.name == "postgresql":
        with pytest.raises(DBAPIError, match="append-only"):
            with db.engine.begin() as conn:
                conn.execute(text("TRUNCATE deletions"))
    with db.session() as s:
        assert [d.reason for d in s.scalars(select(Deletion))] == ["asked by email"]
