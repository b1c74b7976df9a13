"""The dashboard's node load (server/runtime/nodes.py, node_loads) on a real PostgreSQL shared by
nodes: another live node's drives, from its rows of live_sessions, make it overloaded when their
recent ticks were missed or late or wait to be stored; a quiet node and a dead node's rows do not."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import func

from server.db import Database
from server.db import queries as q
from server.db.models import LiveSession, Node
from server.runtime import flow, nodes


@pytest.mark.postgres
def test_other_nodes_load_comes_from_the_live_registry(pg_url, protocol):
    db = Database(pg_url)
    db.upgrade()
    try:
        with db.session() as s:
            study = q.create_study(s, protocol, seed=3)
            now = func.now()
            for node, age_s in (("busy", 0), ("quiet", 0), ("dead", 3600)):
                s.add(Node(id=node, host="h", pid=1, started_at=now, heartbeat_at=now - timedelta(seconds=age_s)))
            rows = {"busy": [dict(lateness_samples=50, lateness_missed=4, lateness_mean_ms=30.0, lateness_max_ms=900.0,
                                  store_backlog=2),
                             dict(lateness_samples=50, lateness_missed=3, lateness_mean_ms=40.0, lateness_max_ms=400.0,
                                  store_backlog=20)],
                    "quiet": [dict(lateness_samples=50, lateness_missed=0, lateness_mean_ms=3.0, lateness_max_ms=12.0,
                                   store_backlog=4)],
                    "dead": [dict(lateness_samples=50, lateness_missed=50, lateness_mean_ms=900.0,
                                  lateness_max_ms=3000.0, store_backlog=99)]}
            for node, drives in rows.items():
                for values in drives:
                    p = q.create_participant(s, study)
                    flow.consent(s, p, True)
                    flow.demographics(s, p, gender="female", age=30, driving_licence=True)
                    flow.instructions_read(s, p)
                    trial = flow.begin_trial(s, p, planner_mode="exact", world="kinematic", node_id=node)
                    s.add(LiveSession(participant_id=p.id, node_id=node, trial_id=trial.id, public_id=p.public_id,
                                      state="running", connected=True, **values))
        loads = nodes.node_loads(db, "me", [], shared=True, expiry_s=10.0)
    finally:
        db.dispose()
    by_id = {n["node_id"]: n for n in loads}
    assert list(by_id) == ["me", "busy", "quiet"]  # this node first; the dead node's rows are not a node's load
    me, busy, quiet = by_id["me"], by_id["busy"], by_id["quiet"]
    assert me["this_node"] and me["drives"] == 0 and not me["overloaded"] and me["missed_share"] is None
    assert busy["drives"] == 2 and busy["recent_ticks"] == 100 and busy["missed_ticks"] == 7
    assert busy["missed_share"] == pytest.approx(0.07) and busy["lateness_mean_ms"] == pytest.approx(35.0)
    assert busy["lateness_max_ms"] == 900.0 and busy["store_backlog_max"] == 20
    assert busy["overloaded"] and len(busy["reasons"]) == 2  # missed ticks, the backlog (not the mean lateness)
    assert "7% of the recent ticks missed" in busy["reasons"][0] and "20 ticks" in busy["reasons"][1]
    assert not quiet["overloaded"] and quiet["reasons"] == [] and not quiet["this_node"]
