"""Recovery on a shared PostgreSQL touches only the trials no live node runs (server/runtime/nodes.py,
`flow.abandon_open_trials`); the admin login limit is shared by the nodes (DbLoginLimiter).

Real PostgreSQL, no server processes: the node rows and trials are written as the nodes would."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import func, select

from server.api.admin.limits import DbLoginLimiter
from server.db import Database, queries
from server.db.models import Event, LiveSession, LoginAttempt, Node, Participant, Study, Trial, utcnow
from server.runtime import flow, nodes

pytestmark = pytest.mark.postgres

EXPIRY_S = 10.0


@pytest.fixture
def db(pg_url):
    database = Database(pg_url)
    database.upgrade()
    yield database
    database.dispose()


def _driving(db: Database, protocol, study_id: int, node_id: str | None, label: str) -> tuple[int, int]:
    """A participant in their first trial, its open row started by ``node_id``: (participant, trial)."""
    with db.session() as s:

        study = s.get(Study, study_id)
        p = queries.create_participant(s, study, label=label)
        p.step, p.current_trial_index = flow.TRIAL, 0
        trial = flow.begin_trial(s, p, planner_mode="exact", world="sumo", node_id=node_id)
        if node_id is not None:  # a live session registered by its node
            s.add(LiveSession(participant_id=p.id, node_id=node_id, trial_id=trial.id, public_id=p.public_id,
                              state="running", connected=True, spectators=0, lateness_samples=0))
        return p.id, trial.id


def _node(db: Database, node_id: str, age_s: float) -> None:
    with db.session() as s:
        at = utcnow() - timedelta(seconds=age_s)
        s.add(Node(id=node_id, host="test", pid=1, started_at=at, heartbeat_at=at))


@pytest.fixture
def scene(db, protocol):
    """Nodes 'me' (restarting), 'alive' (beat 1 s ago), 'dead' (beat 60 s ago), 'gone' (no row): one
    driving participant each, and one whose trial has no node (from before nodes)."""
    with db.session() as s:
        study_id = queries.create_study(s, protocol, seed=3, status="open").id
    _node(db, "alive", 1.0)
    _node(db, "dead", 60.0)
    _node(db, "me", 60.0)
    return {name: _driving(db, protocol, study_id, node, name)
            for name, node in [("me", "me"), ("alive", "alive"), ("dead", "dead"), ("gone", "gone"), ("none", None)]}


def _state(db: Database, ids: tuple[int, int]) -> tuple[str | None, str, int]:
    pid, tid = ids
    with db.session() as s:
        trial, p = s.get(Trial, tid), s.get(Participant, pid)
        return trial.outcome, p.step, p.current_trial_index


def test_start_up_recovery_spares_the_trials_of_live_nodes(db, scene):
    with db.session() as s:
        repaired = flow.abandon_open_trials(s, node_id="me", expiry_s=EXPIRY_S)
    assert repaired == 4
    # the live node's drive goes on; its participant stays where they are
    assert _state(db, scene["alive"]) == (None, flow.TRIAL, 0)
    for name in ("me", "dead", "gone", "none"):  # stored aborted, the participant on their next trial
        assert _state(db, scene[name]) == ("aborted", flow.TRIAL, 1), name
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(Event).where(Event.kind == "abort")) == 4


def test_without_a_node_id_recovery_aborts_every_open_trial(db, scene):
    """One SQLite node: the behaviour of before (every open trial is its own)."""
    with db.session() as s:
        assert flow.abandon_open_trials(s) == 5
    assert all(_state(db, ids)[0] == "aborted" for ids in scene.values())


def test_the_heartbeat_sweep_stores_only_dead_nodes_trials(db, scene):
    _node(db, "sweeper", 0.0)
    swept = nodes.beat(db, "sweeper", EXPIRY_S, [])
    assert swept == 3  # 'me' (expired too: it has not restarted yet), 'dead', 'gone'
    for name in ("me", "dead", "gone"):
        assert _state(db, scene[name]) == ("aborted", flow.TRIAL, 1), name
    assert _state(db, scene["alive"]) == (None, flow.TRIAL, 0)
    assert _state(db, scene["none"]) == (None, flow.TRIAL, 0)  # no node: left to start-up recovery
    with db.session() as s:
        # the registry keeps only live nodes' drives; the sweeper's heartbeat is stamped
        assert set(s.scalars(select(LiveSession.node_id))) == {"alive"}
        assert (utcnow() - s.get(Node, "sweeper").heartbeat_at).total_seconds() < 5
    assert nodes.beat(db, "sweeper", EXPIRY_S, []) == 0  # nothing twice


def test_the_login_limit_is_shared_by_every_node_on_the_database(db):
    """Two limiters (two nodes) on one database: five failures on one lock the name on both."""
    a, b = DbLoginLimiter(lambda: db, max_failures=5, window_s=300), DbLoginLimiter(lambda: db, max_failures=5,
                                                                                       window_s=300)
    keys = ("user:alice", "ip:10.0.0.1")
    for i in range(5):
        wait, stamp = (a if i % 2 else b).reserve(*keys)
        assert wait == 0 and len(stamp) == 2
    wait, stamp = b.reserve("user:alice", "ip:10.0.0.2")
    assert 295 <= wait <= 300 and stamp == ()
    assert a.retry_after_s("user:alice") > 0 and a.retry_after_s("user:bob") == 0
    # a correct password for bob from the same address gives that address's place back
    wait, stamp = a.reserve("user:bob", "ip:10.0.0.3")
    assert wait == 0
    b.release(stamp, "user:bob", "ip:10.0.0.3")
    with db.session() as s:
        assert s.scalar(select(func.count()).select_from(LoginAttempt).where(LoginAttempt.key == "ip:10.0.0.3")) == 0
        assert s.scalar(select(func.count()).select_from(LoginAttempt).where(LoginAttempt.key == "user:alice")) == 5
