"""The road view uses the window: on a landscape window the road runs left to right along the long
side, with at least 70 m ahead of and 20 m behind the participant's car visible and the car at least
40 px long at 1280x720; a portrait window keeps the road running up the screen. Checked on the real
driving page (a real server and worker) from what the renderer reports and from the canvas's pixels.
Also: the robot's indicator stands out against every car colour of the palette (WCAG contrast)."""

from __future__ import annotations

import base64
import io
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from study_protocol import load_protocol
from study_protocol.schema import StartState
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server, quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

ROAD_JS = Path(__file__).resolve().parents[2] / "web" / "common" / "road.js"
ASPHALT = "#464b52"  # web/common/road.js COLOURS.asphalt


def _indicator_colour() -> str:
    found = re.search(r'export const INDICATOR_COLOUR = "(#[0-9a-fA-F]{6})";', ROAD_JS.read_text())
    assert found, "web/common/road.js no longer exports INDICATOR_COLOUR as a #rrggbb literal"
    return found.group(1)


def _luminance(colour: str) -> float:
    """WCAG 2 relative luminance."""
    channels = [int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)]
    lin = [c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4 for c in channels]
    return 0.2126 * lin[0] + 0.7152 * lin[1] + 0.0722 * lin[2]


def _contrast(a: str, b: str) -> float:
    hi, lo = sorted((_luminance(a), _luminance(b)), reverse=True)
    return (hi + 0.05) / (lo + 0.05)


def test_the_wcag_formula_here_is_the_standard_one():
    assert _contrast("#000000", "#ffffff") == pytest.approx(21.0)
    assert _contrast("#777777", "#ffffff") == pytest.approx(4.48, abs=0.01)  # the classic borderline grey
    assert _contrast("#ffb300", "#ff7f0e") < 3  # the old amber on the old orange failed


@pytest.mark.parametrize("where, palette", [
    ("the paper's protocol", load_protocol().start.robot_palette),
    ("the schema's default", StartState().robot_palette),
])
def test_the_indicator_stands_out_on_every_car_colour(where, palette):
    indicator = _indicator_colour()
    ratios = {colour: round(_contrast(indicator, colour), 2) for colour in palette}
    assert all(r >= 3.0 for r in ratios.values()), f"{where}: contrast of {indicator} on {ratios}"


def _car_box(img: np.ndarray, colour: str, tol: int = 1) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) of the largest patch of `colour`: the participant's car body (a few
    anti-aliased pixels of the white text come close to its colour too)."""
    from scipy import ndimage

    target = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    mask = np.abs(img[..., :3].astype(int) - target).max(axis=-1) <= tol
    # the windows split the body's colour into parts: join what is within a few pixels
    labels, n = ndimage.label(ndimage.binary_closing(mask, structure=np.ones((9, 9)), border_value=0))
    assert n > 0, "the participant's car is not drawn"
    sizes = ndimage.sum(mask, labels, index=range(1, n + 1))
    biggest = labels == (int(np.argmax(sizes)) + 1)
    ys, xs = np.nonzero(biggest & mask)
    assert len(xs) > 100, "the participant's car is not drawn"
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def _near(img: np.ndarray, colour: str, tol: int) -> np.ndarray:
    target = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    return np.abs(img[..., :3].astype(int) - target).max(axis=-1) <= tol


def _canvas_pixels(page, selector: str) -> np.ndarray:
    """The canvas's own pixels (toDataURL: without the page's overlays such as the panel on top)."""
    url = page.eval_on_selector(selector, "el => el.toDataURL('image/png')")
    return np.array(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))


def _reach_the_drive(page, server) -> dict:
    """Join, answer, look at the instructions' picture, start the practice drive; returns what the
    picture's renderer reported."""
    join_and_answer_demographics(page, server.base + server.study_link)
    page.wait_for_selector("canvas#preview-road")
    page.wait_for_selector("canvas#preview-road[data-layout]", state="attached")
    # the indicator blinks: look at a few pictures until one shows it lit
    lit = 0
    for _ in range(8):
        shot = _canvas_pixels(page, "#preview-road")
        lit = max(lit, int(_near(shot, _indicator_colour(), 8).sum()))
        if lit:
            break
        page.wait_for_timeout(120)
    assert lit > 0, "the instructions' picture never shows the indicator lit"
    preview = page.eval_on_selector("#preview-road", "el => ({...el.dataset})")
    page.click("#instructions-start")
    # the start state is drawn before and during the countdown (the protocol's countdown is 3 s here)
    page.wait_for_selector("#countdown:not([hidden])", timeout=120_000)
    # (selectors, not a JavaScript predicate: the page's Content-Security-Policy forbids eval)
    page.wait_for_selector("#hud-distance:text-matches('[0-9]')", timeout=120_000)
    return preview


def test_the_road_view_uses_the_window(browser, tmp_path):
    protocol = quick_protocol(countdown_s=3, trials=1)
    car_m = protocol.car.length_m
    human = protocol.start.human_colour
    with live_server(tmp_path, protocol=protocol, pool_size=1, world="kinematic") as server:
        # --- landscape, 1280x720: the road left to right, the camera on the participant's car
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        errors: list[str] = []
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        preview = _reach_the_drive(page, server)
        assert preview["layout"] == "landscape"
        m = page.eval_on_selector("canvas#road", "el => ({...el.dataset, w: el.clientWidth, h: el.clientHeight})")
        shot = _canvas_pixels(page, "canvas#road")
        page.close()
        assert m["layout"] == "landscape" and m["camera"] == "human"
        assert shot.shape[1] == m["w"] and shot.shape[1] > shot.shape[0]
        px_per_m = float(m["pxPerM"])
        assert float(m["carLengthPx"]) >= 40 and float(m["aheadM"]) >= 70 and float(m["behindM"]) >= 20
        left, top, right, bottom = _car_box(shot, human)
        length_px, width_px = right - left, bottom - top
        assert length_px >= 40, f"the car is {length_px} px long"
        assert length_px > 2 * width_px, "the car does not lie along the road (left to right)"
        assert length_px == pytest.approx(car_m * px_per_m, rel=0.1)  # the reported scale is the drawn one
        ahead_m = (shot.shape[1] - right) / px_per_m  # from the car's front to the canvas's right edge
        behind_m = left / px_per_m  # from its rear to the left edge
        assert ahead_m >= 70 and behind_m >= 20, (ahead_m, behind_m)
        # the road crosses the whole canvas at the car's height: asphalt at both ends of that row band
        band = _near(shot[top:bottom], ASPHALT, 6)
        assert band[:, :20].any() and band[:, -20:].any(), "the road does not run along the long side"
        assert not _near(shot[:, shot.shape[1] // 2], ASPHALT, 6)[:20].any(), "asphalt at the top: not landscape"

        # --- portrait: today's layout, the road up the screen
        page = browser.new_page(viewport={"width": 600, "height": 1000})
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        preview = _reach_the_drive(page, server)
        assert preview["layout"] == "portrait"
        m = page.eval_on_selector("canvas#road", "el => ({...el.dataset, w: el.clientWidth, h: el.clientHeight})")
        shot = _canvas_pixels(page, "canvas#road")
        page.close()
        assert m["layout"] == "portrait" and shot.shape[0] > shot.shape[1]
        left, top, right, bottom = _car_box(shot, human)
        assert bottom - top > 2 * (right - left), "the car does not lie along the road (bottom to top)"
        px_per_m = float(m["pxPerM"])
        assert bottom - top == pytest.approx(car_m * px_per_m, rel=0.1)
        assert (top / px_per_m, (shot.shape[0] - bottom) / px_per_m) > (25, 15)  # ahead up, behind down
        column = _near(shot[:, left:right], ASPHALT, 6)
        assert column[:20].any() and column[-20:].any(), "the road does not run up the screen"
        assert errors == []


CAMERA_SCRIPT = """async ([roadM]) => {
  const { RoadView } = await import('/web/common/road.js');
  const canvas = document.createElement('canvas');
  canvas.style.cssText = 'position:fixed;left:0;top:0;width:1280px;height:600px';
  document.body.append(canvas);
  const view = new RoadView(canvas, {road: {length_m: roadM, lanes: 2, lane_width_m: 4},
                                     car: {length_m: 5, width_m: 1.8},
                                     human: {colour: '#f2f2f2', goal_lane: 1},
                                     robot: {colour: '#1f77b4', goal_lane: 0}});
  const car = (y, lane) => ({y, x: 2 + 4 * lane, v: 15, lane});
  const frame = (tick, human, robot) => ({type: 'frame', tick, t: tick * 0.2, human, robot, robot_signal: null,
                                          distance_to_end_m: 0});
  const out = {};
  let now = 1000;
  const draw = (f) => { now += 16; view.draw(f, f, 1, {nowMs: now}); return {...view.metrics}; };
  out.start = draw(frame(0, car(0, 0), car(0, 1)));
  out.nearEnd = draw(frame(1, car(roadM - 10, 0), car(roadM - 40, 1)));
  // the participant's car has left; the other car is 40 m behind the end, out of the picture before
  let last;
  for (let i = 0; i < 120; i++) last = draw(frame(2, null, car(roadM - 40, 1)));
  out.otherCar = last;
  out.bothGone = draw(frame(3, null, null));
  return out;
}"""


def test_the_camera_shows_the_end_and_then_the_other_car(browser, tmp_path):
    road_m = 200.0
    with live_server(tmp_path, pool_size=0, world="kinematic") as server:
        page = browser.new_page(viewport={"width": 1280, "height": 720})
        page.goto(server.base + "/admin/login")
        m = page.evaluate(CAMERA_SCRIPT, [road_m])
        page.close()
    assert m["start"]["layout"] == "landscape" and m["start"]["camera"] == "human"
    assert (m["start"]["aheadM"], m["start"]["behindM"]) == (pytest.approx(75), pytest.approx(25))
    # 10 m before the end the camera has stopped: the end is in view, not 75 m of grass beyond it
    near = m["nearEnd"]
    assert near["camera"] == "human" and near["aheadM"] < 30 and near["aheadM"] >= 10 + 2.5
    # once the participant's car has left the road, the camera goes over to the other car (no empty road)
    assert m["otherCar"]["camera"] == "robot" and m["otherCar"]["behindM"] >= 20
    assert m["bothGone"]["camera"] == "none"
