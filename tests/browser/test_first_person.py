"""The first-person view in a real headless Chromium (software WebGL: SwiftShader) against a real server
with a real worker: a drive with real key presses, and the canvas checked by its pixels where the
renderer's own projection says the other car is (ahead through the windscreen, behind in a mirror),
and its indicator blinking. A browser without WebGL is told so before the consent page."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from PIL import Image

from server.db import queries
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

INDICATOR_ON = "#ffe066"  # web/common/road.js, INDICATOR_COLOUR
INDICATOR_OFF = "#5a4a1a"  # web/common/firstperson.js, COLOURS.indicatorOff
FRAME = "() => window.__driveDebug?.frame ?? null"  # null once the drive's page has gone
GAP_M = 6.0  # the other car this far ahead or behind (centre to centre) is "ahead" or "behind"
CAR_LENGTH_M = 5.0  # the protocol's car.length_m
CLEAR_M = CAR_LENGTH_M + 1.0  # the other car this far ahead or behind is clear of the participant's
ROAD_M = 400.0  # the drives' road
FAR_M = 14.0  # ... and at most this far when the car is checked in its picture


def _rgb(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])


def _first_person_protocol():
    """Two drives in the first-person view (no practice; a 3 s countdown, in which the test holds its key
    down; a 400 m road, so that a drive is still running, and its picture drawn, while a slow machine
    looks at the indicator: a drive that has ended draws no more; a 60 s time cap), the cars starting
    side by side, the participant's at 15 m/s and the robot's at 12: one with a selfish robot
    (alpha 1), which does not hold back when the participant brakes, one with a considerate robot (alpha
    0.2), which lets a participant who speeds up pass (balanced: one of each, in either order)."""
    p = quick_protocol(countdown_s=3, trials=2, alphas=[0.2, 1.0], practice_road_m=ROAD_M, time_cap_s=60.0)
    return p.model_copy(update={
        "start": p.start.model_copy(update={"robot_speed_mean_mps": 12.0, "robot_speed_sd_mps": 0.0}),
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [ROAD_M]}),
        "schedule": p.schedule.model_copy(update={"practice_trials": 0, "assignment": "balanced"}),
        "view": p.view.model_copy(update={"views": ["first-person"]}),
    })


def _look(page, where: str, face: str, height: float = 0.675) -> dict | None:
    """Stop the drawing and return the last drawn frame with the screen position of the middle of the
    robot car's `face` ("rear" or "front": the body's box, 0.3-1.05 m up) and of its indicator lamps (front and rear, on
    the signalled side) in picture `where`; None without a robot. The drawing stays stopped until `_go_on`."""
    return page.evaluate("""([where, face, height, halfLength]) => {
        const d = window.__driveDebug;
        d.hold(true);
        const f = d.frame;
        if (!f || !f.robot || !f.human) return null;
        const v = d.view;
        const side = f.robot_signal;
        const lamp = (end) => {
            if (!side) return null;
            const p = v.lampPosition("robot", side, end);
            return p && v.project(p.x, p.y, p.height, where);
        };
        const faceY = f.robot.y + (face === "front" ? halfLength : -halfLength);
        return { human: f.human, robot: f.robot, signal: side, centre: v.project(f.robot.x, faceY, height, where),
                 front: lamp("front"), rear: lamp("rear"), face_y: faceY };
    }""", [where, face, height, CAR_LENGTH_M / 2])


def _go_on(page) -> None:
    page.evaluate("() => window.__driveDebug.hold(false)")


def _shot(page) -> np.ndarray:
    return np.array(Image.open(io.BytesIO(page.locator("canvas#road").screenshot())).convert("RGB")).astype(int)


def _share_near(img: np.ndarray, x: float, y: float, half: int, colour: str, tol: int) -> float:
    """Fraction of the pixels in the (2 half + 1)^2 box at (x, y) within `tol` of `colour` (each channel)."""
    xi, yi = int(round(x)), int(round(y))
    box = img[max(0, yi - half):yi + half + 1, max(0, xi - half):xi + half + 1]
    return float((np.abs(box - _rgb(colour)).max(axis=-1) <= tol).mean())


def _lamp_state(page, where: str, end: str) -> str | None:
    """"lit" or "dark" at the spot of the robot's signalling lamp (`end`: "front" or "rear") in picture
    `where`; None when it does not signal, the lamp is not in that picture, or the spot shows neither."""
    look = _look(page, where, end)
    try:
        spot = look and look[end]
        if not spot:
            return None
        img = _shot(page)
    finally:
        _go_on(page)
    if _share_near(img, spot["x"], spot["y"], 1, INDICATOR_ON, 60) >= 1 / 3:
        return "lit"
    if _share_near(img, spot["x"], spot["y"], 1, INDICATOR_OFF, 40) >= 1 / 3:
        return "dark"
    return None


# In the page, on every drawn picture until it finds one (or `stop`): the robot signalling, clear of the
# participant's car (CLEAR_M ahead or behind, so that no part of that car hides its lamp) on the watched
# side, with its lamp and the middle of that end of the car (6 px inside the picture: the car is in view,
# not just the lamp's point at a picture's edge) in one of `pictures`. There it freezes the drawn state at
# once and records the picture. Watched by the page itself, frame by frame, so that a loaded machine,
# slow to answer the test, cannot let the moment pass between two looks.
WATCH_LAMP = """([ahead, clear, pictures, end, halfLength, height]) => {
    const d = window.__driveDebug;
    const w = { frozen: null, stopped: false };
    window.__lampWatch = w;
    const inside = (p, r) => !!p && !!r && r.x + 6 <= p.x && p.x <= r.x + r.w - 6
                                      && r.y + 6 <= p.y && p.y <= r.y + r.h - 6;
    const look = () => {
        if (w.stopped || w.frozen || window.__driveDebug !== d) return;
        const f = d.frame, v = d.view;
        if (f && f.robot && f.human && f.robot_signal && v) {
            const gap = f.robot.y - f.human.y;
            if ((gap > 0) === ahead && Math.abs(gap) >= clear) {
                const faceY = f.robot.y + (end === "front" ? halfLength : -halfLength);
                for (const where of pictures) {
                    const p = v.lampPosition("robot", f.robot_signal, end);
                    const lamp = p && v.project(p.x, p.y, p.height, where);
                    if (lamp && inside(v.project(f.robot.x, faceY, height, where), v.rects[where])) {
                        d.freeze(true);
                        w.frozen = where;
                        return;
                    }
                }
            }
        }
        requestAnimationFrame(look);
    };
    requestAnimationFrame(look);
}"""


def _hold_key_until(page, key: str, ahead: bool, timeout_s: float, lamps: set) -> None:
    """Hold `key` until the robot is GAP_M ahead of (ahead=True) or behind the participant's car. On the
    way the page watches for the robot signalling clear of the participant's car with its lamp in a
    picture (its rear lamp through the windscreen when ahead, its front lamp in a mirror when behind:
    WATCH_LAMP) and freezes the drawing there; the test then adds what the lamp's spot shows over time to
    `lamps` (`_blink_states`), until both states are seen: the key stays held for that past GAP_M, up to
    FAR_M. `timeout_s` bounds the whole wait, which ends on the state, never on the clock."""
    pictures, end = (("main",), "rear") if ahead else (("rear", "left", "right"), "front")

    def arm() -> None:
        page.evaluate(WATCH_LAMP, [ahead, CLEAR_M, list(pictures), end, CAR_LENGTH_M / 2, 0.675])

    page.keyboard.down(key)
    try:
        if lamps != {"lit", "dark"}:
            arm()
        stop = time.monotonic() + timeout_s
        while time.monotonic() < stop:
            where = page.evaluate("() => window.__lampWatch?.frozen ?? null")
            if where and lamps != {"lit", "dark"}:
                lamps |= _blink_states(page, where, end, frozen=True)
                if lamps != {"lit", "dark"}:
                    arm()  # that frozen state had lost its signal: watch for the next one
                continue  # that took a while: look at the drive again
            f = page.evaluate(FRAME)
            if f and f.get("robot") and f.get("human"):
                gap = f["robot"]["y"] - f["human"]["y"]
                there = (gap > GAP_M) if ahead else (gap < -GAP_M)
                watching = f.get("robot_signal") and lamps != {"lit", "dark"} and (gap > 0) == ahead
                if there and (not watching or abs(gap) >= FAR_M):
                    return
            page.wait_for_timeout(60)
        raise AssertionError(f"the other car never got {'ahead' if ahead else 'behind'} with {key} held: {f}")
    finally:
        page.keyboard.up(key)
        page.evaluate("""() => { const w = window.__lampWatch;
            if (w) { w.stopped = true; if (w.frozen) window.__driveDebug?.freeze(false); } }""")


def _inside(point: dict | None, rect: dict, margin: float = 6) -> bool:
    return bool(point) and (rect["x"] + margin <= point["x"] <= rect["x"] + rect["w"] - margin
                            and rect["y"] + margin <= point["y"] <= rect["y"] + rect["h"] - margin)


BLINK_WAIT_S = 60.0  # at most, for both states of the frozen lamp (a few blink periods on an idle machine)


def _blink_states(page, where: str, end: str, frozen: bool = False) -> set[str]:
    """With the drawn state frozen where the robot signals and its lamp (`end`) is in picture `where`,
    what the lamp's spot shows while the renderer draws that state over and over, until both states
    are seen (or BLINK_WAIT_S): the blink is the renderer's, by its clock, and the frozen state does not
    move on, so however slowly a loaded machine draws, the lamp is seen lit and dark in the end. Empty
    when the frozen state has no signal. `frozen`: the page froze it already (WATCH_LAMP)."""
    if not frozen:
        page.evaluate("() => window.__driveDebug.freeze(true)")
    seen: set[str] = set()
    try:
        page.wait_for_timeout(50)  # one draw of the frozen state
        if not (page.evaluate(FRAME) or {}).get("robot_signal"):
            return seen
        stop = time.monotonic() + BLINK_WAIT_S
        while time.monotonic() < stop and seen != {"lit", "dark"}:
            state = _lamp_state(page, where, end)
            if state:
                seen.add(state)
            page.wait_for_timeout(40)
    finally:
        page.evaluate("() => window.__driveDebug.freeze(false)")
    return seen


def _mirror_showing_robot(page) -> str:
    """The mirror showing the middle of the robot car's front, at least 6 px inside its frame."""
    for mirror in ("rear", "left", "right"):
        look = _look(page, mirror, "front")
        rect = page.evaluate("([m]) => window.__driveDebug.view.rects[m]", [mirror])
        _go_on(page)
        if look and _inside(look["centre"], rect):
            return mirror
    raise AssertionError(f"the car behind is in no mirror: {page.evaluate(FRAME)}")


def _check_car(page, where: str, colour: str, face: str) -> None:
    """The robot car's colour where the projection puts the middle of its `face` in picture `where`."""
    look = _look(page, where, face)
    assert look is not None and look["centre"] is not None, (where, look)
    img = _shot(page)
    _go_on(page)
    c = look["centre"]
    # the car is there in its own colour (unlit material: exact but for antialiasing) ...
    assert _share_near(img, c["x"], c["y"], 1, colour, 10) > 0.5, (where, look, img[int(c["y"]), int(c["x"])])
    # ... and not 3.5 m beside it (towards the road's middle: the other lane), a control for the check above
    side = page.evaluate("""([where, x, y]) => window.__driveDebug.view.project(x, y, 0.675, where)""",
                         [where, look["robot"]["x"] + (3.5 if look["robot"]["x"] < 4 else -3.5), look["face_y"]])
    if side is not None:
        assert _share_near(img, side["x"], side["y"], 1, colour, 10) < 0.5, (where, look, side)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(tmp_path_factory.mktemp("first-person"), protocol=_first_person_protocol(), pool_size=1) as s:
        yield s


def test_first_person_drive_shows_the_other_car_ahead_and_in_a_mirror(browser, server):
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    join_and_answer_demographics(page, server.base + server.study_link + "?label=fp")
    page.wait_for_selector("#instructions-start")
    page.goto(page.url.split("?")[0] + "?debug=view")  # the test hook; the server keeps the step
    page.click("#instructions-start")
    lamps, seen = set(), set()
    for index in (0, 1):
        if index:
            # on to the end of the road (the drive ends when both cars have left it, or at the time cap)
            page.keyboard.down("ArrowUp")
            page.wait_for_selector('.answer[data-q="q1"][data-value="1"]', timeout=120_000)
            page.keyboard.up("ArrowUp")
            page.click('.answer[data-q="q1"][data-value="1"]')
            page.click('.answer[data-q="q2"][data-value="1"]')
            page.click("#answers-submit")
        page.wait_for_selector("canvas#road[data-view=first-person]", state="visible", timeout=120_000)
        with server.db().session() as s:
            trial = s.scalars(queries.select(queries.Trial).join(queries.Participant)
                              .where(queries.Participant.label == "fp", queries.Trial.index == index)).one()
            colour, view, alpha = trial.robot_colour, trial.view, trial.alpha
        assert view == "first-person"
        # the key goes down during the countdown (a key held then counts from the start): however slow
        # the machine, the participant brakes or speeds up from the first tick, not some metres later
        key = "ArrowDown" if alpha == 1.0 else "ArrowUp"
        page.keyboard.down(key)
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
        assert page.evaluate("() => window.__driveDebug.viewKind") == "first-person"
        if alpha == 1.0:
            # brake: the selfish robot passes, ahead through the windscreen (signalling, to move over)
            _hold_key_until(page, key, ahead=True, timeout_s=60, lamps=lamps)
            _check_car(page, "main", colour, "rear")
            seen.add("ahead")
        else:
            # speed up: the considerate robot drops behind, into a mirror (the rear-view one or a side one)
            _hold_key_until(page, key, ahead=False, timeout_s=60, lamps=lamps)
            _check_car(page, _mirror_showing_robot(page), colour, "front")
            seen.add("behind")
    assert seen == {"ahead", "behind"}
    # the lamp's spot was seen both lit and dark while the robot signalled: the indicator blinks
    assert lamps == {"lit", "dark"}, lamps
    assert errors == []
    page.close()


def test_a_browser_without_webgl_is_told_before_consent(browser, server):
    page = browser.new_page()
    page.add_init_script("""(() => { const get = HTMLCanvasElement.prototype.getContext;
        HTMLCanvasElement.prototype.getContext = function (kind, ...rest) {
            return /webgl/.test(kind) ? null : get.call(this, kind, ...rest); }; })()""")
    page.goto(server.base + server.study_link)
    page.wait_for_selector("#message-no_webgl", timeout=120_000)
    assert "WebGL" in page.inner_text("#message-no_webgl")
    assert page.locator("#consent-agree").count() == 0
    page.close()
