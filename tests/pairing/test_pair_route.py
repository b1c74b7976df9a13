"""The pair route (issue 29): what a participant's state gives the page at a human-partner trial, so a
proxy in front of several nodes sends a study's waiting participants to one node's lobby
(tests/scaleout/test_cluster.py drives it through nginx)."""

from __future__ import annotations

import re

from server.db import Database
from server.db import queries as q
from server.db.models import Participant, Study
from server.runtime import flow
from tests.integration.live_server import quick_protocol
from tests.pairing.helpers import pair_protocol


def _state_at_first_trial(db: Database, study_id: int) -> dict:
    with db.session() as s:
        p = q.create_participant(s, s.get(Study, study_id), label="P")
        q.record_consent(s, p)
        q.record_demographics(s, p, gender="female", age=30, driving_licence=True)
        q.set_step(s, p, "trial", current_trial_index=0)
        pid = p.id
    with db.session() as s:
        return flow.state(s.get(Participant, pid), lambda text: text)


def test_a_study_s_participants_share_one_route_at_a_human_partner_trial_and_robot_trials_have_none(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'route.sqlite'}")
    db.upgrade()
    try:
        with db.session() as s:
            a = q.create_study(s, pair_protocol(), seed=1, name="pairs A")
            b = q.create_study(s, pair_protocol(), seed=2, name="pairs B")
            robot = q.create_study(s, quick_protocol(), seed=3, name="robot")
            ids = {"a": a.id, "b": b.id, "robot": robot.id}
            link_a = a.study_link_token
        first, second = _state_at_first_trial(db, ids["a"]), _state_at_first_trial(db, ids["a"])
        other = _state_at_first_trial(db, ids["b"])
        assert re.fullmatch(r"[0-9a-f]{24}", first["pair_route"] or "")
        assert first["pair_route"] == second["pair_route"] != other["pair_route"]
        assert first["pair_route"] == flow.pair_route(link_a) and link_a not in first["pair_route"]
        assert _state_at_first_trial(db, ids["robot"])["pair_route"] is None
    finally:
        db.dispose()
