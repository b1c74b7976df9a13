"""The drive's sound (the protocol's `[view] sound`, web/common/sound.js) in a real headless Chromium
against a real server with a real worker: with sound on, the engine's pitch rises while the participant
holds ArrowUp, and the indicator's tick is played at each on/off change of the other car's blink, and
only then; with sound off (the default) the page makes no AudioContext at all.

Headless Chromium runs an AudioContext without a user gesture (and Playwright mutes its output: the
audio graph still runs), so these tests see the sound's state, not the gesture rule. Everything waits
on the page's state (`window.__driveDebug.sound`, with `debug=view`), never on the clock."""

from __future__ import annotations

import pytest

from tests.browser.pages import join_and_answer_demographics
from tests.browser.studies import live_studies
from tests.integration.live_server import quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

WAIT_MS = 180_000

# every AudioContext the page makes is counted (before any of the page's own scripts run)
COUNT_AUDIO_CONTEXTS = """(() => {
    window.__audioContexts = 0;
    for (const name of ["AudioContext", "webkitAudioContext"]) {
        const Base = window[name];
        if (!Base) continue;
        window[name] = class extends Base {
            constructor(...args) { super(...args); window.__audioContexts += 1; }
        };
    }
})()"""

# Armed before the drive moves: on every picture drawn (`__driveDebug.onDraw`, called right after the
# render loop has drawn and updated the sound with that frame and clock) it notes the lamp the picture
# shows (the robot signalling and the blink lit at that clock, by the page's own indicatorLit) against
# the sound's state; the test checks the record afterwards.
WATCH = """async () => {
    const { indicatorLit } = await import("/web/common/road.js");
    const d = window.__driveDebug;
    const w = { frames: 0, signalled: 0, changes: 0, ticksAtChanges: 0, ticksElsewhere: 0,
                mismatch: null, lastLamp: null, lastTicks: null, error: null };
    window.__soundWatch = w;
    d.onDraw = ({ now, frame: f }) => {
        try {
            const s = d.sound;
            if (!f || !s || !s.running) { w.lastLamp = null; w.lastTicks = s ? s.ticks : null; return; }
            w.frames += 1;
            const lamp = !!(f.robot && f.robot_signal && indicatorLit(now));
            if (f.robot_signal) w.signalled += 1;
            if (s.lamp !== lamp && !w.mismatch) w.mismatch = { now, lamp, state: s, signal: f.robot_signal };
            if (w.lastLamp !== null) {
                const dt = s.ticks - w.lastTicks;
                if (lamp !== w.lastLamp) { w.changes += 1; w.ticksAtChanges += dt; }
                else w.ticksElsewhere += dt;
            }
            w.lastLamp = lamp;
            w.lastTicks = s.ticks;
        } catch (e) {
            w.error = String((e && e.stack) || e);
        }
    };
}"""


def _sound_protocol(sound: bool, view: str = "top-down"):
    """The practice drive only (a 3 s countdown; a 200 m road, long enough to speed up on), in `view`, the
    cars side by side at 15 m/s, the other car signalling towards the participant's lane from the start."""
    p = quick_protocol(countdown_s=3, trials=1, symmetric_start=True, alphas=[0.2], practice_road_m=200.0)
    return p.model_copy(update={"view": p.view.model_copy(update={"sound": sound, "views": [view]})})


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    protocols = {"top-down": _sound_protocol(True), "first-person": _sound_protocol(True, "first-person"),
                 "silent": _sound_protocol(False)}
    with live_studies(tmp_path_factory.mktemp("sound"), protocols, pool_size=2) as (server, links):
        yield server, links


def _start_drive(browser, base: str, link: str):
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.add_init_script(COUNT_AUDIO_CONTEXTS)
    join_and_answer_demographics(page, base + link)
    page.wait_for_selector("#instructions-start")
    page.goto(page.url.split("?")[0] + "?debug=view")  # the test hook; the server keeps the step
    page.click("#instructions-start")
    page.wait_for_function("() => !!window.__driveDebug && !!window.__driveDebug.frame", polling=100,
                           timeout=WAIT_MS)
    return page, errors


@pytest.mark.parametrize("view", ["top-down", "first-person"])
def test_the_engine_follows_the_speed_and_the_indicator_ticks(browser, studies, view):
    server, links = studies
    page, errors = _start_drive(browser, server.base, links[view])
    assert page.evaluate("() => window.__driveDebug.viewKind") == view
    page.evaluate(WATCH)
    # a key press resumes the AudioContext where the browser held it back
    page.keyboard.press("Shift")
    page.wait_for_function("() => window.__driveDebug?.sound?.running === true", polling=100, timeout=WAIT_MS)
    assert page.evaluate("() => window.__audioContexts") == 1
    # the drive moves ("Go!") at 15 m/s: the engine settles at that speed's pitch
    page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=WAIT_MS)
    before = page.evaluate("""() => { const d = window.__driveDebug;
        return { v: d.frame.human.v, hz: d.sound.engineHz, target: d.sound.targetHz }; }""")
    assert before["hz"] > 0
    page.keyboard.down("ArrowUp")
    try:
        # faster: the target pitch and the pitch sounding both rise with the speed drawn
        page.wait_for_function(
            """([v0, hz0]) => { const d = window.__driveDebug, s = d?.sound, f = d?.frame;
                return !!(s && f && f.human && f.human.v > v0 + 1.5
                          && s.targetHz > hz0 + 4 && s.engineHz > hz0 + 4); }""",
            arg=[before["v"], max(before["hz"], before["target"])], polling=100, timeout=WAIT_MS)
        # the other car signals (towards the participant's lane) from the start: its blink ticks
        page.wait_for_function("() => (window.__soundWatch?.ticksAtChanges ?? 0) >= 4", polling=100,
                               timeout=WAIT_MS)
    finally:
        page.keyboard.up("ArrowUp")
    after = page.evaluate("() => window.__driveDebug.sound")
    w = page.evaluate("() => { const w = window.__soundWatch; window.__driveDebug.onDraw = null; return w; }")
    print(f"\nsound ({view}): {before['hz']:.1f} Hz at {before['v']:.1f} m/s -> {after['engineHz']:.1f} Hz; "
          f"{w['frames']} pictures, {w['changes']} blink changes, {w['ticksAtChanges']} ticks")
    assert w["error"] is None, w["error"]
    assert after["running"] and after["engineHz"] > before["hz"]
    # the sound's lamp is the one drawn, every picture; one tick at each change of it, none elsewhere
    assert w["mismatch"] is None, w["mismatch"]
    assert w["signalled"] > 0 and w["changes"] >= 4, w
    assert w["ticksAtChanges"] == w["changes"], w
    assert w["ticksElsewhere"] == 0, w
    # the drive's end stops the sound (and gives the AudioContext back)
    page.wait_for_selector("#drive-message:has-text('The drive is over')", timeout=WAIT_MS)
    assert page.evaluate("() => window.__driveDebug?.sound?.running ?? false") is False
    assert errors == []
    page.close()


def test_without_sound_no_audio_context_is_made(browser, studies):
    server, links = studies
    page, errors = _start_drive(browser, server.base, links["silent"])
    page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=WAIT_MS)
    page.keyboard.down("ArrowUp")
    try:
        page.wait_for_function("() => (window.__driveDebug?.frame?.human?.v ?? 0) > 16", polling=100,
                               timeout=WAIT_MS)
    finally:
        page.keyboard.up("ArrowUp")
    assert page.evaluate("() => window.__driveDebug.sound") is None
    assert page.evaluate("() => window.__audioContexts") == 0
    assert errors == []
    page.close()
