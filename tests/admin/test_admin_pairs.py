"""The admin side of human partners (issue 29), through a real `merge-study serve` (SUMO, real uvicorn on
loopback): the lobby route and the dashboard's lobby (who waits, by public id), the live list and the
spectator socket of a pair's drive (both participants, the keys that drove both cars at each frame's
tick), and the stored pair's drive in the trials list and the replay (both key streams, whose car is
whose, the second's row opening the shared record). The routes need a logged-in experimenter."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
import websockets
from fastapi.testclient import TestClient

from server.auth import hash_password
from server.bots.client import BotResult, run_bots
from server.bots.virtual import HumanSpec
from server.db import queries
from tests.admin.conftest import PASSWORD, USERNAME
from tests.integration.live_server import join_and_reach_trial, live_server
from tests.pairing.helpers import pair_protocol

pytestmark = pytest.mark.integration

HUMAN = HumanSpec("collaborative", {"selfishness": 0.5})
KEYS_UP = {"type": "keys", "up": True, "down": False, "left": False, "right": False, "seq": 1}


def test_the_lobby_route_needs_a_login_and_says_no_partners_for_the_paper(logged_in):
    admin_app, _ = logged_in
    sid = admin_app.default_study_id()
    r = TestClient(admin_app.app).get(f"/api/admin/studies/{sid}/lobby")
    assert r.status_code == 401 and r.json()["detail"]["code"] == "not_logged_in"
    r = admin_app.client.get(f"/api/admin/studies/{sid}/lobby")
    assert r.status_code == 200, r.text
    lobby = r.json()
    assert lobby["human_partners"] is False and lobby["waiting"] == [] and lobby["pairs"] == 0
    assert lobby["timeout_s"] is None and "wait_p50_s" in lobby and lobby["wait_p50_s"] is None
    # the paper's protocol without lobby activity: no lobby panel on the dashboard
    assert admin_app.client.get(f"/api/admin/studies/{sid}/dashboard").json()["lobby"] is None
    assert admin_app.client.get("/api/admin/studies/999999/lobby").status_code == 404


def _admin(srv) -> httpx.Client:
    db = srv.db()
    with db.session() as s:
        queries.create_admin(s, USERNAME, hash_password(PASSWORD))
    db.dispose()
    client = httpx.Client(base_url=srv.base, timeout=30)
    r = client.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
    assert r.status_code == 200, r.text
    return client


def _public_id(srv, token: str) -> str:
    db = srv.db()
    with db.session() as s:
        public_id = queries.participant_by_token(s, token).public_id
    db.dispose()
    return public_id


def test_the_admin_sees_the_lobby_the_pair_live_and_its_replay(tmp_path):
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=60.0, time_cap_s=8.0)) as srv:
        admin = _admin(srv)
        [study] = admin.get("/api/admin/studies").json()
        sid = study["id"]
        assert httpx.get(f"{srv.base}/api/admin/studies/{sid}/lobby").status_code == 401
        before = admin.get(f"/api/admin/studies/{sid}/lobby").json()
        assert before["human_partners"] is True and before["waiting"] == [] and before["timeout_s"] == 60.0
        assert admin.get(f"/api/admin/studies/{sid}/dashboard").json()["lobby"]["human_partners"] is True
        link = srv.study_link.rsplit("/", 1)[1]
        token = join_and_reach_trial(srv, httpx.Client())
        me = _public_id(srv, token)
        cookie = admin.cookies.get("ms_admin")

        async def scenario():
            ws = await websockets.connect(f"{srv.ws_base}/ws/p/{token}")
            assert json.loads(await ws.recv())["type"] == "lobby"  # sent once it is in the lobby
            lobby = (await asyncio.to_thread(admin.get, f"/api/admin/studies/{sid}/lobby")).json()
            dash = (await asyncio.to_thread(admin.get, f"/api/admin/studies/{sid}/dashboard")).json()
            bot = asyncio.create_task(run_bots(srv.base, [HUMAN], study_link=link, seed=5))
            while (msg := json.loads(await ws.recv()))["type"] != "hello":
                pass
            assert msg["partner"] == "human"
            await ws.send(json.dumps(KEYS_UP))  # the first participant holds Up throughout
            rows = (await asyncio.to_thread(admin.get, "/api/admin/live")).json()
            pairs_now = (await asyncio.to_thread(admin.get, f"/api/admin/studies/{sid}/lobby")).json()["pairs_now"]
            spectator = await websockets.connect(f"{srv.ws_base}/api/admin/live/{me}/ws",
                                                 additional_headers={"Cookie": f"ms_admin={cookie}"})
            watched = []

            async def watch():
                try:
                    while True:
                        watched.append(json.loads(await spectator.recv()))
                except websockets.ConnectionClosed:
                    return

            watcher = asyncio.create_task(watch())
            tapped = False
            while (msg := json.loads(await ws.recv()))["type"] != "trial_end":
                if not tapped and msg["type"] == "frame" and len(watched) >= 3:
                    # a tap of Right while Up is held: the tick it falls in drives with both, though the
                    # page holds only Up again by the time that tick's frame goes out
                    await ws.send(json.dumps({**KEYS_UP, "right": True, "seq": 2}))
                    await ws.send(json.dumps({**KEYS_UP, "seq": 3}))
                    tapped = True
            await ws.close()
            await asyncio.wait_for(watcher, 30)
            return lobby, dash, rows, pairs_now, watched, await bot

        lobby, dash, rows, pairs_now, watched, [r] = asyncio.run(scenario())
        assert isinstance(r, BotResult), r
        # the lobby while the first participant waited: them, by public id, with their wait
        [waiting] = lobby["waiting"]
        assert waiting["public_id"] == me and 0.0 <= waiting["waiting_s"] < 60.0 and waiting["connected"]
        assert waiting["timeout_s"] == 60.0 and waiting["trial_index"] == 0
        assert [w["public_id"] for w in dash["lobby"]["waiting"]] == [me]
        assert [p["status"] for p in dash["participants"] if p["public_id"] == me] == ["waiting for a partner"]
        # live: both members listed, each naming the other and their car
        live = {row["public_id"]: row for row in rows}
        assert live[me]["partner"] == "human" and live[me]["car"] == "human"
        other = live[me]["partner_public_id"]
        assert other != me and live[other]["partner"] == "human" and live[other]["car"] == "robot"
        assert live[other]["partner_public_id"] == me
        assert [(p["human_public_id"], p["robot_public_id"]) for p in pairs_now] == [(me, other)]
        # the spectator: a pair's hello, and frames with both cars' held keys (Up on the watched car)
        assert watched[0]["type"] == "hello" and watched[0]["partner"] == "human"
        keyed = [m["keys"] for m in watched if m["type"] == "frame" and m["tick"] > 0]
        assert keyed and all(set(k) == {"human", "robot"} for k in keyed)
        assert any(k["human"] == "up" for k in keyed)
        assert all(isinstance(k["robot"], str) for k in keyed)  # the partner's keys, never the robot's
        assert any(k["robot"] for k in keyed)  # the bot held something at some point

        # stored: the trials list shows the partner kind and the other participant
        table = admin.get(f"/api/admin/studies/{sid}/trials").json()["rows"]
        by_who = {t["public_id"]: t for t in table}
        assert by_who[me]["partner"] == by_who[other]["partner"] == "human"
        assert by_who[me]["partner_public_id"] == other and by_who[other]["partner_public_id"] == me
        host_id, guest_id = by_who[me]["trial_id"], by_who[other]["trial_id"]
        assert by_who[other]["drive_trial_id"] == host_id and by_who[me]["drive_trial_id"] is None
        assert by_who[me]["lobby_wait_s"] >= by_who[other]["lobby_wait_s"] >= 0.0
        # the replay of the first's row: both key streams per tick, whose car is whose
        host = admin.get(f"/api/admin/trials/{host_id}").json()
        ticks = host["ticks"]
        assert len(ticks["tick"]) > 5 and len(ticks["partner_keys"]) == len(ticks["keys"]) == len(ticks["tick"])
        assert all(k is not None for k in ticks["partner_keys"]) and "up" in ticks["keys"]
        assert host["drive"]["trial_id"] == host_id
        assert host["drive"]["human"] == {"public_id": me, "label": None, "trial_id": host_id, "left_tick": None}
        assert host["drive"]["robot"]["public_id"] == other and host["drive"]["robot"]["trial_id"] == guest_id
        # the second's row opens the shared drive: the same ticks, the same cars
        guest = admin.get(f"/api/admin/trials/{guest_id}").json()
        assert guest["trial"]["public_id"] == other and guest["drive"] == host["drive"]
        assert guest["ticks"]["tick"] == ticks["tick"] and guest["ticks"]["partner_keys"] == ticks["partner_keys"]
        assert guest["config"]["human"] == host["config"]["human"]
        # every frame the spectator got showed the keys that drove each car at its tick, as stored
        stored = dict(zip(ticks["tick"], zip(ticks["keys"], ticks["partner_keys"], strict=True), strict=True))
        shown = {m["tick"]: (m["keys"]["human"], m["keys"]["robot"]) for m in watched
                 if m["type"] == "frame" and m["tick"] > 0}
        assert shown and all(stored[t] == k for t, k in shown.items()), [(t, k, stored[t]) for t, k in shown.items()
                                                                        if stored[t] != k][:5]
        assert any("right" in human for human, _ in shown.values())  # the tap, seen by the spectator
        # the lobby's figures from the stored rows: one pair, nobody waiting, the waits
        after = admin.get(f"/api/admin/studies/{sid}/lobby").json()
        assert after["pairs"] == 1 and after["fallbacks"] == 0 and after["partners_left"] == 0
        assert after["waiting"] == [] and after["pairs_now"] == []
        assert after["wait_max_s"] >= after["wait_p95_s"] >= after["wait_p50_s"] >= 0.0
        assert after["node"]["paired"] == 1
