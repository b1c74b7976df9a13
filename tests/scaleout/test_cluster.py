"""Two real `merge-study serve` nodes behind a real nginx (deploy/nginx/merge-study.conf) on one real
PostgreSQL: session bots complete through the proxy; an experimenter's login works on every node and
watches a drive of the other node; a node killed mid-drive loses nothing acknowledged, its
participants go on from their next trial on the other node, whose own drives go on untouched.

One cluster for the module (the kill comes last). Heartbeat 1 s, expiry 4 s (tests/scaleout/cluster.py).
"""

from __future__ import annotations

import asyncio
import json
import time
import uuid

import httpx
import psycopg
import pytest
import websockets
from sqlalchemy import func, select

from server.auth import hash_password
from server.bots.client import BotResult, run_bots
from server.bots.virtual import HumanSpec
from server.db import Database, queries
from server.db.models import Participant, Response, Study, Tick, Trial
from tests.db.conftest import _libpq
from tests.integration.live_server import quick_protocol
from tests.pairing.helpers import pair_protocol
from tests.scaleout.cluster import EXPIRY_S, Cluster

pytestmark = [pytest.mark.integration, pytest.mark.postgres]

TICKS_SLACK = 8  # ticks of a trial are stored at most ~1 s after they happen (tests/faults/harness.py)
PASSWORD = "correct horse battery"


def bots_protocol():
    """One analysed trial after the practice one, each a few seconds long (cars near top speed)."""
    p = quick_protocol(countdown_s=1, time_cap_s=8.0, practice_road_m=100.0, trials=1)
    start = p.start.model_copy(update={"human_speed_mps": 28.0, "robot_speed_mean_mps": 28.0,
                                       "robot_speed_sd_mps": 1.0, "robot_speed_min_mps": 25.0,
                                       "robot_speed_max_mps": p.dynamics.v_max_mps})
    return p.model_copy(update={"start": start})


def drive_protocol():
    """The paper's speeds (a 100 m road takes about 7 s): long enough to kill a node mid-drive."""
    return quick_protocol(countdown_s=1, time_cap_s=20.0, practice_road_m=100.0, trials=2)


@pytest.fixture(scope="module")
def cluster(pg_admin_url, tmp_path_factory):
    name = f"ms_scaleout_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    url = pg_admin_url.set(drivername="postgresql+psycopg", database=name).render_as_string(hide_password=False)
    db = Database(url)
    db.upgrade()
    with db.session() as s:
        bots = queries.create_study(s, bots_protocol(), seed=11, status="open")
        drive = queries.create_study(s, drive_protocol(), seed=12, status="open")
        queries.create_admin(s, "experimenter", hash_password(PASSWORD))
        pairs = queries.create_study(s, pair_protocol(timeout_s=30.0), seed=13, status="open")
        links = {"bots": bots.study_link_token, "drive": drive.study_link_token, "pairs": pairs.study_link_token}
    c = Cluster(tmp_path_factory.mktemp("cluster"), url)
    try:
        c.start()
        c.db, c.links = db, links
        yield c
    finally:
        c.stop()
        db.dispose()
        with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _join(base: str, link: str, client: httpx.Client) -> str:
    r = client.get(f"{base}/join/{link}", follow_redirects=False)
    assert r.status_code == 303, r.text
    token = r.headers["location"].rsplit("/", 1)[1]
    api = f"{base}/api/p/{token}"
    assert client.post(f"{api}/consent", json={"agree": True}).status_code == 200
    assert client.post(f"{api}/demographics", json={"gender": "female", "age": 30,
                                                     "driving_licence": True}).status_code == 200
    assert client.post(f"{api}/instructions", json={}).json()["step"] == "trial"
    return token


def _participant(db: Database, token: str) -> tuple[int, str]:
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        return p.id, p.public_id


def _trial(db: Database, token: str, index: int) -> Trial | None:
    with db.session() as s:
        return queries.trial_by_index(s, queries.participant_by_token(s, token), index)


def test_four_bots_complete_through_nginx_each_on_one_node(cluster):
    protocol = bots_protocol()
    n = protocol.schedule.practice_trials + protocol.schedule.trials
    humans = [HumanSpec("collaborative"), HumanSpec("gap"), HumanSpec("selfish", {"noise": 0.05}), HumanSpec("gap")]
    results = asyncio.run(run_bots(cluster.nginx.base, humans, study_link=cluster.links["bots"], seed=4,
                                   protocol=protocol))
    for r in results:
        assert isinstance(r, BotResult), r
        assert r.step == "debrief" and r.completion_code
        assert [t.index for t in r.trials] == list(range(n))
        assert all(t.outcome in ("completed", "collision", "timeout") and t.answers for t in r.trials), \
            [(t.index, t.outcome, t.answers) for t in r.trials]
    with cluster.db.session() as s:
        study_id = s.scalar(select(Study.id).where(Study.study_link_token == cluster.links["bots"]))
        participants = s.scalars(select(Participant).where(Participant.study_id == study_id)).all()
        assert sorted(p.token for p in participants) == sorted(r.token for r in results)
        by_token = {r.token: r for r in results}
        for p in participants:
            trials = s.scalars(select(Trial).where(Trial.participant_id == p.id).order_by(Trial.index)).all()
            assert [t.index for t in trials] == list(range(n))
            # the driving socket is hashed on the token: every drive of a participant on one node
            assert len({t.node_id for t in trials}) == 1 and trials[0].node_id in cluster.nodes
            for t, log in zip(trials, by_token[p.token].trials, strict=True):
                assert t.outcome == log.outcome  # stored as the bot was told
                answers = s.scalars(select(Response).where(Response.trial_id == t.id)).all()
                assert len(answers) == 1 and (answers[0].q1, answers[0].q2) == (log.answers.q1, log.answers.q2)
                ticks = s.scalars(select(Tick.tick).where(Tick.trial_id == t.id).order_by(Tick.tick)).all()
                # every tick once, none missing, at least every frame the bot was sent
                assert ticks == list(range(len(ticks))) and len(ticks) >= log.frames > 0


def test_participants_waiting_for_a_partner_reach_one_node_through_nginx_and_are_paired(cluster):
    """Issue 29 on several nodes: the driving socket of a human-partner trial carries its study's pair
    route, nginx hashes it instead of the token, so every waiting participant reaches the one node whose
    lobby pairs them (hashed on their tokens, eight participants would spread over both nodes)."""
    humans = [HumanSpec("gap")] * 8
    results = asyncio.run(run_bots(cluster.nginx.base, humans, study_link=cluster.links["pairs"], seed=29))
    for r in results:
        assert isinstance(r, BotResult), r
        assert r.step == "debrief" and r.completion_code, r
    with cluster.db.session() as s:
        study_id = s.scalar(select(Study.id).where(Study.study_link_token == cluster.links["pairs"]))
        trials = s.scalars(select(Trial).join(Participant, Trial.participant_id == Participant.id)
                           .where(Participant.study_id == study_id)).all()
        assert len(trials) == 8
        assert [t.partner for t in trials] == ["human"] * 8, [(t.partner, t.node_id, t.lobby_wait_s) for t in trials]
        assert len({t.node_id for t in trials}) == 1 and trials[0].node_id in cluster.nodes
        hosts = [t for t in trials if t.drive_trial_id is None]
        guests = [t for t in trials if t.drive_trial_id is not None]
        assert len(hosts) == len(guests) == 4 and {g.drive_trial_id for g in guests} == {h.id for h in hosts}
        by_id = {t.participant_id: t for t in trials}
        for g in guests:  # partners name each other
            host = next(h for h in hosts if h.id == g.drive_trial_id)
            assert g.partner_participant_id == host.participant_id and by_id[host.participant_id] is host
            assert host.partner_participant_id == g.participant_id


def _login(base: str, client: httpx.Client, *, user: str = "experimenter", password: str = PASSWORD,
           forwarded_for: str | None = None) -> httpx.Response:
    headers = {"X-Forwarded-For": forwarded_for} if forwarded_for else {}
    return client.post(f"{base}/api/admin/login", json={"username": user, "password": password}, headers=headers)


def test_an_admin_session_works_on_every_node_and_the_login_limit_is_shared(cluster):
    a, b = cluster.nodes.values()
    with httpx.Client(timeout=30) as browser:
        r = _login(cluster.nginx.base, browser)
        assert r.status_code == 200, r.text
        csrf = r.json()["csrf_token"]
        cookie = browser.cookies.get("ms_admin")
        for base in (cluster.nginx.base, a.base, b.base, cluster.nginx.base):
            got = httpx.get(f"{base}/api/admin/session", cookies={"ms_admin": cookie}, timeout=30)
            assert got.status_code == 200 and got.json()["csrf_token"] == csrf, (base, got.text)
        # a state-changing request on the node that did not log in: the same cookie and CSRF token
        with cluster.db.session() as s:
            study_id = s.scalar(select(Study.id).where(Study.study_link_token == cluster.links["drive"]))
        made = httpx.post(f"{b.base}/api/admin/studies/{study_id}/links", json={"count": 1, "label": "N"},
                          cookies={"ms_admin": cookie}, headers={"X-CSRF-Token": csrf}, timeout=30)
        assert made.status_code == 201, made.text
        listed = httpx.get(f"{a.base}/api/admin/studies/{study_id}/links", cookies={"ms_admin": cookie}, timeout=30)
        assert "N" in {link["label"] for link in listed.json()["links"]}, listed.text

    # failed logins of one name from one (forwarded) address spread over both nodes: the sixth is
    # refused on either node, because the count is in the database; the same name from another
    # address is not locked out (the count is per account and address, issue 23)
    for node in (a, b, a, b, a):
        assert _login(node.base, httpx.Client(), user="mallory", password="wrong password",
                      forwarded_for="10.0.0.1").status_code == 401
    for node in (a, b):
        refused = _login(node.base, httpx.Client(), user="mallory", password="wrong password",
                         forwarded_for="10.0.0.1")
        assert refused.status_code == 429 and int(refused.headers["Retry-After"]) > 0
    assert _login(b.base, httpx.Client(), user="mallory", password="wrong password",
                  forwarded_for="10.0.0.2").status_code == 401
    # behind the proxy each client counts by its own (forwarded) address: one address locked by five
    # failures does not lock out the experimenter's
    for i in range(5):
        assert _login(cluster.nginx.base, httpx.Client(), user=f"guess{i}", password="wrong password",
                      forwarded_for="10.0.1.1").status_code == 401
    assert _login(cluster.nginx.base, httpx.Client(), user="someone", password="wrong password",
                  forwarded_for="10.0.1.1").status_code == 429
    assert _login(cluster.nginx.base, httpx.Client(), forwarded_for="10.0.1.2").status_code == 200


async def _recv(ws, timeout: float = 30.0) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout))


def test_a_spectator_on_one_node_watches_a_drive_on_the_other(cluster):
    with httpx.Client(timeout=30) as browser:
        assert _login(cluster.nginx.base, browser, forwarded_for="10.0.2.1").status_code == 200
        cookie = browser.cookies.get("ms_admin")
        token = _join(cluster.nginx.base, cluster.links["bots"], browser)
    _, public_id = _participant(cluster.db, token)

    async def scenario() -> tuple[list[dict], list[dict], list[dict], int]:
        async with websockets.connect(f"{cluster.nginx.ws_base}/ws/p/{token}", open_timeout=30) as drive:
            assert (await _recv(drive))["type"] == "hello"
            running_on = _trial(cluster.db, token, 0).node_id
            other = next(n for nid, n in cluster.nodes.items() if nid != running_on)
            rows = httpx.get(f"{other.base}/api/admin/live", cookies={"ms_admin": cookie}, timeout=30).json()
            mine = [row for row in rows if row["public_id"] == public_id]
            assert len(mine) == 1 and mine[0]["node_id"] == running_on and mine[0]["trial_index"] == 0
            seen, watched = [], []
            async with websockets.connect(f"{other.ws_base}/api/admin/live/{public_id}/ws", open_timeout=30,
                                          additional_headers={"Cookie": f"ms_admin={cookie}"}) as spectator:

                async def watch() -> int:
                    try:
                        while True:
                            watched.append(await _recv(spectator, 40))
                    except websockets.ConnectionClosed as exc:
                        return exc.rcvd.code if exc.rcvd else -1

                watcher = asyncio.create_task(watch())
                while True:
                    msg = await _recv(drive, 40)
                    seen.append(msg)
                    if msg["type"] == "trial_end":
                        break
                close_code = await asyncio.wait_for(watcher, 30)
            return seen, watched, mine, close_code

    seen, watched, mine, close_code = asyncio.run(scenario())
    assert close_code == 1000  # the trial's end closes the spectator on the other node too
    assert watched[0]["type"] == "hello" and watched[0]["trial_index"] == 0
    frames = [m for m in watched if m["type"] == "frame"]
    ticks = [f["tick"] for f in frames]
    assert len(frames) >= 8 and ticks == sorted(ticks)
    # the very frames the participant's page got, tick for tick, plus the robot's estimate of the
    # participant's selfishness, which spectators get (on any node) and the participant never does
    page = {m["tick"]: m for m in seen if m["type"] == "frame"}
    assert not any("estimate" in m for m in page.values())
    assert any("estimate" in f for f in frames)
    for f in frames:
        assert page[f["tick"]] == {k: v for k, v in f.items() if k != "estimate"}
    assert ticks[-1] >= max(page) - 1


class Driving:
    """One participant driving through nginx; frames recorded, reconnecting after a lost node."""

    def __init__(self, cluster, token: str):
        self.cluster, self.token = cluster, token
        self.ws = None
        self.hello: dict | None = None
        self.ticks: list[int] = []
        self.after_kill: list[int] = []
        self.end: dict | None = None
        self.killed_at: float | None = None

    async def connect(self, timeout_s: float = 40.0) -> dict:
        """Connect until a hello: while the dead node's heartbeat lives its trial is refused (1013)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                self.ws = await websockets.connect(f"{self.cluster.nginx.ws_base}/ws/p/{self.token}", open_timeout=10)
                msg = await _recv(self.ws, 15)
                if msg["type"] == "hello":
                    self.hello, self.ticks, self.end = msg, [], None
                    return msg
            except (OSError, TimeoutError, websockets.ConnectionClosed, websockets.InvalidHandshake):
                pass
            await asyncio.sleep(0.5)
        raise AssertionError(f"no hello within {timeout_s} s")

    async def read(self) -> None:
        """Frames until the trial's end or the socket's loss."""
        try:
            while True:
                msg = await _recv(self.ws, 40)
                if msg["type"] == "frame":
                    self.ticks.append(msg["tick"])
                    if self.killed_at is not None:
                        self.after_kill.append(msg["tick"])
                elif msg["type"] == "trial_end":
                    self.end = msg
                    return
        except (websockets.ConnectionClosed, OSError, TimeoutError):
            return


def test_a_node_killed_mid_drive_loses_nothing_acknowledged(cluster):
    db = cluster.db
    client = httpx.Client(timeout=30)

    async def practice(p: Driving) -> None:
        await p.connect()
        await p.read()
        assert p.end is not None and p.end["next_step"] == "questions"

    async def scenario():
        people: list[Driving] = []
        # participants until both nodes have at least one (the hash decides), each through its practice
        # trial and its answers (acknowledged) on its node
        while len(people) < 16:  # a node nginx took as failed under load gets none for fail_timeout
            batch = [Driving(cluster, _join(cluster.nginx.base, cluster.links["drive"], client))
                     for _ in range(4 if not people else 1)]
            await asyncio.gather(*(practice(p) for p in batch))
            for p in batch:
                r = client.post(f"{cluster.nginx.base}/api/p/{p.token}/answers",
                                json={"trial_index": 0, "q1": 2, "q2": 0, "response_time_s": 1.0})
                assert r.status_code == 200, r.text
            people += batch
            if len({_trial(db, p.token, 0).node_id for p in people}) == 2:
                break
        node_of = {p.token: _trial(db, p.token, 0).node_id for p in people}
        victim_id = "node-a"
        survivor_id = "node-b"
        victims = [p for p in people if node_of[p.token] == victim_id]
        survivors = [p for p in people if node_of[p.token] == survivor_id]
        assert victims and survivors

        # everybody drives trial 1; mid-drive the victim node dies with its workers
        for p in people:
            assert (await p.connect())["trial_index"] == 1
        readers = {p.token: asyncio.create_task(p.read()) for p in people}
        deadline = time.monotonic() + 30
        while min((p.ticks[-1] if p.ticks else -1) for p in people) < 3:  # every drive going, none over
            assert time.monotonic() < deadline, "the drives did not get going"
            await asyncio.sleep(0.05)
        killed_at = time.monotonic()
        for p in people:
            p.killed_at = killed_at
        cluster.nodes[victim_id].kill_machine()
        seen_before = {p.token: max(p.ticks) for p in victims}
        await asyncio.gather(*(readers[p.token] for p in victims))

        # the victims reconnect through nginx: their trial 1 is stored aborted (the survivor's sweep
        # or its take-over, once the victim's heartbeat has expired) and trial 2 starts on the survivor
        async def come_back(p: Driving) -> None:
            assert p.end is None  # their drive was cut
            hello = await p.connect(timeout_s=EXPIRY_S * 6)
            assert hello["trial_index"] == 2 and not hello["resumed"]
            await p.ws.close()

        await asyncio.gather(*(come_back(p) for p in victims))
        recovered_in = time.monotonic() - killed_at
        await asyncio.gather(*(readers[p.token] for p in survivors))
        return victims, survivors, seen_before, recovered_in

    victims, survivors, seen_before, recovered_in = asyncio.run(scenario())
    print(f"\nvictims back on the other node {recovered_in:.1f} s after the kill")
    for p in survivors:  # untouched: frames went on after the kill, the trial ended as a drive does
        assert p.end is not None and p.end["next_step"] == "questions"
        assert len(p.after_kill) >= 5 and p.ticks == list(range(p.ticks[0], p.ticks[-1] + 1))
        t = _trial(db, p.token, 1)
        assert t.outcome in ("completed", "collision", "timeout") and t.node_id == "node-b"
    with db.session() as s:
        for p in victims:
            part = queries.participant_by_token(s, p.token)
            assert (part.step, part.current_trial_index) == ("trial", 2)
            trials = {t.index: t for t in s.scalars(select(Trial).where(Trial.participant_id == part.id))}
            assert trials[1].outcome == "aborted" and trials[1].node_id == "node-a"
            assert trials[2].node_id == "node-b"
            # the acknowledged answer of the practice trial is there, once
            answers = s.scalars(select(Response).where(Response.trial_id == trials[0].id)).all()
            assert [(a.q1, a.q2) for a in answers] == [(2, 0)]
            # the killed drive's ticks up to about a second before the kill are stored
            stored = set(s.scalars(select(Tick.tick).where(Tick.trial_id == trials[1].id)))
            assert set(range(seen_before[p.token] - TICKS_SLACK + 1)) <= stored
        assert s.scalar(select(func.count()).select_from(Trial).where(Trial.outcome.is_(None),
                                                                       Trial.node_id == "node-a")) == 0
