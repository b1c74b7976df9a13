"""A node at its cap (`--max-workers`): the next participant's socket is refused with close 1013 and an
`error` "busy", nothing of theirs is stored or changed, the page says the server is busy (not that the
connection failed) and keeps trying on its jittered back-off, and drives once a worker is free.
A real server with one session worker at most, a real websocket client holding it, and the page in a
real headless Chromium."""

from __future__ import annotations

import asyncio
import json
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
import websockets

from server.db import queries
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import join_and_reach_trial, live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def _run(coro):
    """Run a websocket client to its end on a thread of its own: Playwright's sync API holds this
    thread's event loop."""
    with ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, coro).result()


async def _recv_json(ws, timeout_s: float = 60.0) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), timeout_s))


async def _hello_then_leave(url: str) -> dict:
    """Take the node's one worker (hello) and drop the socket: the worker stays bound, paused, for the
    grace period."""
    async with websockets.connect(url) as ws:
        return await _recv_json(ws)


async def _refused(url: str) -> tuple[list[dict], int, str]:
    seen = []
    async with websockets.connect(url) as ws:
        try:
            while True:
                seen.append(await _recv_json(ws))
        except websockets.ConnectionClosed:
            return seen, ws.close_code, ws.close_reason


async def _resume_and_drive_to_the_end(url: str) -> dict:
    async with websockets.connect(url) as ws:
        while True:
            msg = await _recv_json(ws, 120.0)
            if msg["type"] == "trial_end":
                return msg


def test_a_full_node_refuses_with_1013_and_the_page_drives_once_a_worker_is_free(browser, tmp_path):
    protocol = quick_protocol(countdown_s=1, grace_period_s=600.0, symmetric_start=True, alphas=[0.2])
    with live_server(tmp_path, protocol=protocol, pool_size=1, args=("--max-workers", "1")) as server:
        first = join_and_reach_trial(server, httpx.Client())
        hello = _run(_hello_then_leave(f"{server.ws_base}/ws/p/{first}"))
        assert hello["type"] == "hello"  # the one worker is bound to the first participant's trial

        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        join_and_answer_demographics(page, server.base + server.study_link + "?label=second")
        db = server.db()
        with db.session() as s:
            second = s.scalars(queries.select(queries.Participant).where(queries.Participant.label == "second")).one()
            token = second.token
        page.click("#instructions-start")
        page.wait_for_selector("#drive-message[data-reason='busy']:not([hidden])", timeout=120_000)
        assert "Many people are driving right now" in page.inner_text("#drive-message")
        assert page.is_hidden("#banner") or "Connection" not in page.inner_text("#banner")
        # what the page meets, seen from a plain client: an error "busy", then close 1013
        seen, code, reason = _run(_refused(f"{server.ws_base}/ws/p/{token}"))
        assert code == 1013 and "busy" in reason
        assert [m["type"] for m in seen] == ["error"] and seen[0]["code"] == "busy"
        with db.session() as s:  # refused: nothing of the second participant's stored or changed
            p = queries.participant_by_token(s, token)
            assert p.step == "trial" and p.current_trial_index == 0
            assert all(t.outcome is None for t in p.trials)
            assert queries.ticks_of(s, p.trials[0].id) == []

        # the first participant comes back and drives to the end: the worker is free again
        end = _run(_resume_and_drive_to_the_end(f"{server.ws_base}/ws/p/{first}"))
        assert end["type"] == "trial_end"
        # the page, still retrying, gets the worker and drives
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=180_000)
        page.wait_for_selector("#drive-message[data-reason='busy']", state="hidden", timeout=60_000)
        deadline = time.monotonic() + 120
        while True:  # the drive's ticks reach the database (the worker's writer flushes them in batches)
            with db.session() as s:
                p = queries.participant_by_token(s, token)
                stored = len(queries.ticks_of(s, p.trials[0].id))
                outcomes = [t.outcome for t in p.trials]
            if stored > 0 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert stored > 0 and "aborted" not in outcomes
        assert errors == []
        db.dispose()
