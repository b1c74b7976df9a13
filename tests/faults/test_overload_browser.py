"""The dashboard page says when a node is overloaded (issue 23): a real `merge-study serve`, a real
drive whose session worker is starved (SIGSTOP 3 s of every 4), the study's dashboard in Debian's
headless Chromium: the notice names the node and why while it is starved, and is gone once the drive
has ended (the drive itself runs to its end: tests/faults/test_faults.py)."""

from __future__ import annotations

import asyncio
import threading

import pytest

from tests.browser.conftest import browser  # noqa: F401  (the headless Chromium fixture)
from tests.faults.harness import Driver, FaultServer
from tests.faults.test_faults import _Dashboard, _protocol, _Starver

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def test_the_dashboard_page_says_when_the_node_is_overloaded(tmp_path, new_db, browser):  # noqa: F811
    srv = FaultServer(tmp_path, new_db("sqlite"), _protocol(slow=True)).start()
    try:
        _Dashboard(srv)  # the experimenter "ops"
        _, token = srv.participant()
        started, out = threading.Event(), {}

        async def drive():
            d = Driver(srv, token)
            await d.connect()
            await d.until_tick(3)
            started.set()
            out["end"] = await d.until("trial_end", timeout=240)

        # the drive's client in a thread of its own: Playwright's sync API holds this thread's event loop
        client = threading.Thread(target=lambda: asyncio.run(drive()), daemon=True)
        client.start()
        assert started.wait(120), "the drive did not start"
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.set_default_timeout(60_000)
        page.goto(srv.base + "/admin#/studies/1/dashboard")
        page.wait_for_url("**/admin/login**")
        page.fill("#username", "ops")
        page.fill("#password", "a long enough password")
        page.click("#login-submit")
        page.wait_for_selector("#node-loads")
        with _Starver(srv, stop_s=3.0, run_s=1.0, cycles=3):
            page.wait_for_selector("#node-overload", timeout=60_000)
            notice = page.inner_text("#node-overload")
            assert "(this one) is overloaded" in notice and "recent ticks missed" in notice, notice
            assert "overloaded" in page.inner_text("#node-loads")
        client.join(240)
        assert out.get("end", {}).get("outcome") not in (None, "aborted"), out
        page.wait_for_selector("#node-overload", state="detached", timeout=60_000)
        assert "ok" in page.inner_text("#node-loads")
        page.close()
    finally:
        srv.stop()
