"""The first-person view (web/common/firstperson.js) as an instrument, in a real headless Chromium with
software WebGL (SwiftShader), on still pictures drawn from made-up states: the car alongside is in
sight at the start wherever it stands beside the participant's car, its indicator can be seen blinking
there, no overlay zone covers a mirror or the speedometer at any window size, the finish is driven
through without a wall filling the picture, and a glance over the shoulder turns the head.

The pixels are read in the page, in the task that drew them (the WebGL canvas before it is shown),
where the renderer's own projection says the thing checked is."""

from __future__ import annotations

import functools
import random
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

REPO = Path(__file__).resolve().parents[2]
INDICATOR_ON = "#ffe066"  # web/common/road.js, INDICATOR_COLOUR
INDICATOR_OFF = "#5a4a1a"  # web/common/firstperson.js, COLOURS.indicatorOff
ROBOT = "#1f77b4"
SIZES = [(1280, 720), (1920, 1080), (1024, 768)]

HARNESS = """<!doctype html><html><head><meta charset="utf-8"><style>
html,body{margin:0;height:100%;background:#000}canvas{display:block;width:100vw;height:100vh}</style></head>
<body><canvas id="road"></canvas><script type="module">
import * as fp from "/web/common/firstperson.js";
import { indicatorLit } from "/web/common/road.js";
window.fp = fp;
window.indicatorLit = indicatorLit;
window.view = null;
window.crop = (p, half) => {  // RGBA of the (2 half + 1)^2 box at the CSS point p, as just drawn
  const c = window.view.canvas, n = 2 * half + 1;
  const sx = c.width / c.clientWidth, sy = c.height / c.clientHeight;
  const box = document.createElement("canvas");
  box.width = box.height = n;
  const ctx = box.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(c, Math.round(p.x * sx) - half, Math.round(p.y * sy) - half, n, n, 0, 0, n, n);
  return Array.from(ctx.getImageData(0, 0, n, n).data);
};
window.config = (opts) => ({ road: { length_m: opts.road ?? 200, lanes: 2, lane_width_m: 4 },
  car: { length_m: 5, width_m: 1.8 }, human: { colour: "#f2f2f2", goal_lane: 1 },
  robot: { colour: "%ROBOT%", goal_lane: 0 }, view_options: opts.view_options ?? {} });
window.show = (opts, frame, nowMs) => {
  if (!window.view) window.view = new fp.FirstPersonView(document.getElementById("road"), window.config(opts));
  else if (opts.reconfigure !== false) window.view.setConfig(window.config(opts));
  return window.view.draw(frame, frame, 1, { nowMs });
};
window.ready = true;
</script></body></html>""".replace("%ROBOT%", ROBOT)


class _Handler(SimpleHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server's name)
        if self.path.startswith("/harness"):
            body = HARNESS.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        super().do_GET()

    def log_message(self, *args):
        pass


@pytest.fixture(scope="module")
def harness_url():
    """The repository's web/ folder on a loopback port, with a page that draws still pictures."""
    srv = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Handler, directory=str(REPO)))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_port}/harness"
    srv.shutdown()


@pytest.fixture()
def page(browser, harness_url):
    pg = browser.new_page(viewport={"width": 1280, "height": 720})
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.goto(harness_url)
    pg.wait_for_function("window.ready === true", timeout=120_000)
    yield pg
    assert errors == []
    pg.close()


def _rgb(colour: str) -> np.ndarray:
    return np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])


def _share(px: list[int], colour: str, tol: int) -> float:
    rgb = np.array(px, dtype=int).reshape(-1, 4)[:, :3]
    return float((np.abs(rgb - _rgb(colour)).max(axis=-1) <= tol).mean())


def _inside(p: dict | None, r: dict, margin: float = 4) -> bool:
    return p is not None and r["x"] + margin <= p["x"] <= r["x"] + r["w"] - margin \
        and r["y"] + margin <= p["y"] <= r["y"] + r["h"] - margin


def _overlap(a: dict, b: dict) -> bool:
    return (a["x"] < b["x"] + b["w"] and b["x"] < a["x"] + a["w"]
            and a["y"] < b["y"] + b["h"] and b["y"] < a["y"] + a["h"])


# draw a state, then (in the same task: the picture is read before it is shown and cleared) say where,
# in which picture, each world point shows and what colour it has there: the first picture (of those
# named) it lands in, clear of the mirrors drawn over that picture. A point may be a lamp:
# ["lamp", side, end, pictures].
LOOK = """([opts, frame, nowMs, points]) => {
  window.show(opts, frame, nowMs);
  const v = window.view, mirrors = ["rear", "left", "right"];
  const find = (x, y, height, pictures) => {
    for (const where of pictures) {
      const p = v.project(x, y, height, where);
      const r = v.rects[where];
      if (!p || !r || p.x < r.x + 4 || p.x > r.x + r.w - 4 || p.y < r.y + 4 || p.y > r.y + r.h - 4) continue;
      if (!mirrors.includes(where) && mirrors.some((m) => { const q = v.rects[m];
          return p.x >= q.x - 4 && p.x <= q.x + q.w + 4 && p.y >= q.y - 4 && p.y <= q.y + q.h + 4; })) continue;
      return { where, p, px: window.crop(p, 1) };
    }
    return null;
  };
  return points.map((pt) => {
    if (pt[0] === "lamp") {
      const pos = v.lampPosition("robot", pt[1], pt[2]);
      return pos && find(pos.x, pos.y, pos.height, pt[3]);
    }
    return find(...pt);
  });
}"""
WINDOWS = ["leftWindow", "rightWindow", "main"]


def _look(page, opts: dict, frame: dict, now_ms: float, points: list) -> list:
    return page.evaluate(LOOK, [opts, frame, now_ms, points])


def _frame(human: dict, robot: dict | None, signal: str | None = None, tick: int = 0) -> dict:
    return {"tick": tick, "human": human, "robot": robot, "robot_signal": signal, "distance_to_end_m": 100.0}


def test_the_car_alongside_is_in_sight_from_the_start_wherever_it_stands(page):
    """Both cars start side by side (the robot a little ahead or behind, on either side): the robot's
    flank, at mid-height of its body, shows in its own colour through a side window (or the windscreen),
    at each window size; and where it is not (no side windows, no glance), the test's check would fail:
    the control."""
    rng = random.Random(24)
    offsets = [-2.0, 0.0, 2.0] + [round(rng.uniform(-2.5, 2.5), 2) for _ in range(3)]
    for w, h in SIZES:
        page.set_viewport_size({"width": w, "height": h})
        for human_x, robot_x in ((6.0, 2.0), (2.0, 6.0)):
            for dy in offsets:
                human = {"x": human_x, "y": 10.0, "v": 15.0, "heading": 0.0}
                robot = {"x": robot_x, "y": 10.0 + dy, "v": 15.0, "heading": 0.0}
                # points along its flank (a quarter of its length before and behind the centre, and
                # the centre) at mid-height of the body, on the side facing the participant
                flank_x = robot_x + (-0.9 if robot_x > human_x else 0.9)
                spots = _look(page, {}, _frame(human, robot), 1000,
                              [[flank_x, 10.0 + dy + k, 0.65, WINDOWS] for k in (-1.25, 0.0, 1.25)])
                seen = [s for s in spots if s is not None and _share(s["px"], ROBOT, 10) > 0.5]
                assert seen, (w, h, human_x, dy, spots)
    # the control: with the windscreen alone, the car abeam is in no picture
    page.set_viewport_size({"width": 1280, "height": 720})
    human = {"x": 6.0, "y": 10.0, "v": 15.0, "heading": 0.0}
    robot = {"x": 2.0, "y": 10.0, "v": 15.0, "heading": 0.0}
    assert _look(page, {"view_options": {"side_windows": False}}, _frame(human, robot), 1000,
                 [[2.9, 10.0 + k, 0.65, WINDOWS] for k in (-1.25, 0.0, 1.25)]) == [None, None, None]


def test_the_indicator_of_the_car_alongside_blinks_in_sight(page):
    """The robot alongside, signalling towards the participant's lane: one of its lamps on that side
    (the wing repeater or a corner lamp) shows in a picture, lit at the clocks indicatorLit says and dark
    at the others."""
    for human_x, robot_x, signal in ((6.0, 2.0, "left"), (2.0, 6.0, "right")):
        for dy in (-1.5, 0.0, 1.5):
            human = {"x": human_x, "y": 10.0, "v": 15.0, "heading": 0.0}
            robot = {"x": robot_x, "y": 10.0 + dy, "v": 15.0, "heading": 0.0}
            seen = set()
            for step in range(10):  # 1 s in 100 ms steps: more than a blink period (1.5 Hz)
                now = 1000 + 100 * step
                spots = _look(page, {"reconfigure": False}, _frame(human, robot, signal), now,
                              [["lamp", signal, end, WINDOWS] for end in ("wing", "front", "rear")])
                lit = page.evaluate("([t]) => window.indicatorLit(t)", [now])
                states = []
                for spot in spots:
                    if spot and _share(spot["px"], INDICATOR_ON, 60) >= 1 / 3:
                        states.append("lit")
                    elif spot and _share(spot["px"], INDICATOR_OFF, 40) >= 1 / 3:
                        states.append("dark")
                assert states, (human_x, dy, step, spots)
                assert set(states) == {"lit" if lit else "dark"}, (human_x, dy, step, spots)
                seen |= set(states)
            assert seen == {"lit", "dark"}


def test_no_overlay_zone_covers_a_mirror_or_the_speedometer_at_any_window_size(page):
    """pictureLayout: at the three sizes the issue names and at 200 random ones (and without side
    windows), the zones for the page's overlays lie inside the canvas and clear of every mirror and the
    speedometer, and the mirrors clear of one another and inside their pictures."""
    rng = random.Random(7)
    sizes = SIZES + [(rng.randint(640, 3000), rng.randint(400, 1800)) for _ in range(200)]
    for side_windows in (True, False):
        layouts = page.evaluate(
            "([sizes, sw]) => sizes.map(([w, h]) => window.fp.pictureLayout(w, h, { sideWindows: sw }))",
            [sizes, side_windows])
        for (w, h), lay in zip(sizes, layouts, strict=True):
            rects, zones = lay["rects"], lay["zones"]
            covered = [rects[m] for m in ("rear", "left", "right", "speedo")]
            for name, z in zones.items():
                assert z["w"] > 0 and z["h"] > 0, (w, h, name, z)
                assert 0 <= z["x"] and z["x"] + z["w"] <= w and 0 <= z["y"] and z["y"] + z["h"] <= h, (w, h, name, z)
                for c in covered:
                    assert not _overlap(z, c), (w, h, side_windows, name, z, c)
            for a in ("rear", "left", "right"):
                for b in ("rear", "left", "right"):
                    if a < b:
                        assert not _overlap(rects[a], rects[b]), (w, h, a, b)
            for z in zones.values():
                for other in zones.values():
                    if z is not other:
                        assert not _overlap(z, other) or z == other, (w, h)


def test_the_finish_is_driven_through_and_never_fills_the_picture(page):
    """Approaching the end at 21 m/s (76 km/h), passing it (the car leaves the road: no `human` in the
    frame) and coasting on: the finish gantry never covers more than 30 % of the windscreen (rays through a
    grid of the picture that meet it), and the camera rolls on under it and comes to a stop on the
    run-out."""
    road = 100.0
    coverage, seats = [], []
    y, now = road - 60.0, 1000.0
    for step in range(400):
        now += 1000 / 30
        on_road = y < road + 2.5
        human = {"x": 6.0, "y": y, "v": 21.0, "heading": 0.0} if on_road else None
        frame = _frame(human, {"x": 2.0, "y": 20.0, "v": 15.0, "heading": 0.0})
        page.evaluate("([o, f, t]) => { window.show(o, f, t); }",
                      [{"road": road, "reconfigure": step == 0}, frame, now])
        m = page.evaluate("() => ({ cover: window.view.finishCoverage('main'), seat: window.view.seat })")
        coverage.append(m["cover"])
        seats.append(m["seat"])
        if on_road:
            y += 21.0 / 30
    print(f"\nfinish: at most {max(coverage):.1%} of the windscreen")
    assert max(coverage) <= 0.3, max(coverage)
    assert max(coverage) > 0.01  # the gantry was in sight on the way (the measure sees it)
    coasting = [s for s in seats if s["coasting"]]
    assert coasting, "the camera never coasted past the end"
    assert coasting[0]["y"] > road
    assert coasting[-1]["v"] == 0 and coasting[-1]["y"] > coasting[0]["y"] + 20  # rolled on, then stopped
    ys = [s["y"] for s in coasting]
    assert all(b >= a for a, b in zip(ys, ys[1:], strict=False))


def test_a_glance_over_the_shoulder_turns_the_head_and_shows_the_car_beside(page):
    """Without side windows the car abeam is out of sight; holding the left glance brings it into the
    windscreen's picture, letting go turns the head back. With glance off in the protocol, the key does
    nothing."""
    human = {"x": 2.0, "y": 10.0, "v": 15.0, "heading": 0.0}
    robot = {"x": 6.0, "y": 10.5, "v": 15.0, "heading": 0.0}
    f = _frame(human, robot)
    assert _look(page, {"view_options": {"side_windows": False}}, f, 1000, [[6.0, 10.5, 0.65, ["main"]]]) == [None]
    assert page.evaluate("() => window.view.setGlance('left', true)") is True
    for k in range(1, 40):
        page.evaluate("([f, t]) => { window.show({ reconfigure: false }, f, t); }", [f, 1000 + 33 * k])
    assert page.evaluate("() => window.view.glanceDeg") > 70
    [found] = _look(page, {"reconfigure": False}, f, 1000 + 33 * 40, [[6.0, 10.5, 0.65, ["main"]]])
    assert found is not None and _share(found["px"], ROBOT, 10) > 0.5, found
    page.evaluate("() => window.view.setGlance('left', false)")
    for k in range(40, 80):
        page.evaluate("([f, t]) => { window.show({ reconfigure: false }, f, t); }", [f, 1000 + 33 * k])
    assert abs(page.evaluate("() => window.view.glanceDeg")) < 5
    page.evaluate("([f]) => { window.show({ view_options: { side_windows: false, glance: false } }, f, 5000); }", [f])
    assert page.evaluate("() => window.view.setGlance('left', true)") is False
