"""Screen-out in a real headless Chromium against a real server: a participant who answers that they
hold no driving licence (the paper's protocol requires one) is thanked after the demographics, with a
code of their own, never reaches the instructions or a drive, stays there after a reload, and the
experimenter's dashboard counts them."""

from __future__ import annotations

import pytest

from server.auth import hash_password
from server.db import queries
from server.db.models import Event, Participant, Trial
from server.runtime import flow
from tests.browser.pages import join_and_answer_demographics, open_admin_page
from tests.integration.live_server import live_server

pytestmark = [pytest.mark.browser, pytest.mark.integration]

USERNAME, PASSWORD = "experimenter", "a long admin password"


def test_no_licence_is_screened_out_and_the_dashboard_counts_it(browser, tmp_path):
    # the paper's own study, as a fresh server creates it
    with live_server(tmp_path, pool_size=1, world="kinematic") as server:
        db = server.db()
        with db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        sockets: list[str] = []
        page.on("websocket", lambda ws: sockets.append(ws.url))
        join_and_answer_demographics(page, server.base + server.study_link + "?label=no-licence", gender="male",
                                     age=35, licence=False)

        page.wait_for_selector("#completion-code")
        text = page.inner_text("main")
        assert "Thank you" in text and "driving licence" in text and "no drives" in text
        code = page.inner_text("#completion-code")
        assert code.startswith(flow.SCREENED_OUT_PREFIX)
        assert page.inner_text("#progress") == "Finished"
        page.reload()
        page.wait_for_selector("#completion-code")
        assert page.inner_text("#completion-code") == code
        # never the instructions, never a drive
        assert page.locator("#instructions-start").count() == 0 and page.locator("canvas#road").count() == 0
        assert sockets == []
        with db.session() as s:
            p = s.scalars(queries.select(Participant).where(Participant.label == "no-licence")).one()
            assert p.step == "screened_out" and p.completion_code == code and p.driving_licence is False
            assert s.scalars(queries.select(Trial).where(Trial.participant_id == p.id)).all() == []
            assert [e.detail for e in s.scalars(queries.select(Event).where(
                Event.participant_id == p.id, Event.kind == "screened_out"))] == ["no driving licence"]
            public_id, study_id = p.public_id, p.study_id

        # the experimenter's dashboard counts them, says so in their row and lists the exclusion
        admin = open_admin_page(browser, server.base, USERNAME, PASSWORD, errors)
        admin.goto(f"{server.base}/admin#/studies/{study_id}/dashboard")
        admin.wait_for_selector("#card-screened-out")
        assert admin.inner_text("#card-screened-out .value") == "1"
        assert admin.inner_text("#card-completed .value") == "0"
        row = admin.inner_text(f"#dashboard tr[data-participant='{public_id}']")
        assert "screened out" in row and code in row
        assert "screened out after the demographics: no driving licence" in admin.inner_text("#dashboard")
        admin.screenshot(path=str(tmp_path / "dashboard.png"), full_page=True)
        assert errors == []
        db.dispose()
