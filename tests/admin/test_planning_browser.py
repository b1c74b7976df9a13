"""The dashboard's planning section in headless Chromium against a real `merge-study serve`: the
experimenter computes the power curve of the study's protocol and sees it drawn, one line per test
(each also in the table with its smallest N)."""

from __future__ import annotations

import pytest

from server.auth import hash_password
from server.db import queries
from tests.admin.test_admin_browser import PASSWORD, USERNAME, browser  # noqa: F401 (the fixture)
from tests.integration.live_server import live_server

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def test_the_dashboard_draws_the_power_curve_of_its_protocol(tmp_path, browser):  # noqa: F811
    # niceness 0: on a loaded test machine a job below the test's own processes would crawl
    with live_server(tmp_path, pool_size=0, world="kinematic", env={"MERGE_STUDY_JOBS_NICE": "0"}) as server:
        db = server.db()
        with db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
            study_id = queries.list_studies(s)[0].id
        db.dispose()
        page = browser.new_page(viewport={"width": 1400, "height": 900}, bypass_csp=True)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.set_default_timeout(20_000)
        page.goto(server.base + "/admin")
        page.wait_for_url("**/admin/login**")
        page.fill("#username", USERNAME)
        page.fill("#password", PASSWORD)
        page.click("#login-submit")
        page.wait_for_selector("#new-study")
        page.goto(f"{server.base}/admin#/studies/{study_id}/dashboard")
        page.wait_for_selector("#power-population option[value='example']", state="attached")
        assert "fitted to the paper" in page.inner_text("#power-population option[value='paper']")
        assert page.inner_text("#power-state") == "not run yet"
        page.select_option("#power-population", "example")
        page.fill("#power-sizes", "2,3")
        page.fill("#power-replicates", "10")
        page.click("#power-run")
        page.wait_for_selector("#power-state .badge")
        page.wait_for_selector("#power-chart", timeout=600_000)  # the job's end: the chart is drawn
        assert "done" in page.inner_text("#power-state")
        lines = page.eval_on_selector_all("#power-chart polyline", "els => els.map(e => e.dataset.test)")
        rows = page.eval_on_selector_all("#power-out tbody tr", "els => els.map(e => e.dataset.test)")
        assert lines and lines == rows  # one line per test in the table, in its order
        assert page.eval_on_selector_all("#power-chart circle", "els => els.length") == 2 * len(lines)
        assert "N = 2" in page.inner_text("#power-out thead") and "N = 3" in page.inner_text("#power-out thead")
        assert errors == []
