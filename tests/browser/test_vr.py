"""The VR view (web/common/vr.js) in a real headless Chromium against a real server with a real worker.

Headless Chromium has no VR headset, so the test adds an emulated one: IWER, the Immersive Web
Emulation Runtime (web/vendor/iwer/, vendored), run by Playwright's `add_init_script` before the page's
own scripts; no page of the application loads it. With it the participant presses "Enter VR", the
drive starts only then, its frames are drawn into the headset through the XR animation loop with the
XR camera at the driver's seat (and following the head), the drive ends, and the trial is stored with
view "vr". Without it the page says that VR cannot start, before consent."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.db import queries
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
# IWER's UMD build sets globalThis.IWER; then a Meta Quest 3 is plugged in (over Chromium's own
# navigator.xr, which has no headset behind it)
EMULATOR = (ROOT / "web/vendor/iwer/iwer.min.js").read_text() + """
;(() => {
    const device = new IWER.XRDevice(IWER.metaQuest3);
    device.installRuntime({ forceInstall: true });
    window.__xrDevice = device;
})();"""
ROAD_M = 100.0
XR_FRAMES = 60  # XR frames drawn with the car on the road before the test lets it finish
HEAD_SHIFT_M = 0.3  # the emulated head moves this far to its right (a lean): the picture follows

# Armed in the page: on every picture drawn while the headset shows the drive and the participant's car
# is on the road, counts it and records where the XR camera was against the car it sits in
WATCH = """() => {
    const d = window.__driveDebug;
    const w = { draws: 0, worst: null, shifted: null, error: null, samples: [] };
    window.__vrWatch = w;
    d.onDraw = ({ frame: f }) => {
        try {
            const v = d.view;
            if (!v.presenting || !f || !f.human || !v.pose) return;
            w.draws += 1;
            // the eye: the seat (left of the car's centre line, behind its centre) plus the head's pose
            const dx = v.pose.x - f.human.x, dy = v.pose.y - f.human.y, h = v.pose.height;
            const off = Math.max(Math.abs(dx), Math.abs(dy));
            if (!w.worst || off > w.worst.off) w.worst = { off, dx, dy, h };
            if (w.samples.length < 5) w.samples.push({ dx, dy, h, human: f.human });
            w.lastDx = dx;
            if (window.__headShifted && w.shifted == null) w.shiftedFrom = w.shiftedFrom ?? w.draws;
            if (window.__headShifted && w.draws > (w.shiftedFrom ?? Infinity) + 2) w.shifted = { dx, dy, h };
        } catch (e) {
            w.error = String((e && e.stack) || e);
        }
    };
}"""


def _vr_protocol():
    """One drive in VR (no practice, a 1 s countdown, a 100 m road, a long time cap: the participant
    brakes until the test has seen its frames, then speeds to the end)."""
    p = quick_protocol(countdown_s=1, trials=1, alphas=[1.0], practice_road_m=ROAD_M, time_cap_s=300.0)
    return p.model_copy(update={
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [ROAD_M]}),
        "schedule": p.schedule.model_copy(update={"practice_trials": 0}),
        "view": p.view.model_copy(update={"views": ["vr"]}),
    })


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(tmp_path_factory.mktemp("vr"), protocol=_vr_protocol(), pool_size=1) as s:
        yield s


def _trials(server, label: str) -> list:
    with server.db().session() as s:
        return list(s.scalars(queries.select(queries.Trial).join(queries.Participant)
                              .where(queries.Participant.label == label)).all())


def test_a_vr_drive_is_drawn_in_the_headset_from_the_drivers_seat(browser, server):
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.add_init_script(script=EMULATOR)
    join_and_answer_demographics(page, server.base + server.study_link + "?label=vr")
    page.wait_for_selector("#instructions-start", timeout=120_000)
    page.goto(page.url.split("?")[0] + "?debug=view")  # the test hook; the server keeps the step
    page.click("#instructions-start")
    page.wait_for_selector("#vr-enter", state="visible", timeout=120_000)
    assert page.evaluate("() => window.__driveDebug.viewKind") == "vr"
    assert page.locator("canvas#road[data-view=vr]").count() == 1
    # before the participant is in VR the drive has not started: no socket, no trial on a worker
    assert page.evaluate("() => window.__driveDebug.owner.ws") is None
    assert _trials(server, "vr") == []
    page.evaluate(WATCH)
    page.keyboard.down("ArrowDown")  # held from the countdown on: the car slows while the test watches
    page.click("#vr-enter")
    page.wait_for_selector("#vr-panel[data-state=presenting]", state="attached", timeout=120_000)
    page.wait_for_function(f"() => (window.__vrWatch?.draws ?? 0) >= {XR_FRAMES} || window.__vrWatch?.error"
                           " || window.__driveDebug?.over", polling=100, timeout=180_000)
    # the head leans to its right: the picture follows it (the headset's pose is relative to the seat)
    page.evaluate(f"() => {{ window.__xrDevice.position.x += {HEAD_SHIFT_M}; window.__headShifted = true; }}")
    page.wait_for_function("() => window.__vrWatch.shifted || window.__vrWatch.error || window.__driveDebug?.over",
                           polling=100, timeout=180_000)
    w = page.evaluate("() => window.__vrWatch")
    page.keyboard.up("ArrowDown")
    assert w["error"] is None, w["error"]
    assert w["draws"] >= XR_FRAMES, w
    stats = page.evaluate("""() => { const v = window.__driveDebug.view;
        return { xrFrames: v.xrFrames, xrDraws: v.xrDraws, rendered: v.renderer.info.render.frame,
                 presenting: v.renderer.xr.isPresenting, space: v.renderer.xr.getReferenceSpace() != null }; }""")
    assert stats["presenting"] and stats["space"], stats
    assert stats["xrFrames"] >= XR_FRAMES and stats["xrDraws"] >= XR_FRAMES, stats
    assert stats["rendered"] >= stats["xrDraws"], stats
    # the XR camera sat at the driver's seat of the participant's car all through: 0.35 m left of its
    # centre line, 0.3 m behind its centre, 1.2 m up (web/common/firstperson.js), the head at the
    # seated origin
    worst = w["worst"]
    assert worst["off"] < 0.6, w
    assert 0.9 < worst["h"] < 1.5, w
    assert abs(w["samples"][0]["dx"] - 0.35) < 0.1 and abs(w["samples"][0]["dy"] + 0.3) < 0.1, w
    # ... and, with the head 0.3 m to the right, the eye 0.3 m to the car's right (x grows to the left)
    assert w["shifted"] is not None, w
    assert abs(w["shifted"]["dx"] - (0.35 - HEAD_SHIFT_M)) < 0.1, w
    # on to the end of the road
    page.keyboard.down("ArrowUp")
    page.wait_for_selector('.answer[data-q="q1"][data-value="1"]', timeout=180_000)
    page.keyboard.up("ArrowUp")
    [trial] = _trials(server, "vr")
    assert trial.view == "vr"
    assert trial.outcome not in (None, "aborted"), trial.outcome  # driven to its end, not stopped
    assert errors == []
    print(f"\nVR: {w['draws']} pictures in the headset with the car on the road, {stats}; worst offset {worst}")
    page.close()


def test_chromium_without_a_headset_cannot_start_vr(browser, server):
    """What the test above adds the emulator for: headless Chromium offers no immersive VR."""
    page = browser.new_page()
    page.goto(server.base + server.study_link)
    supported = page.evaluate("""async () => !!navigator.xr
        && await navigator.xr.isSessionSupported("immersive-vr").catch(() => false)""")
    assert supported is False
    page.close()


def test_a_browser_that_cannot_start_vr_is_told_before_consent(browser, server):
    page = browser.new_page()
    page.goto(server.base + server.study_link + "?label=novr")
    page.wait_for_selector("#message-no_vr", timeout=120_000)
    text = page.inner_text("#message-no_vr")
    assert "made for a VR headset" in text and "This browser cannot start VR: " in text, text
    assert page.locator("#consent-agree").count() == 0
    page.close()


def test_a_vr_drive_that_cannot_start_vr_does_not_start(browser, server):
    """The headset is there when the study begins but VR will not start when the drive asks for it (it
    was unplugged, or the browser refuses): the page says why, and the drive never starts."""
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    page.add_init_script(script=EMULATOR + """
;navigator.xr.requestSession = () => Promise.reject(new DOMException("the headset was unplugged", "NotFoundError"));""")
    join_and_answer_demographics(page, server.base + server.study_link + "?label=vrfail")
    page.click("#instructions-start", timeout=120_000)
    page.click("#vr-enter", timeout=120_000)
    page.wait_for_selector("#vr-unavailable", timeout=120_000)
    text = page.inner_text("#vr-unavailable")
    assert "This browser cannot start VR: starting it failed (the headset was unplugged)" in text, text
    assert "does not start" in text
    assert _trials(server, "vrfail") == []
    page.close()


def test_leaving_vr_pauses_the_drive_until_the_participant_is_back(browser, server):
    """The headset's session ends mid-drive (the participant took it off, or pressed its system
    button): the page closes the drive's socket, so the server pauses the drive; Enter VR again resumes
    it (a resumed hello, a countdown), and the drive is stored once, as driven in VR."""
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.add_init_script(script=EMULATOR)
    join_and_answer_demographics(page, server.base + server.study_link + "?label=vrleave")
    page.wait_for_selector("#instructions-start", timeout=120_000)
    page.goto(page.url.split("?")[0] + "?debug=view")
    page.click("#instructions-start")
    page.keyboard.down("ArrowDown")  # slow: the drive is still on the road when the test leaves VR
    page.click("#vr-enter", timeout=120_000)
    page.wait_for_function("() => (window.__driveDebug?.frame?.tick ?? 0) > 5", polling=100, timeout=180_000)
    page.evaluate("() => window.__driveDebug.view.session.end()")
    page.wait_for_selector("#vr-panel[data-state=left]", state="attached", timeout=120_000)
    assert page.evaluate("() => window.__driveDebug.owner.ws") is None
    assert "the drive is paused" in page.inner_text("#vr-panel")
    page.click("#vr-enter")
    page.wait_for_function("() => /Connection restored/.test(document.getElementById('banner')?.textContent ?? '')",
                           polling=100, timeout=180_000)  # the server's `hello` said resumed
    page.keyboard.up("ArrowDown")
    page.keyboard.down("ArrowUp")
    page.wait_for_selector('.answer[data-q="q1"][data-value="1"]', timeout=180_000)
    page.keyboard.up("ArrowUp")
    [trial] = _trials(server, "vrleave")
    assert trial.view == "vr" and trial.outcome not in (None, "aborted"), (trial.view, trial.outcome)
    assert errors == []
    page.close()
