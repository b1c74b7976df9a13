"""Human partners through a real `merge-study serve` (SUMO world, real uvicorn on loopback; issue 29):
two session bots reach a human-partner trial and are paired in the lobby, drive one world (the second
the "robot" car, by its keys), and each answers; the drive is stored once with both key streams. A lone
arrival falls back to the robot after the lobby's timeout. A partner who closes mid-drive and does not
come back within the pairing's grace: the robot planner drives their car on (or the drive is aborted),
as the protocol says, and the other participant is told and goes on."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
import websockets
from sqlalchemy import select

from server.bots.client import BotResult, run_bots
from server.db.models import Event, Participant, Tick, Trial
from tests.integration.live_server import join_and_reach_trial, live_server
from tests.pairing.helpers import HUMAN, pair_protocol, paired_with_a_bot

pytestmark = pytest.mark.integration


def _rows(srv):
    db = srv.db()
    with db.session() as s:
        trials = {t.participant_id: t for t in s.scalars(select(Trial)).all()}
        ticks = {tid: s.scalars(select(Tick).where(Tick.trial_id == tid).order_by(Tick.tick)).all()
                 for tid in (t.id for t in trials.values())}
        people = {p.id: p for p in s.scalars(select(Participant)).all()}
        responses = {t.participant_id: t.response for t in trials.values()}
        events = [(e.participant_id, e.kind) for e in s.scalars(select(Event)).all()]
        s.expunge_all()
    db.dispose()
    return trials, ticks, people, responses, events


def test_two_bots_are_paired_and_drive_one_world(tmp_path):
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=60.0)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        results = asyncio.run(run_bots(srv.base, [HUMAN, HUMAN], study_link=link, seed=5))
        for r in results:
            assert isinstance(r, BotResult), r
            assert r.step == "debrief" and len(r.trials) == 1
            assert r.trials[0].partner == "human" and r.trials[0].answers is not None
        trials, ticks, people, responses, events = _rows(srv)
    assert len(trials) == 2
    [host] = [t for t in trials.values() if t.drive_trial_id is None]
    [guest] = [t for t in trials.values() if t.drive_trial_id is not None]
    assert guest.drive_trial_id == host.id and host.partner == guest.partner == "human"
    assert host.partner_participant_id == guest.participant_id and guest.partner_participant_id == host.participant_id
    # the drive is stored once, under the first participant's row, with both participants' keys per tick
    assert ticks[guest.id] == [] and ticks[host.id]
    drive = ticks[host.id]
    assert [k.tick for k in drive] == list(range(len(drive)))  # no tick lost
    assert all(k.partner_keys is not None for k in drive)  # every tick: the second participant's keys
    assert any(k.keys for k in drive) and any(k.partner_keys for k in drive)
    assert all(k.planner_elapsed_ms is None for k in drive)  # no planner drove either car
    # the second's row: the same drive seen from their side, and the same end
    assert (guest.human_lane, guest.robot_lane) == (host.robot_lane, host.human_lane)
    assert guest.road_length_m == host.road_length_m and guest.seed == host.seed
    assert guest.outcome == host.outcome and host.outcome in ("completed", "collision", "timeout")
    assert (guest.human_success, guest.robot_success) == (host.robot_success, host.human_success)
    assert guest.human_merge_time_s == host.robot_merge_time_s
    assert host.lobby_wait_s >= guest.lobby_wait_s >= 0.0
    # each answered their own questions on their own row
    assert all(responses[pid] is not None for pid in trials)
    assert all(p.step == "debrief" for p in people.values())
    assert sorted(kind for _, kind in events if kind == "paired") == ["paired", "paired"]


def test_a_lone_arrival_falls_back_to_the_robot_after_the_timeout(tmp_path):
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=2.0)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        [r] = asyncio.run(run_bots(srv.base, [HUMAN], study_link=link, seed=6))
        assert isinstance(r, BotResult), r
        assert r.step == "debrief" and r.trials[0].partner == "robot"
        assert r.trials[0].lobby_s is not None and r.trials[0].lobby_s >= 1.0  # the page was told its wait
        trials, ticks, _, responses, events = _rows(srv)
    [t] = trials.values()
    assert t.partner == "fallback" and t.partner_participant_id is None and t.lobby_wait_s >= 2.0
    drive = ticks[t.id]
    assert all(k.partner_keys is None for k in drive)  # the robot drove its car
    assert any(k.planner_elapsed_ms is not None for k in drive)
    assert responses[t.participant_id] is not None and ("fallback" in {kind for _, kind in events})


@pytest.mark.parametrize("on_partner_lost", ["robot", "abort"])
def test_a_partner_who_closes_mid_drive(tmp_path, on_partner_lost):
    """The first participant (a raw socket, the "human" car) closes after a few frames and stays away;
    the second (a bot) is told, and the robot drives the first's car on, or the drive is aborted."""
    protocol = pair_protocol(timeout_s=60.0, on_partner_lost=on_partner_lost, partner_grace_s=1.0)
    with live_server(tmp_path, protocol=protocol) as srv:
        client = httpx.Client()
        token = join_and_reach_trial(srv, client)

        async def scenario():
            ws, bot, first = await paired_with_a_bot(srv, token, seed=8)
            assert first["timeout_s"] == 60.0
            await ws.close()  # and never comes back
            return await bot

        [r] = asyncio.run(scenario())
        assert isinstance(r, BotResult), r
        log = r.trials[0]
        assert r.step == "debrief" and log.partner == "human" and log.partner_left == on_partner_lost
        state = client.get(f"{srv.base}/api/p/{token}/state").json()
        trials, ticks, people, responses, _ = _rows(srv)
    [host] = [t for t in trials.values() if t.drive_trial_id is None]
    [guest] = [t for t in trials.values() if t.drive_trial_id is not None]
    assert state["step"] == "debrief" and responses[host.participant_id] is None  # the leaver: no questions
    drive = ticks[host.id]
    assert [k.tick for k in drive] == list(range(len(drive)))
    if on_partner_lost == "robot":
        assert host.left_tick is not None and guest.partner_left_tick == host.left_tick
        assert host.outcome in ("completed", "collision", "timeout") and guest.outcome == host.outcome
        assert responses[guest.participant_id] is not None  # the one who stayed answered
        after = [k for k in drive if k.tick >= host.left_tick]
        assert after and all(k.keys == "" for k in after)  # the robot, not keys, drove the first's car
        assert all(k.partner_keys is not None for k in drive)  # the second drove their own car throughout
        assert any(k.planner_elapsed_ms is not None for k in after)
    else:
        assert host.outcome == guest.outcome == "aborted" and host.left_tick is None
        assert responses[guest.participant_id] is None
    assert all(p.step == "debrief" for p in people.values())


def test_the_bot_command_pairs_its_participants_through_the_server(tmp_path):
    """`merge-study bot --participants 4` at a study with human partners: the four sessions are paired
    two by two by the server's lobby (the bots only play the public protocol) and all complete."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=60.0), pool_size=2) as srv:
        out = subprocess.run([sys.executable, "-m", "server", "bot", "--url", srv.base + srv.study_link,
                              "--participants", "4", "--seed", "3", "--quiet"], cwd=repo, capture_output=True,
                             text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        sessions = [json.loads(line) for line in out.stdout.strip().splitlines()]
        trials, ticks, _, responses, _ = _rows(srv)
    assert len(sessions) == 4 and all(r["step"] == "debrief" for r in sessions)
    assert [t["partner"] for r in sessions for t in r["trials"]] == ["human"] * 4
    hosts = [t for t in trials.values() if t.drive_trial_id is None]
    assert len(hosts) == 2 and all(t.partner == "human" for t in trials.values())
    assert all(ticks[t.id] and all(k.partner_keys is not None for k in ticks[t.id]) for t in hosts)
    assert all(r is not None for r in responses.values())


def test_a_partner_who_withdraws_mid_drive_is_driven_on_by_the_robot(tmp_path):
    """The second participant (a raw socket, the "robot" car) withdraws mid-drive: their socket closes with
    4411, the robot planner drives their car from then on, and the first (a bot) is told and completes.
    The withdrawal is posted three frames into the drive; the 30 s time cap leaves it that long to land
    while the drive is open, however busy the machine."""
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=60.0, time_cap_s=30.0, road_m=200.0)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        client = httpx.Client()
        token = join_and_reach_trial(srv, client)

        async def scenario():
            bot = asyncio.create_task(run_bots(srv.base, [HUMAN], study_link=link, seed=9))
            while (await asyncio.to_thread(srv.ops, "lobby"))["waiting"] < 1:  # the bot waits in the lobby
                if bot.done():
                    return await bot
                await asyncio.sleep(0.1)
            ws = await websockets.connect(f"{srv.ws_base}/ws/p/{token}")
            hello = json.loads(await ws.recv())
            assert hello["type"] == "hello" and hello["partner"] == "human"
            frames = 0
            while frames < 3:
                msg = json.loads(await ws.recv())
                frames += msg["type"] == "frame" and msg["tick"] > 0
            r = await asyncio.to_thread(client.post, f"{srv.base}/api/p/{token}/withdraw", json={"confirm": True})
            assert r.status_code == 200 and r.json()["step"] == "withdrawn"
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await ws.recv()
            assert ws.close_code == 4411
            return await bot

        [r] = asyncio.run(scenario())
        assert isinstance(r, BotResult), r
        assert r.step == "debrief" and r.trials[0].partner == "human" and r.trials[0].partner_left == "robot"
        trials, ticks, people, responses, _ = _rows(srv)
    [host] = trials.values()  # the withdrawn participant's data were deleted (the paper's on_withdraw)
    assert host.outcome in ("completed", "collision", "timeout") and host.partner_left_tick is not None
    drive = ticks[host.id]
    assert [k.tick for k in drive] == list(range(len(drive)))
    assert all(k.partner_keys is None for k in drive if k.tick >= host.partner_left_tick)
    assert any(k.planner_elapsed_ms is not None for k in drive if k.tick >= host.partner_left_tick)
    assert responses[host.participant_id] is not None
    assert sorted(p.step for p in people.values()) == ["debrief", "withdrawn"]


def _disconnected(srv, token: str) -> bool:
    from server.db import queries

    db = srv.db()
    try:
        with db.session() as s:
            p = queries.participant_by_token(s, token)
            where = (Event.participant_id == p.id) & (Event.kind == "disconnect")
            return s.scalar(select(Event.id).where(where)) is not None
    finally:
        db.dispose()


def test_a_reload_mid_drive_resumes_the_pairs_drive(tmp_path):
    """The first participant (a raw socket) drops mid-drive and comes back within the pairing's grace:
    the drive paused for both (the bot is told its partner's connection was lost), resumes, and ends
    normally for both; nobody left, nothing was taken over, no tick lost."""
    protocol = pair_protocol(timeout_s=60.0, partner_grace_s=20.0, time_cap_s=10.0, road_m=200.0)
    with live_server(tmp_path, protocol=protocol) as srv:
        client = httpx.Client()
        token = join_and_reach_trial(srv, client)

        async def scenario():
            ws, bot, _ = await paired_with_a_bot(srv, token, seed=12)
            await ws.close()
            while not await asyncio.to_thread(_disconnected, srv, token):  # the server has paused the drive
                await asyncio.sleep(0.05)
            async with websockets.connect(f"{srv.ws_base}/ws/p/{token}") as ws2:
                hello = json.loads(await ws2.recv())
                assert hello["type"] == "hello" and hello["resumed"] and hello["partner"] == "human"
                seen = []
                while True:
                    msg = json.loads(await ws2.recv())
                    seen.append(msg["type"])
                    if msg["type"] == "trial_end":
                        break
            assert "paused" in seen  # told on reconnecting that the drive had paused
            return msg, await bot

        end, [r] = asyncio.run(scenario())
        assert isinstance(r, BotResult), r
        assert end["outcome"] in ("completed", "collision", "timeout") and end["next_step"] == "questions"
        assert r.step == "debrief" and r.trials[0].partner_left is None
        trials, ticks, _, _, events = _rows(srv)
    [host] = [t for t in trials.values() if t.drive_trial_id is None]
    [guest] = [t for t in trials.values() if t.drive_trial_id is not None]
    assert host.left_tick is None and guest.partner_left_tick is None and guest.outcome == host.outcome
    drive = ticks[host.id]
    assert [k.tick for k in drive] == list(range(len(drive))) and all(k.partner_keys is not None for k in drive)
    assert all(k.planner_elapsed_ms is None for k in drive)
    assert ("resume" in {kind for pid, kind in events if pid == host.participant_id})
