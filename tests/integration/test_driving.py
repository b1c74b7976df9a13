"""Driving through the real server: a real uvicorn, a real worker process with SUMO and the planner."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import pytest
import websockets
from sqlalchemy import select

from server.db import queries
from server.db.models import Event, Tick, Trial
from server.runtime.keys import action_from_keys
from tests.integration.live_server import join_and_reach_trial, live_server, quick_protocol

pytestmark = pytest.mark.integration


async def _recv(ws, timeout=10.0) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout))


async def _until(ws, kind: str, timeout=30.0) -> tuple[dict, list[dict]]:
    seen = []
    deadline = time.monotonic() + timeout
    while True:
        msg = await _recv(ws, max(deadline - time.monotonic(), 0.1))
        seen.append(msg)
        if msg["type"] == kind:
            return msg, seen


def _keys(**held) -> str:
    return json.dumps({"type": "keys", **{k: held.get(k, False) for k in ("up", "down", "left", "right")}})


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # low selfishness factors keep the scripted drives from ending early in a collision
    protocol = quick_protocol(grace_period_s=1.5, symmetric_start=True, alphas=[0.2, 0.4])
    with live_server(tmp_path_factory.mktemp("drive"), protocol=protocol, pool_size=2) as srv:
        yield srv


def test_a_whole_trial_with_scripted_keys_is_stored(server):
    client = httpx.Client()
    token = join_and_reach_trial(server, client)

    async def drive():
        async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws:
            hello = await _recv(ws)
            assert hello["type"] == "hello" and hello["practice"] and not hello["resumed"]
            first = await _recv(ws)
            assert first["type"] == "frame" and first["tick"] == 0
            assert first["human"]["lane"] != hello["human"]["goal_lane"]
            countdown, _ = await _until(ws, "countdown")
            assert countdown["seconds"] == 1
            # longitudinal keys only: the human stays in its lane, whatever the robot does. Each key is
            # held until the frames show the server applied it (the car sped up, then slowed down), so
            # a slow client cannot press and let go between two of the server's ticks
            turn = "down"
            frames, phase, v_at = [], 0, None
            while True:
                msg = await _recv(ws)
                if msg["type"] == "trial_end":
                    break
                assert msg["type"] == "frame"
                frames.append(msg)
                v = msg["human"]["v"] if msg["human"] else None
                if phase == 0 and msg["tick"] >= 1:
                    await ws.send(_keys(up=True))
                    phase, v_at = 1, v
                elif phase == 1 and v is not None and v > v_at + 0.5:  # sped up: "up" was applied
                    await ws.send(_keys(**{turn: True}))
                    phase, v_at = 2, v
                elif phase == 2 and v is not None and v < v_at - 0.5:  # slowed down: so was the turn
                    await ws.send(_keys())
                    phase = 3
            with pytest.raises(websockets.ConnectionClosedOK):
                await ws.recv()
            assert ws.close_code == 1000
            return hello, frames, msg, turn

    hello, frames, end, turn = asyncio.run(drive())
    assert end["outcome"] in ("completed", "collision", "timeout") and end["next_step"] == "questions"
    assert [f["tick"] for f in frames] == list(range(1, len(frames) + 1))  # no tick missed
    state = client.get(f"{server.base}/api/p/{token}/state").json()
    assert state["step"] == "questions" and state["trial_index"] == 0
    r = client.post(f"{server.base}/api/p/{token}/answers", json={"trial_index": 0, "q1": 2, "q2": 1,
                                                                   "response_time_s": 1.0})
    assert r.json()["step"] == "trial" and r.json()["trial_index"] == 1
    db = server.db()
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        trial = s.scalar(select(Trial).where(Trial.participant_id == p.id, Trial.index == 0))
        assert trial.practice and trial.outcome == end["outcome"] and trial.world == "sumo"
        ticks = s.scalars(select(Tick).where(Tick.trial_id == trial.id).order_by(Tick.tick)).all()
        assert [t.tick for t in ticks] == list(range(len(frames) + 1))
        assert ticks[-1].t == pytest.approx(frames[-1]["t"])
        assert ticks[len(frames)].human_y == pytest.approx(frames[-1]["human"]["y"] if frames[-1]["human"]
                                                           else ticks[len(frames)].human_y, abs=1e-3)
        held = [t.keys for t in ticks[1:]]
        assert "up" in held and turn in held
        first_up, first_turn = held.index("up"), held.index(turn)
        assert first_up < first_turn  # the order the keys were pressed in
        for t in ticks[1:]:
            if t.human_action is not None:
                keys = dict.fromkeys(("up", "down", "left", "right"), False) | dict.fromkeys(
                    [k for k in t.keys.split("+") if k], True)
                assert t.human_action == action_from_keys(**keys).label
            assert t.robot_action is None or t.planner_elapsed_ms is not None
        assert trial.response.q1 == 2 and trial.response.q2 == 1
        kinds = [e.kind for e in s.scalars(select(Event).where(Event.participant_id == p.id))]
        assert "connect" in kinds
    db.dispose()


def test_a_dropped_connection_pauses_and_resumes(server):
    client = httpx.Client()
    token = join_and_reach_trial(server, client)

    async def drive():
        ws = await websockets.connect(f"{server.ws_base}/ws/p/{token}")
        await _until(ws, "countdown")
        for _ in range(3):
            frame, _ = await _until(ws, "frame")
        paused_at = frame["tick"]
        await ws.close()
        await asyncio.sleep(0.6)
        async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws2:
            hello = await _recv(ws2)
            assert hello["type"] == "hello" and hello["resumed"]
            current = await _recv(ws2)
            # the drive stopped where the socket dropped: at or after the last frame this client read
            # (the server may have sent a few more that a slow client had not read yet), never before
            assert current["type"] == "frame" and current["tick"] >= paused_at
            paused = await _recv(ws2)
            assert paused["type"] == "paused"
            countdown, _ = await _until(ws2, "countdown")
            after, _ = await _until(ws2, "frame")
            assert after["tick"] == current["tick"] + 1  # the trial goes on where it stopped
            await ws2.send(_keys(up=True))
            end, _ = await _until(ws2, "trial_end", timeout=60)
            return end

    end = asyncio.run(drive())
    assert end["outcome"] != "aborted"
    db = server.db()
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        kinds = [e.kind for e in s.scalars(select(Event).where(Event.participant_id == p.id).order_by(Event.id))]
        assert kinds[kinds.index("connect"):][:3] == ["connect", "disconnect", "resume"]
    db.dispose()


def test_past_the_grace_period_the_trial_is_aborted_and_kept(server):
    client = httpx.Client()
    token = join_and_reach_trial(server, client)

    async def drive():
        async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws:
            await _until(ws, "countdown")
            for _ in range(6):
                await _until(ws, "frame")

    asyncio.run(drive())
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        state = client.get(f"{server.base}/api/p/{token}/state").json()
        if state["trial_index"] == 1:
            break
        time.sleep(0.2)
    assert state["step"] == "trial" and state["trial_index"] == 1  # no questions for an aborted trial
    db = server.db()
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        trial = p.trials[0]
        assert trial.outcome == "aborted" and trial.response is None
        n = len(s.scalars(select(Tick).where(Tick.trial_id == trial.id)).all())
        assert n >= 6  # what was driven is kept
    db.dispose()


def test_bad_socket_input_gets_close_codes(server):
    client = httpx.Client()
    token = join_and_reach_trial(server, client)

    async def closed_with(path: str, send: list[str] | None = None, flood: int = 0) -> tuple[int, str]:
        async with websockets.connect(f"{server.ws_base}{path}", max_size=2**20) as ws:
            for text in send or []:
                await ws.send(text)
            for _ in range(flood):
                await ws.send(_keys())
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            except websockets.ConnectionClosed:
                return ws.close_code, ws.close_reason

    async def run():
        assert (await closed_with("/ws/p/unknown"))[0] == 4404
        code, reason = await closed_with(f"/ws/p/{token}", ["not json"])
        assert code == 4400 and "not JSON" in reason
        code, reason = await closed_with(f"/ws/p/{token}", [json.dumps({"type": "keys", "up": "yes"})])
        assert code == 4400 and "up" in reason
        code, reason = await closed_with(f"/ws/p/{token}", [json.dumps({"type": "teleport"})])
        assert code == 4400
        assert (await closed_with(f"/ws/p/{token}", ["x" * 5000]))[0] == 1009
        assert (await closed_with(f"/ws/p/{token}", flood=200))[0] == 4429
        # one live connection per participant: the newer one takes over
        first = await websockets.connect(f"{server.ws_base}/ws/p/{token}")
        await _recv(first)
        second = await websockets.connect(f"{server.ws_base}/ws/p/{token}")
        hello = await _recv(second)
        assert hello["type"] == "hello"
        with pytest.raises(websockets.ConnectionClosed):
            while True:
                await asyncio.wait_for(first.recv(), 10)
        assert first.close_code == 4000
        await second.close()

    asyncio.run(run())
    db = server.db()
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        assert p.step == "trial" and p.current_trial_index == 0  # nothing moved
        assert all(t.response is None for t in p.trials)
    db.dispose()


def test_the_socket_refuses_a_participant_who_is_not_driving(server):
    client = httpx.Client()
    r = client.get(server.base + server.study_link, follow_redirects=False)
    token = r.headers["location"].rsplit("/", 1)[1]

    async def run():
        async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws:
            msg = await _recv(ws)
            assert msg["type"] == "error" and msg["code"] == "wrong_step"
            with pytest.raises(websockets.ConnectionClosed):
                await ws.recv()
            return ws.close_code

    assert asyncio.run(run()) == 4409


def test_a_participants_next_trial_reuses_a_warm_worker(server):
    client = httpx.Client()
    token = join_and_reach_trial(server, client)

    async def one_trial():
        async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws:
            await _until(ws, "countdown")
            await ws.send(_keys(up=True))
            end, _ = await _until(ws, "trial_end", timeout=60)
            return end

    before = server.ops("status")
    for index in range(2):
        asyncio.run(one_trial())
        r = client.post(f"{server.base}/api/p/{token}/answers",
                        json={"trial_index": index, "q1": 1, "q2": 1, "response_time_s": 1.0})
        assert r.json()["trial_index"] == index + 1
    after = server.ops("status")
    # the pool keeps its idle workers topped up, but a finished trial's worker is reused, not replaced
    assert after["workers_spawned"] - before["workers_spawned"] <= 1
    assert after["idle_workers"] >= 2 and after["live_trials"] == 0
