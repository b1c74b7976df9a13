"""A participant in a real headless Chromium, against a real server with a real worker: consent,
demographics, the practice and one trial driven with real key presses, Q1/Q2, and what the driving
canvas shows (checked by its pixels)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from server.db import queries
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def _hex(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])


def _pixels_near(img: np.ndarray, colour: str, tol: int) -> int:
    return int((np.abs(img[..., :3].astype(int) - _hex(colour)).max(axis=-1) <= tol).sum())


def _drive_and_answer(page, keys: list[tuple[str, float]], q1: int, q2: int) -> None:
    page.wait_for_selector("canvas#road", state="visible", timeout=120_000)
    page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)  # "Go!": moving
    for key, seconds in keys:
        page.keyboard.down(key)
        page.wait_for_timeout(seconds * 1000)
        page.keyboard.up(key)
    page.wait_for_selector(f'.answer[data-q="q1"][data-value="{q1}"]', timeout=180_000)
    page.click(f'.answer[data-q="q1"][data-value="{q1}"]')
    page.click(f'.answer[data-q="q2"][data-value="{q2}"]')
    page.click("#answers-submit")


def test_a_participant_takes_part_in_the_browser(browser, tmp_path):
    # low selfishness factors: the robot yields rather than merging into a human who does not, so the
    # drives last long enough for the scripted keys (see the planner notes on non-cooperating humans)
    protocol = quick_protocol(countdown_s=1, symmetric_start=True, trials=2, alphas=[0.2, 0.4])
    with live_server(tmp_path, protocol=protocol, pool_size=1) as server:
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        join_and_answer_demographics(page, server.base + server.study_link + "?label=browser")
        page.click("#instructions-start")

        # the practice drive: wait until both cars move, then look at the canvas
        page.wait_for_selector("canvas#road", state="visible", timeout=120_000)
        # (selectors, not a JavaScript predicate: the page's Content-Security-Policy forbids eval)
        page.wait_for_selector("#hud-distance:text-matches('[0-9]')", timeout=120_000)
        page.keyboard.down("ArrowUp")
        page.wait_for_timeout(1500)
        shot = np.array(Image.open(io.BytesIO(page.locator("canvas#road").screenshot())).convert("RGB"))
        page.keyboard.up("ArrowUp")
        db = server.db()
        with db.session() as s:
            p = queries.participant_by_public_id(s, s.scalars(
                queries.select(queries.Participant).where(queries.Participant.label == "browser")).one().public_id)
            robot_colour = p.trials[0].robot_colour
        car_area = 0.5 * 5.0 * 1.8  # half a car at >= 1 px per metre squared, a loose lower bound
        assert shot.shape[0] > 300 and shot.shape[1] > 300
        assert _pixels_near(shot, robot_colour, 12) > car_area * 20, "the other car is not drawn"
        assert _pixels_near(shot, protocol.start.human_colour, 1) > car_area * 20, "the participant's car is not drawn"
        assert _pixels_near(shot, "#464b52", 6) > shot.shape[0] * shot.shape[1] * 0.02, "no road"

        # the end: a neutral message, true whatever the outcome, then the questions
        end = page.wait_for_selector("#drive-message:has-text('The drive is over')", timeout=180_000)
        detail = end.inner_text()
        assert any(why in detail for why in ("Both cars have passed the end of the road.", "The cars touched.",
                                              "The time for this drive ran out.")), detail
        assert "finished" not in detail.lower() and "success" not in detail.lower()
        page.wait_for_selector('.answer[data-q="q1"][data-value="2"]', timeout=180_000)
        page.click('.answer[data-q="q1"][data-value="2"]')
        page.click('.answer[data-q="q2"][data-value="1"]')
        page.click("#answers-submit")

        # the first analysed drive, with real key presses
        _drive_and_answer(page, [("ArrowUp", 0.5), ("ArrowDown", 0.5)], q1=0, q2=2)
        page.wait_for_selector("canvas#road", state="visible", timeout=120_000)  # the second drive starts
        assert errors == []
        with db.session() as s:
            p = queries.participant_by_public_id(s, p.public_id)
            assert (p.gender, p.age, p.driving_licence) == ("female", 29, True)
            t0, t1 = p.trials[0], p.trials[1]
            assert t0.practice and not t1.practice
            assert t0.outcome in ("completed", "collision", "timeout") and t1.outcome is not None
            assert (t0.response.q1, t0.response.q2) == (2, 1) and (t1.response.q1, t1.response.q2) == (0, 2)
            keys0 = [t.keys for t in queries.ticks_of(s, t0.id)]
            keys1 = [t.keys for t in queries.ticks_of(s, t1.id)]
            assert "up" in keys0
            assert "up" in keys1 and "down" in keys1 and keys1.index("up") < keys1.index("down")
            actions1 = [t.human_action for t in queries.ticks_of(s, t1.id)]
            assert "accelerate" in actions1 and "decelerate" in actions1
        db.dispose()
