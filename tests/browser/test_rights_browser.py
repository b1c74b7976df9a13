"""Participants' rights, the quota, the client's measurements and the pilot in a real headless Chromium
against a real server with a real worker, in one drive of the server:

- a participant drives the practice trial with the keyboard; the page's measurements of it are
  stored with plausible values (frame rate, the browser's own viewport, a round trip, the keyboard);
- during the next drive they follow the page's "Withdraw" link and confirm: the drive stops, their
  data are deleted (the protocol's rule), one audit row is written, and the page says they have
  withdrawn, also after a reload;
- a participant withdrawing while their driving socket is open gets close 4411;
- once the quota of completed participants is reached the join link shows "This study is full";
- a touch-only device is told before the consent that the study needs a keyboard or a gamepad;
- the experimenter sees the quota, deletes a participant's data with a reason from the dashboard
  (the audit lists both deletions, the participant's page says their data were removed) and starts
  a pilot run, which is the participant's pages, stored flagged pilot.
"""

from __future__ import annotations

import asyncio
import json
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import websockets
from sqlalchemy import select

from server.auth import hash_password
from server.db import queries
from server.db.models import ClientMeasurement, Deletion, Participant, Trial, utcnow
from tests.browser.pages import join_and_answer_demographics, open_admin_page
from tests.integration.live_server import join_and_reach_trial, live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

USERNAME, PASSWORD = "experimenter", "a long admin password"
VIEWPORT = {"width": 1200, "height": 700}


def _wait(fn, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while True:
        value = fn()
        if value or time.monotonic() > deadline:
            return value
        time.sleep(0.2)


async def _withdraw_while_driving(server, token: str) -> tuple[int, list[dict]]:
    """Open the driving socket, wait for the drive to move, withdraw over HTTP; returns the close code
    and the messages received after the withdrawal."""
    async with websockets.connect(f"{server.ws_base}/ws/p/{token}") as ws:
        while True:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 15))
            if msg["type"] == "frame" and msg["tick"] > 2:
                break
        reply = await asyncio.to_thread(httpx.post, f"{server.base}/api/p/{token}/withdraw",
                                        json={"confirm": True}, timeout=30)
        assert reply.status_code == 200 and reply.json()["step"] == "withdrawn"
        after = []
        try:
            while True:
                after.append(json.loads(await asyncio.wait_for(ws.recv(), 15)))
        except websockets.ConnectionClosed as closed:
            return closed.rcvd.code, after


def test_withdrawal_deletion_quota_measurements_and_pilot_in_the_browser(browser, tmp_path):
    protocol = quick_protocol(countdown_s=1, trials=2, symmetric_start=True, alphas=[0.2, 0.4])
    protocol = protocol.model_copy(update={"recruitment": protocol.recruitment.model_copy(
        update={"max_completed": 1})})
    assert protocol.rights.on_withdraw == "delete"  # the paper's protocol's rule
    with live_server(tmp_path, protocol=protocol, pool_size=1, world="kinematic") as server:
        db = server.db()
        with db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
        errors: list[str] = []
        page = browser.new_page(viewport=VIEWPORT)
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        join_and_answer_demographics(page, server.base + server.study_link + "?label=driver")
        assert page.locator("#withdraw-link").is_visible()
        page.click("#instructions-start")
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
        page.keyboard.down("ArrowUp")
        page.wait_for_timeout(600)
        page.keyboard.up("ArrowUp")
        page.wait_for_selector('.answer[data-q="q1"][data-value="2"]', timeout=180_000)

        # the page's measurements of the practice drive
        with db.session() as s:
            driver = s.scalars(select(Participant).where(Participant.label == "driver")).one()
            driver_id, driver_public = driver.id, driver.public_id

        def measured():
            with db.session() as s:
                return s.scalars(select(ClientMeasurement).join(Trial).where(Trial.participant_id == driver_id)
                                 ).first()
        c = _wait(measured)
        assert c is not None, "no client measurements stored"
        assert c.fps_median > 0 and c.fps_p5 > 0 and c.fps_p5 <= c.fps_median and c.frames > 10
        assert (c.viewport_w, c.viewport_h) == (VIEWPORT["width"], VIEWPORT["height"])
        assert c.device_pixel_ratio == page.evaluate("window.devicePixelRatio")
        assert c.tz_offset_min == page.evaluate("new Date().getTimezoneOffset()")
        assert c.rtt_samples >= 1 and 0 <= c.rtt_median_ms <= c.rtt_max_ms < 5000
        assert c.keyboard_used and not c.touch_only and "Chrome" in c.user_agent
        assert c.frame_gaps >= 0 and c.blur_s >= 0 and c.hidden_s >= 0

        # the next drive: withdraw from the page while it runs
        page.click('.answer[data-q="q1"][data-value="2"]')
        page.click('.answer[data-q="q2"][data-value="1"]')
        page.click("#answers-submit")
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
        page.click("#withdraw-link")
        page.wait_for_selector("#withdraw-confirm")
        assert "deleted" in page.inner_text("#withdraw-text")
        page.click("#withdraw-confirm")
        page.wait_for_selector("#message-withdrawn", timeout=120_000)
        assert "withdrawn" in page.inner_text("main").lower() and not page.locator("#withdraw-link").is_visible()
        page.reload()
        page.wait_for_selector("#message-withdrawn")
        with db.session() as s:
            p = s.get(Participant, driver_id)
            assert p.step == "withdrawn" and p.data_deleted_at is not None and p.gender is None
            assert s.scalars(select(Trial).where(Trial.participant_id == driver_id)).all() == []
            assert [(d.participant_public_id, d.kind) for d in s.scalars(select(Deletion))] == [
                (driver_public, "withdrawal")]

        # over the socket: withdrawing while driving closes it with 4411
        client = httpx.Client()
        socket_token = join_and_reach_trial(server, client, "?label=socket")
        with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's event loop
            code, after = pool.submit(asyncio.run, _withdraw_while_driving(server, socket_token)).result()
        assert code == 4411 and after[-1] == {"type": "error", "code": "withdrawn",
                                              "message": "the drive was stopped: you have left the study"}
        # a participant who only read the consent; then the quota is reached by one who completed
        r = client.get(server.base + server.study_link + "?label=reader", follow_redirects=False)
        reader_token = r.headers["location"].rsplit("/", 1)[1]
        with db.session() as s:
            study = s.scalars(select(Participant).where(Participant.label == "reader")).one().study
            done = queries.create_participant(s, study, label="done")
            done.step, done.completed_at, done.completion_code = "debrief", utcnow(), "MS-DONE0001"
            reader_public = s.scalars(select(Participant).where(Participant.label == "reader")).one().public_id
            study_id = study.id
        full = browser.new_page(viewport=VIEWPORT)
        full.goto(server.base + server.study_link + "?label=late")
        assert "This study is full" in full.inner_text("body")
        with db.session() as s:
            assert s.scalars(select(Participant).where(Participant.label == "late")).all() == []

        # a touch-only device is told before the consent that a keyboard is needed; a laptop is not
        phone = browser.new_context(viewport={"width": 390, "height": 800}, has_touch=True, is_mobile=True)
        touch = phone.new_page()
        touch.goto(f"{server.base}/p/{reader_token}")
        touch.wait_for_selector("#consent-agree")
        assert "needs a keyboard or a gamepad" in touch.inner_text("#keyboard-notice")
        assert page.evaluate("matchMedia('(any-pointer: fine)').matches")
        phone.close()

        # the experimenter: quota, deletion with a reason, the audit, a pilot
        admin = open_admin_page(browser, server.base, USERNAME, PASSWORD, errors)
        admin.goto(f"{server.base}/admin#/studies/{study_id}/dashboard")
        admin.wait_for_selector("#card-quota")
        assert admin.inner_text("#card-quota .value") == "1 / 1"
        assert "quota reached" in admin.inner_text("#card-quota")
        admin.click(f".delete-participant[data-participant='{reader_public}']")
        admin.click("#delete-confirm")  # no reason: refused on the page
        assert "reason" in admin.inner_text("#delete-error")
        admin.fill("#delete-reason", "consent form signed on paper was withdrawn")
        admin.click("#delete-confirm")
        admin.wait_for_selector("#deletions tbody tr:nth-child(3)")
        audit = admin.inner_text("#deletions")
        assert "consent form signed on paper was withdrawn" in audit and USERNAME in audit
        assert audit.count("withdrawal") == 2 and audit.count("experimenter") == 2  # kind and actor
        reader = browser.new_page(viewport=VIEWPORT)
        reader.goto(f"{server.base}/p/{reader_token}")
        reader.wait_for_selector("#message-removed")

        with admin.expect_popup() as popup:
            admin.click("#start-pilot")
        popup.value.close()
        pilot_url = admin.get_attribute("#pilot-link", "href")
        pilot = browser.new_page(viewport=VIEWPORT)
        pilot.goto(pilot_url)
        pilot.wait_for_selector("#consent-agree")
        with db.session() as s:
            pilots = s.scalars(select(Participant).where(Participant.pilot.is_(True))).all()
            assert len(pilots) == 1 and all(p.label == f"pilot by {USERNAME}" for p in pilots)
            assert len(s.scalars(select(Deletion)).all()) == 3
        assert errors == []
        db.dispose()
