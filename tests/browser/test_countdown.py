"""The countdown's "Go!" in a real headless Chromium against a real server with a real worker, when
the drive is slow to move: the page's WebSocket goes through Playwright's WebSocket route, which holds
back the first frames after the countdown for longer than the page shows its last number. "Go!" must
still come with the first frame that moves (a slow machine: a worker starting, SUMO loading)."""

from __future__ import annotations

import json
import threading
import time

import pytest

from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

HOLD_S = 2.5  # longer than the page keeps its last number up (web/participant/drive.js, 1.6 s)


def test_go_comes_with_the_first_moving_frame_even_when_it_is_late(browser, tmp_path):
    protocol = quick_protocol(countdown_s=1, symmetric_start=True, trials=1, alphas=[0.2])
    held = {"frames": 0, "since": None, "go_at": None}
    lock = threading.Lock()

    def route(ws):
        server = ws.connect_to_server()

        def to_page(message):
            msg = json.loads(message) if isinstance(message, str) else {}
            with lock:
                if msg.get("type") == "countdown":
                    held["since"] = time.monotonic()
                elif (msg.get("type") == "frame" and held["since"] is not None
                      and time.monotonic() - held["since"] < HOLD_S):
                    held["frames"] += 1
                    return  # held back: the page sees no frame for HOLD_S after the last number
            ws.send(message)

        server.on_message(to_page)
        ws.on_message(lambda message: server.send(message))

    with live_server(tmp_path, protocol=protocol, pool_size=1) as live:
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        page.route_web_socket("**/ws/**", route)
        join_and_answer_demographics(page, live.base + live.study_link + "?label=late")
        page.click("#instructions-start")
        page.wait_for_selector("canvas#road", state="visible", timeout=120_000)
        page.wait_for_selector("#countdown:not([hidden])", state="attached", timeout=120_000)
        # the last number goes (after 1.6 s) while the frames are held back, and "Go!" comes after
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
        assert page.text_content("#countdown") == "Go!"
        with lock:
            assert held["frames"] > 0, "no frame was held back: the check did not test a late drive"
        page.close()
        assert errors == []
