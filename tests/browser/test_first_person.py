"""The first-person view in a real headless Chromium (software WebGL: SwiftShader) against a real server
with a real worker: a drive with real key presses, and the canvas checked by its pixels where the
renderer's own projection says the other car is (ahead through the windscreen, behind in a mirror),
and its indicator blinking. A browser without WebGL is told so before the consent page."""

from __future__ import annotations

import numpy as np
import pytest

from server.db import queries
from server.db.models import ClientMeasurement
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
# The robot is a planner, not a script: on a busy machine a key can reach the server a few ticks late,
# and a selfish robot may then merge behind a participant who brakes instead of passing. Such a drive
# shows no car ahead to check; the next drive of its kind is watched instead (two of each kind).
DRIVES = 4


def _rgb(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])


def _first_person_protocol():
    """Drives in the first-person view (no practice; a 3 s countdown, in which the test holds its key
    down; a 400 m road, long enough for the robot to get ahead or behind and signal before the drive
    ends; a 60 s time cap), the cars starting
    side by side, the participant's at 15 m/s and the robot's at 12: with a selfish robot (alpha 1),
    which does not hold back when the participant brakes, or a considerate robot (alpha 0.2), which
    lets a participant who speeds up pass (balanced: DRIVES // 2 of each, in any order)."""
    p = quick_protocol(countdown_s=3, trials=DRIVES, alphas=[0.2, 1.0], practice_road_m=ROAD_M,
                       time_cap_s=60.0)
    return p.model_copy(update={
        "start": p.start.model_copy(update={"robot_speed_mean_mps": 12.0, "robot_speed_sd_mps": 0.0}),
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [ROAD_M]}),
        "schedule": p.schedule.model_copy(update={"practice_trials": 0, "assignment": "balanced"}),
        "view": p.view.model_copy(update={"views": ["first-person"]}),
    })


def _share(px: list[int], colour: str, tol: int) -> float:
    """Fraction of the pixels (RGBA, as the page read them) within `tol` of `colour` (each channel)."""
    rgb = np.array(px, dtype=int).reshape(-1, 4)[:, :3]
    return float((np.abs(rgb - _rgb(colour)).max(axis=-1) <= tol).mean())


def _lamp_state(px: list[int] | None) -> str | None:
    """"lit" or "dark" for the 3x3 pixels at a lamp's spot; None when the spot shows neither."""
    if not px:
        return None
    if _share(px, INDICATOR_ON, 60) >= 1 / 3:
        return "lit"
    if _share(px, INDICATOR_OFF, 40) >= 1 / 3:
        return "dark"
    return None


BLINK_STEPS_MS = [100 * k for k in range(10)]  # the clocks the frozen moment is drawn at: over 1 s, more
# than a blink period (web/common/road.js, BLINK_HZ 1.5), in steps shorter than half of one

# Armed in the page at the start of a drive: on every picture drawn (`__driveDebug.onDraw`, called in
# the very task that drew it) it looks for the moments the test checks, and reads the pixels it needs
# there and then (from the WebGL canvas before it is shown: the picture just drawn), so that nothing
# depends on how slowly a loaded machine answers the test; the test asserts on the record afterwards.
#  - car: the first picture with the robot more than GAP_M ahead (ahead=true) or behind, the middle of
#    its rear (front) face 6 px inside the windscreen (a mirror: rear-view, left or right): the pixels
#    there and 3.5 m beside it (the other lane, a control);
#  - lamp (needLamp): the first picture with the robot signalling, clear of the participant's car
#    (CLEAR_M ahead or behind, so no part of that car hides its lamp) on that side, with its rear (front)
#    lamp and the middle of that face 6 px inside one of the pictures: that moment is drawn again at the
#    clocks of BLINK_STEPS_MS (the blink is a function of the renderer's clock), and for each the
#    lamp's spot is read, with what the page's indicatorLit says of that clock.
# `far`: the robot has been more than FAR_M away on that side (the lamp is no longer looked for).
# `done`: the car was seen and the lamp too (or not needed, or far); an error is recorded, not thrown.
WATCH = """async ([ahead, gapM, clearM, farM, needLamp, steps, halfLength, height]) => {
    const { indicatorLit } = await import("/web/common/road.js");
    const d = window.__driveDebug;
    const w = { car: null, lamp: null, far: false, done: false, error: null, gap: null };
    window.__fpWatch = w;
    const pictures = ahead ? ["main"] : ["rear", "left", "right"];
    const end = ahead ? "rear" : "front";
    const inside = (p, r) => !!p && !!r && r.x + 6 <= p.x && p.x <= r.x + r.w - 6
                                      && r.y + 6 <= p.y && p.y <= r.y + r.h - 6;
    const crop = (p, half) => {  // RGBA of the (2 half + 1)^2 box at the CSS point p, as just drawn
        const c = d.view.canvas, n = 2 * half + 1;
        const sx = c.width / c.clientWidth, sy = c.height / c.clientHeight;
        const box = document.createElement("canvas");
        box.width = box.height = n;
        const ctx = box.getContext("2d", { willReadFrequently: true });
        ctx.drawImage(c, Math.round(p.x * sx) - half, Math.round(p.y * sy) - half, n, n, 0, 0, n, n);
        return Array.from(ctx.getImageData(0, 0, n, n).data);
    };
    d.onDraw = ({ sample, now, frame: f }) => {
        try {
            if (w.done || !f || !f.robot || !f.human) return;
            const v = d.view;
            const gap = f.robot.y - f.human.y;
            const onSide = (gap > 0) === ahead;
            w.gap = gap;
            if (onSide && Math.abs(gap) > farM) w.far = true;
            const faceY = f.robot.y + (ahead ? -halfLength : halfLength);
            if (!w.car && onSide && Math.abs(gap) > gapM) {
                for (const where of pictures) {
                    const c = v.project(f.robot.x, faceY, height, where);
                    if (!inside(c, v.rects[where])) continue;
                    const s = v.project(f.robot.x + (f.robot.x < 4 ? 3.5 : -3.5), faceY, height, where);
                    w.car = { where, gap, human: f.human, robot: f.robot, centre: c, centre_px: crop(c, 1),
                              side: s, side_px: s && crop(s, 1) };
                    break;
                }
                if (!w.car && Math.abs(gap) > 3 * farM) {
                    w.error = `the robot ${gap.toFixed(1)} m away was in none of ${pictures}`;
                }
            }
            if (needLamp && !w.lamp && !w.far && f.robot_signal && onSide && Math.abs(gap) >= clearM) {
                for (const where of pictures) {
                    const p = v.lampPosition("robot", f.robot_signal, end);
                    const lamp = p && v.project(p.x, p.y, p.height, where);
                    if (!lamp || !inside(v.project(f.robot.x, faceY, height, where), v.rects[where])) continue;
                    const shots = [];
                    for (const step of steps) {
                        const t = now + step;
                        const g = d.draw(sample, t);
                        const q = g && g.robot_signal && v.lampPosition("robot", g.robot_signal, end);
                        const spot = q && v.project(q.x, q.y, q.height, where);
                        shots.push({ now_ms: t, lit: indicatorLit(t), signal: g && g.robot_signal,
                                     spot, px: spot && crop(spot, 1) });
                    }
                    d.draw(sample, now);  // the picture as it was; the next one is drawn at the real clock
                    w.lamp = { where, gap, signal: f.robot_signal, shots };
                    break;
                }
            }
            w.done = !!w.error || (!!w.car && (!needLamp || !!w.lamp || w.far));
        } catch (e) {
            w.error = String((e && e.stack) || e);
            w.done = true;
        }
        if (w.done && d.onDraw) d.onDraw = null;
    };
}"""

# the watch is done, or the drive it watched draws no more (it ended, or its page has gone)
WATCH_OVER = """() => { const w = window.__fpWatch;
    return !w || w.done || !window.__driveDebug || window.__driveDebug.over; }"""


def _arm(page, ahead: bool, lamps: set) -> None:
    """Arm WATCH for the drive starting (before its countdown ends: nothing is missed)."""
    need_lamp = lamps != {"lit", "dark"}
    page.evaluate(WATCH, [ahead, GAP_M, CLEAR_M, FAR_M, need_lamp, BLINK_STEPS_MS, CAR_LENGTH_M / 2, 0.675])


def _watched(page, key: str, ahead: bool) -> dict:
    """With `key` held, wait (on the page's state, never on the clock) until the watch is done or the
    drive draws no more; then let go of the key. Returns the watch's record (`done` false: the drive
    ended before the robot got ahead or behind)."""
    try:
        page.wait_for_function(WATCH_OVER, polling=100, timeout=180_000)
    finally:
        page.keyboard.up(key)
    w = page.evaluate("() => window.__fpWatch")
    assert w["error"] is None, w["error"]
    return w


def _check_car(car: dict, colour: str) -> None:
    """The robot car's colour where the projection put the middle of its face in that picture."""
    # the car is there in its own colour (unlit material: exact but for antialiasing) ...
    assert _share(car["centre_px"], colour, 10) > 0.5, car
    # ... and not 3.5 m beside it (towards the road's middle: the other lane), a control for the check above
    if car["side"] is not None:
        assert _share(car["side_px"], colour, 10) < 0.5, car


def _blink_states(lamp: dict | None) -> set[str]:
    """What the lamp's spot showed at each clock the moment was drawn at; each state seen is the one
    the page's indicatorLit gives for that clock (the drawn lamp follows the blink)."""
    seen: set[str] = set()
    for shot in (lamp or {}).get("shots", []):
        assert shot["signal"] == lamp["signal"], lamp  # the same moment, drawn again
        state = _lamp_state(shot["px"])
        if state:
            assert state == ("lit" if shot["lit"] else "dark"), shot
            seen.add(state)
    return seen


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
    lamps, seen, missed = set(), set(), []
    for index in range(DRIVES):
        if seen == {"ahead", "behind"} and lamps == {"lit", "dark"}:
            break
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
        # brake: the selfish robot passes, ahead through the windscreen (signalling, to move over);
        # speed up: the considerate robot drops behind, into a mirror (the rear-view one or a side one)
        ahead = alpha == 1.0
        _arm(page, ahead, lamps)
        key = "ArrowDown" if ahead else "ArrowUp"
        page.keyboard.down(key)
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=120_000)
        assert page.evaluate("() => window.__driveDebug.viewKind") == "first-person"
        w = _watched(page, key, ahead)
        if not w["done"]:  # the robot did not get there in this drive: no moment to check in it
            missed.append(f"drive {index}: the robot did not get {'ahead' if ahead else 'behind'}, gap {w['gap']}")
            continue
        assert w["car"] is not None, w
        assert w["car"]["where"] in (("main",) if ahead else ("rear", "left", "right")), w["car"]
        _check_car(w["car"], colour)
        lamps |= _blink_states(w["lamp"])
        print(f"\n{'ahead' if ahead else 'behind'}: car in {w['car']['where']} at {w['car']['gap']:.1f} m"
              + (f"; lamp in {w['lamp']['where']} at {w['lamp']['gap']:.1f} m: "
                 + "".join({"lit": "*", "dark": ".", None: "?"}[_lamp_state(x["px"])] for x in w["lamp"]["shots"])
                 if w["lamp"] else "; no lamp"))
        seen.add("ahead" if ahead else "behind")
    assert seen == {"ahead", "behind"}, missed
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


# Armed at the start of a drive: on every picture drawn it records
#  - start: on the first picture with both cars, points along the robot's flank facing the participant
#    (a quarter length before and behind its centre, and the centre, at mid-height of its body) in the
#    windscreen or a side window, clear of the mirrors, with the pixels there;
#  - overlaps: any overlay the page shows (distance panel, countdown, banner, message) whose box on
#    screen meets a mirror or the speedometer, with the window size; `sizes` the sizes checked, and at
#    each the overlays that were shown;
#  - finish: the largest share of the windscreen the finish gantry covered (every 4th picture from
#    40 m before the end on, and while the camera coasts past it);
#  - glance: the largest head turn seen [deg].
DRIVE_WATCH = """async ([halfWidth]) => {
    const d = window.__driveDebug;
    const w = { start: null, overlaps: [], sizes: {}, finish: 0, coasted: false, glance: 0, n: 0, error: null };
    window.__fpDrive = w;
    const crop = (p) => {
        const c = d.view.canvas;
        const sx = c.width / c.clientWidth, sy = c.height / c.clientHeight;
        const box = document.createElement("canvas");
        box.width = box.height = 3;
        const ctx = box.getContext("2d", { willReadFrequently: true });
        ctx.drawImage(c, Math.round(p.x * sx) - 1, Math.round(p.y * sy) - 1, 3, 3, 0, 0, 3, 3);
        return Array.from(ctx.getImageData(0, 0, 3, 3).data);
    };
    const meets = (a, b) => a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h;
    d.onDraw = ({ frame: f }) => {
        try {
            const v = d.view;
            if (!v || !v.rects || !f) return;
            w.n += 1;
            const mirrors = ["rear", "left", "right"];
            if (!w.start && f.robot && f.human) {
                const fx = f.robot.x + (f.robot.x > f.human.x ? -halfWidth : halfWidth);
                const spots = [];
                for (const k of [-1.25, 0, 1.25]) {
                    for (const where of ["leftWindow", "rightWindow", "main"]) {
                        const p = v.project(fx, f.robot.y + k, 0.65, where), r = v.rects[where];
                        const out = !p || !r || p.x < r.x + 4 || p.x > r.x + r.w - 4
                            || p.y < r.y + 4 || p.y > r.y + r.h - 4;
                        if (out || mirrors.some((m) => meets({ x: p.x - 4, y: p.y - 4, w: 8, h: 8 }, v.rects[m]))) {
                            continue;
                        }
                        spots.push({ where, k, px: crop(p) });
                        break;
                    }
                }
                w.start = { human: f.human, robot: f.robot, tick: f.tick, spots };
            }
            const canvasBox = v.canvas.getBoundingClientRect();
            const covered = mirrors.map((m) => [m, v.rects[m]]).concat([["speedo", v.layout.speedo]]);
            const shown = [];
            for (const id of ["hud", "countdown", "banner", "drive-message"]) {
                const el = document.getElementById(id);
                if (!el || el.hidden) continue;
                const b = el.getBoundingClientRect();
                const box = { x: b.left - canvasBox.left, y: b.top - canvasBox.top, w: b.width, h: b.height };
                shown.push(id);
                for (const [name, r] of covered) {
                    if (meets(box, r)) w.overlaps.push({ id, name, box, r, size: [innerWidth, innerHeight] });
                }
            }
            const key = `${innerWidth}x${innerHeight}`;
            w.sizes[key] = [...new Set([...(w.sizes[key] || []), ...shown])];
            w.glance = Math.max(w.glance, Math.abs(v.glanceDeg));
            const nearEnd = !f.human || f.human.y > v.road.lengthM - 40;
            if (v.seat && v.seat.coasting) w.coasted = true;
            if (nearEnd && w.n % 4 === 0) w.finish = Math.max(w.finish, v.finishCoverage("main"));
        } catch (e) {
            w.error = String((e && e.stack) || e);
        }
    };
}"""

LONG_TEXT = ("The drive is paused (connection lost). It continues after a countdown. This sentence is long "
             "on purpose, so that the overlay has to wrap and shrink to fit its zone.")


def test_a_first_person_drive_as_a_participant_meets_it(browser, server):
    """Two first-person drives as a participant drives them: at the start of each the robot alongside
    is in sight in its colour; at 1280x720, 1920x1080 and 1024x768 (the window resized during the
    drive) no overlay (distance panel, countdown, a long banner, a long message) covers a mirror or the
    speedometer; the view is named on screen; holding A turns the head and the glance is stored with
    the trial's client measurements; the car drives through the finish (the camera coasts on) without
    the gantry covering more than 30 % of the windscreen."""
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    join_and_answer_demographics(page, server.base + server.study_link + "?label=fp-drive")
    page.wait_for_selector("#instructions-start")
    page.goto(page.url.split("?")[0] + "?debug=view")
    page.click("#instructions-start")
    for index in (0, 1):
        if index:
            page.click('.answer[data-q="q1"][data-value="2"]')
            page.click('.answer[data-q="q2"][data-value="2"]')
            page.click("#answers-submit")
            page.set_viewport_size({"width": 1280, "height": 720})
        page.wait_for_selector("canvas#road[data-view=first-person]", state="visible", timeout=120_000)
        page.wait_for_function("() => !!window.__driveDebug && !!window.__driveDebug.view", timeout=120_000)
        page.evaluate(DRIVE_WATCH, [0.9])
        with server.db().session() as s:
            trial = s.scalars(queries.select(queries.Trial).join(queries.Participant)
                              .where(queries.Participant.label == "fp-drive", queries.Trial.index == index)).one()
            colour = trial.robot_colour
        assert "driver's seat" in page.inner_text("#drive-view-name")
        assert page.is_visible("#drive-glance-hint")
        page.wait_for_function("() => window.__fpDrive.start !== null", timeout=120_000)
        start = page.evaluate("() => window.__fpDrive.start")
        assert abs(start["robot"]["y"] - start["human"]["y"]) < 5.0, start  # side by side
        assert any(_share(s["px"], colour, 10) > 0.5 for s in start["spots"]), start
        if index == 0:
            for w, h in ((1920, 1080), (1024, 768), (1280, 720)):
                page.set_viewport_size({"width": w, "height": h})
                page.evaluate("([t]) => { const o = window.__driveDebug.owner; o._showBanner(t, 'warn');"
                              " o._showMessage('A message in the middle of the drive', 'normal', t); }", [LONG_TEXT])
                page.wait_for_function(
                    "([k]) => { const s = window.__fpDrive.sizes[k] || [];"
                    " return ['hud', 'banner', 'drive-message'].every((i) => s.includes(i)); }",
                    arg=[f"{w}x{h}"], timeout=120_000)
                page.evaluate("() => { const o = window.__driveDebug.owner; o._hideBanner(); o._hideMessage(); }")
            # a glance over the left shoulder, held until the head has turned
            page.keyboard.down("a")
            page.wait_for_function("() => window.__fpDrive.glance > 60", timeout=120_000)
            page.keyboard.up("a")
        page.keyboard.down("ArrowUp")
        try:
            page.wait_for_selector('.answer[data-q="q1"][data-value="2"]', timeout=180_000)
        finally:
            page.keyboard.up("ArrowUp")
        w = page.evaluate("() => window.__fpDrive")
        assert w["error"] is None, w["error"]
        assert w["overlaps"] == [], w["overlaps"][:3]
        if index == 0:
            assert all(k in w["sizes"] for k in ("1920x1080", "1024x768", "1280x720")), w["sizes"].keys()
        print(f"\ndrive {index}: finish covered at most {w['finish']:.1%} of the windscreen; coasted {w['coasted']}")
        assert w["finish"] <= 0.3, w["finish"]
        with server.db().session() as s:
            trial = s.scalars(queries.select(queries.Trial).join(queries.Participant)
                              .where(queries.Participant.label == "fp-drive", queries.Trial.index == index)).one()
            if trial.outcome == "completed":
                assert w["coasted"], "the drive was completed but the camera never passed the end"
    # the glance of the first drive is in its client measurements (posted when that drive ended, long
    # before the second one did)
    with server.db().session() as s:
        trial = s.scalars(queries.select(queries.Trial).join(queries.Participant)
                          .where(queries.Participant.label == "fp-drive", queries.Trial.index == 0)).one()
        row = s.get(ClientMeasurement, trial.id)
    assert row is not None and row.glances >= 1 and row.glance_s > 0, row
    assert errors == []
    page.close()
