"""A participant who presses nothing, in a real headless Chromium against a real server and worker,
through the practice drive (alpha 0.6, the paper's practice condition) and one analysed drive at the
first analysed drive: the robot, under the safety layer of the paper's protocol, never touches them."""

from __future__ import annotations

import pytest

from server.db import queries
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def _wait_out_the_drive_and_answer(page) -> None:
    page.wait_for_selector("canvas#road", state="visible", timeout=120_000)
    page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
    page.wait_for_selector('.answer[data-q="q1"][data-value="1"]', timeout=180_000)  # no key pressed
    page.click('.answer[data-q="q1"][data-value="1"]')
    page.click('.answer[data-q="q2"][data-value="1"]')
    page.click("#answers-submit")


def test_a_participant_who_presses_nothing_is_never_hit(browser, tmp_path):
    protocol = quick_protocol(countdown_s=1, trials=2, alphas=[1.0, 0.6])  # practice: 0.6, as the paper's
    assert protocol.planner.safety == "viable"
    with live_server(tmp_path, protocol=protocol, pool_size=1) as server:
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        join_and_answer_demographics(page, server.base + server.study_link + "?label=passive", gender="male", age=41)
        page.click("#instructions-start")
        _wait_out_the_drive_and_answer(page)  # the practice drive
        _wait_out_the_drive_and_answer(page)  # the first analysed drive
        assert errors == []
        db = server.db()
        with db.session() as s:
            p = s.scalars(queries.select(queries.Participant).where(queries.Participant.label == "passive")).one()
            drives = [t for t in p.trials if t.outcome is not None][:2]
            assert len(drives) == 2 and drives[0].practice and not drives[1].practice
            for t in drives:
                ticks = queries.ticks_of(s, t.id)
                assert {k.keys for k in ticks} == {""}  # nothing was pressed
                assert not any(k.collision for k in ticks), f"trial {t.index} (alpha {t.alpha}) touched"
                assert t.outcome != "collision" and t.collision is False and t.collision_cause is None
                assert t.safety == "viable"
                assert {k.human_action for k in ticks[1:] if k.human_action} == {"stay"}
        db.dispose()
