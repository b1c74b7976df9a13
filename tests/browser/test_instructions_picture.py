"""The instructions' picture in the study's view(s), in a real headless Chromium (software WebGL:
SwiftShader) against a real server: a first-person study's instructions show the start from the driver's
seat (web/common/firstperson.js), with its caption, and give the WebGL context back when the page moves
on; a top-down study's show the road from above; a study driven in both views shows both pictures; and
where the first-person renderer cannot start, the picture from above stands in with a note.
Everything waits on the page's state (`data-drawn`: the pictures drawn), never on the clock."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from study_protocol.schema import View
from tests.browser.pages import join_and_answer_demographics
from tests.browser.studies import live_studies
from tests.integration.live_server import quick_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

WAIT_MS = 120_000
SKY = "#a9cbe8"  # web/common/firstperson.js, COLOURS.sky
ASPHALT = "#464b52"  # web/common/firstperson.js and road.js, COLOURS.asphalt
ROBOT = "#d62728"  # study_protocol/schema.py, the first colour of start.robot_palette
FP = "canvas#preview-driver[data-view=first-person]"
TD = "canvas#preview-road[data-view=top-down]"


def _protocol(design: str, views: list[str]):
    p = quick_protocol(countdown_s=1, trials=2)
    return p.model_copy(update={"view": View(design=design, views=views)})


@pytest.fixture(scope="module")
def studies(tmp_path_factory):
    protocols = {"top-down": _protocol("fixed", ["top-down"]),
                 "first-person": _protocol("fixed", ["first-person"]),
                 "within": _protocol("within", ["top-down", "first-person"])}
    with live_studies(tmp_path_factory.mktemp("instructions-picture"), protocols) as (server, links):
        yield server, links


def _instructions(browser, server, link: str, init_script: str | None = None):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    if init_script:
        page.add_init_script(init_script)
    join_and_answer_demographics(page, server.base + link)
    page.wait_for_selector("#instructions-start", timeout=WAIT_MS)
    return page, errors


def _share(img: np.ndarray, colour: str, tol: int) -> float:
    rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    return float((np.abs(img[..., :3].astype(int) - rgb).max(axis=-1) <= tol).mean())


def _first_person_picture(page) -> np.ndarray:
    """The first-person picture as shown, once it has been drawn (a screenshot of the element: the WebGL
    canvas's own buffer is cleared after it is shown)."""
    page.wait_for_selector(FP + "[data-drawn]", state="visible", timeout=WAIT_MS)
    return np.array(Image.open(io.BytesIO(page.locator(FP).screenshot())).convert("RGB"))


def _check_first_person(page) -> None:
    label = page.get_attribute(FP, "aria-label")
    assert "driver's seat" in label, label
    caption = page.inner_text("#preview-first-person figcaption")
    assert caption.startswith("What you will see: the view from the driver's seat"), caption
    shot = _first_person_picture(page)
    assert shot.shape[0] > 150 and shot.shape[1] > 300, shot.shape
    # not blank: the sky above the road, the road ahead
    assert _share(shot, SKY, 6) > 0.05, "no sky in the first-person picture"
    assert _share(shot, ASPHALT, 6) > 0.02, "no road in the first-person picture"
    # and the other car alongside, through a side window (the protocol's palette's first colour)
    assert _share(shot, ROBOT, 10) > 0.003, "the other car is not in the first-person picture"


def test_a_first_person_study_shows_the_view_from_the_drivers_seat(browser, studies):
    server, links = studies
    page, errors = _instructions(browser, server, links["first-person"])
    _check_first_person(page)
    assert page.locator("canvas#preview-road").count() == 0  # not the picture from above
    assert page.locator("#preview-note").count() == 0
    # the WebGL context is given back when the page moves on (to the practice drive)
    page.eval_on_selector(FP, """c => c.addEventListener("webglcontextlost", () => {
        window.__previewContextLost = true; })""")
    page.click("#instructions-start")
    page.wait_for_function("() => window.__previewContextLost === true", polling=100, timeout=WAIT_MS)
    assert page.locator(FP).count() == 0
    assert errors == []
    page.close()


def test_a_top_down_study_shows_the_road_from_above(browser, studies):
    server, links = studies
    page, errors = _instructions(browser, server, links["top-down"])
    page.wait_for_selector(TD + "[data-layout]", state="visible", timeout=WAIT_MS)
    assert page.locator("canvas#preview-driver").count() == 0
    assert "The start of a drive" in page.inner_text("#preview figcaption")
    assert errors == []
    page.close()


def test_a_study_in_both_views_shows_both_pictures(browser, studies):
    server, links = studies
    page, errors = _instructions(browser, server, links["within"])
    page.wait_for_selector("#previews", timeout=WAIT_MS)
    page.wait_for_selector(TD + "[data-layout]", state="visible", timeout=WAIT_MS)
    assert page.inner_text("#preview figcaption").startswith("What you will see: the road from above.")
    _check_first_person(page)
    assert errors == []
    page.close()


def test_without_the_first_person_renderer_the_picture_from_above_stands_in(browser, studies):
    server, links = studies
    # WebGL works (the page's probe passes) but not on the picture's own canvas: the renderer fails
    no_webgl_there = """(() => { const get = HTMLCanvasElement.prototype.getContext;
        HTMLCanvasElement.prototype.getContext = function (kind, ...rest) {
            return this.id === "preview-driver" && /webgl/.test(kind) ? null : get.call(this, kind, ...rest); };
    })()"""
    page, _ = _instructions(browser, server, links["first-person"], init_script=no_webgl_there)
    page.wait_for_selector(TD + "[data-layout]", state="visible", timeout=WAIT_MS)
    page.wait_for_selector("#preview-note", timeout=WAIT_MS)
    assert "driver's seat" in page.inner_text("#preview-note")
    assert page.locator("canvas#preview-driver").count() == 0
    page.close()
