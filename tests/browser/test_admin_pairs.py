"""The admin side of human partners (issue 29) in real headless Chromium against a real `merge-study
serve`: the dashboard's lobby panel shows a participant who waits (by public id, with their wait); a
session bot then arrives and pairs with them, and the spectator page shows the pair's drive live (both
participants, both cars' held keys); the trials list shows the partner kind, and the replay of the
pair's drive labels both cars with their participants and shows both key streams per tick, from the
first participant's row and from the second's (which opens the shared drive). The new panels pass axe.
Every wait is on the page's, the socket's or the database's state, never on the clock."""

from __future__ import annotations

import asyncio
import json
import threading

import httpx
import pytest
import websockets

from server.auth import hash_password
from server.bots.client import BotResult, run_bots
from server.bots.virtual import HumanSpec
from server.db import queries
from tests.browser import axe
from tests.integration.live_server import join_and_reach_trial, live_server
from tests.pairing.helpers import pair_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

USERNAME, PASSWORD = "experimenter", "a long admin password"
WAIT_MS = 120_000
HUMAN = HumanSpec("collaborative", {"selfishness": 0.5})
KEYS_UP = {"type": "keys", "up": True, "down": False, "left": False, "right": False, "seq": 1}


class Waiter(threading.Thread):
    """A participant's raw driving socket on its own thread (Playwright's sync API holds this thread's
    loop): it waits in the lobby (`waiting` set), and once `go` is set a bot arrives and pairs with it;
    it holds Up throughout the pair's drive and returns at its trial_end."""

    def __init__(self, srv, token: str):
        super().__init__(daemon=True)
        self.srv, self.token = srv, token
        self.waiting, self.go = threading.Event(), threading.Event()
        self.result: object = None

    def run(self) -> None:
        try:
            self.result = asyncio.run(self._scenario())
        except Exception as exc:  # reported by the test
            self.result = exc
            self.waiting.set()

    async def _scenario(self):
        link = self.srv.study_link.rsplit("/", 1)[1]
        async with websockets.connect(f"{self.srv.ws_base}/ws/p/{self.token}") as ws:
            assert json.loads(await ws.recv())["type"] == "lobby"
            self.waiting.set()
            await asyncio.to_thread(self.go.wait, 300)
            bot = asyncio.create_task(run_bots(self.srv.base, [HUMAN], study_link=link, seed=5))
            while json.loads(await ws.recv())["type"] != "hello":
                pass
            await ws.send(json.dumps(KEYS_UP))
            while json.loads(await ws.recv())["type"] != "trial_end":
                pass
        return await bot


def test_the_lobby_panel_and_the_replay_of_a_pairs_drive(browser, tmp_path):
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=120.0, time_cap_s=12.0, road_m=200.0)) as srv:
        db = srv.db()
        with db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
            sid = queries.list_studies(s)[0].id
        token = join_and_reach_trial(srv, httpx.Client())
        with db.session() as s:
            me = queries.participant_by_token(s, token).public_id
        waiter = Waiter(srv, token)
        waiter.start()
        assert waiter.waiting.wait(120) and waiter.result is None, waiter.result

        page = browser.new_context(viewport={"width": 1400, "height": 900}, bypass_csp=True).new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.set_default_timeout(WAIT_MS)
        page.goto(srv.base + f"/admin#/studies/{sid}/dashboard")
        page.wait_for_url("**/admin/login**")
        page.fill("#username", USERNAME)
        page.fill("#password", PASSWORD)
        page.click("#login-submit")
        page.wait_for_function("() => location.pathname === '/admin'", polling=100)  # back where it was going
        report: dict[str, list[dict]] = {}

        # the dashboard's lobby panel: the waiting participant, by public id, with their wait
        page.goto(srv.base + f"/admin#/studies/{sid}/dashboard")
        row = page.wait_for_selector(f'#lobby tr[data-waiting="{me}"]')
        assert me[:8] in row.inner_text() and "of 120 s" in row.inner_text()
        assert page.inner_text("#card-lobby-waiting .value") == "1"
        assert "Timeout 120 s" in page.inner_text("#lobby")
        axe.check(page, "dashboard with the lobby", report)

        # spectate: the page waits for the participant's drive; a bot arrives and pairs with them
        page.goto(srv.base + f"/admin#/live/{me}")
        page.wait_for_selector("#spectator-canvas")
        waiter.go.set()  # the pair's drive runs to its end; the spectator page connects when it is live
        page.wait_for_function("() => document.querySelector('#keys-own')?.textContent === 'up'", polling=100)
        spectated = page.inner_text("#spectator-pair")
        assert me[:8] in spectated and "human" in spectated
        assert page.inner_text("#keys-partner") != "robot drives (participant left)"
        # the camera follows the partner's car, not a robot's
        assert page.inner_text('#camera option[value="robot"]') == "Follow P2 (the partner)"
        assert page.is_hidden("#spectator-estimate-panel")  # no robot drives, nobody estimates
        page.wait_for_function("() => /human partner \\(α [0-9.]+ on a takeover\\)/"
                               ".test(document.querySelector('#spectator-info')?.textContent ?? '')", polling=100)
        axe.check(page, "spectating a pair's drive", report)
        waiter.join(300)
        assert isinstance(waiter.result, list), waiter.result
        [bot] = waiter.result
        assert isinstance(bot, BotResult) and bot.trials[0].partner == "human"
        # the lobby panel, refreshed: one pair formed, nobody waiting
        page.goto(srv.base + f"/admin#/studies/{sid}/dashboard")
        page.wait_for_function("() => document.querySelector('#card-lobby-pairs .value')?.textContent === '1'",
                               polling=200)
        assert page.inner_text("#card-lobby-waiting .value") == "0"
        db.dispose()

        # the trials list: the partner kind of both rows
        page.goto(srv.base + f"/admin#/studies/{sid}/trials")
        page.wait_for_function("() => document.querySelectorAll('td[data-partner=\"human\"]').length === 2",
                               polling=200)
        api = page.evaluate("async (sid) => (await (await fetch(`/api/admin/studies/${sid}/trials`)).json()).rows",
                            sid)
        by_who = {t["public_id"]: t for t in api}
        other = by_who[me]["partner_public_id"]
        host_id, guest_id = by_who[me]["trial_id"], by_who[other]["trial_id"]
        assert by_who[other]["drive_trial_id"] == host_id and by_who[me]["partner"] == "human"

        # the replay of the first's row: both cars named, both key streams at a tick mid-drive
        for trial_id, self_car in ((host_id, "P1"), (guest_id, "P2")):
            page.goto(srv.base + f"/admin#/trials/{trial_id}")
            pair = page.wait_for_selector("#replay-pair")
            text = pair.inner_text()
            assert me[:8] in text and other[:8] in text
            assert "human" in page.inner_text("#replay-partner") and "lobby wait" in page.inner_text("#replay-partner")
            # whose car is whose: the first drove P1, the second P2 (and this row's participant is named so)
            cars = page.eval_on_selector_all("#replay-pair td", "els => els.map((e) => e.textContent)")
            assert me[:8] in cars[0] and other[:8] in cars[1], cars
            assert "this participant" in cars[0 if self_car == "P1" else 1], cars
            # scrub to the drive's last quarter: the first held Up, the second's keys are stored (not the robot's)
            page.evaluate("() => { const s = document.querySelector('#replay-scrub');"
                          " s.value = String(Number(s.min) + 0.75 * (Number(s.max) - Number(s.min)));"
                          " s.dispatchEvent(new Event('input')); }")
            page.wait_for_function("() => document.querySelector('#replay-keys-p1')?.textContent === 'up'",
                                   polling=100)
            assert page.inner_text("#replay-keys-p2") != "robot drove"
            # nobody left, so no robot drove either car: no robot or estimate is described
            assert "no robot drove" in page.inner_text("#replay-robot")
            assert page.query_selector("#replay-estimate-panel") is None
            assert "200 m road, human partner (α 0.6 on a takeover)" in page.inner_text("body")
            if trial_id == guest_id:
                assert page.query_selector(f'#replay-subtitle a[href="#/trials/{host_id}"]') is not None
            axe.check(page, f"replay of a pair's drive ({self_car})", report)
        axe.assert_clean(report)
        assert errors == []
