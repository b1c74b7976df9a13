"""Two people on one road (issue 29), in real headless Chromium: two participant pages reach a
human-partner trial, the first waits in the lobby (the page says so, with its wait), the second pairs
with it; both drive the one drive with real arrow keys, each seeing their own car as "you", and both
answer. The stored drive holds both participants' keys. Every wait is on the pages' or the database's
state, never on the clock."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from server.db.models import Participant, Tick, Trial
from tests.browser.pages import join_and_answer_demographics
from tests.integration.live_server import live_server
from tests.pairing.helpers import pair_protocol

pytestmark = [pytest.mark.browser, pytest.mark.integration]

WAIT_MS = 180_000


def _to_drive(browser, server, label: str, errors: list[str]):
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    page = context.new_page()
    page.on("pageerror", lambda exc: errors.append(f"{label}: {exc}"))
    join_and_answer_demographics(page, server.base + server.study_link + f"?label={label}")
    page.wait_for_selector("#instructions-start")
    page.goto(page.url.split("?")[0] + "?debug=view")  # the test hook; the server keeps the step
    page.click("#instructions-start")
    return page


def _paired(browser, server, errors: list[str]):
    """Two pages, "first" and "second", paired in the lobby: the first waits there and its page says so
    (with its wait), then the second arrives; returns both once both drives are past the countdown."""
    first = _to_drive(browser, server, "first", errors)
    first.wait_for_function("() => document.querySelector('.drive-message-title')?.textContent"
                            "?.startsWith('Waiting for another participant')", polling=100, timeout=WAIT_MS)
    first.wait_for_function("() => /Waiting for [1-9]/.test(document.body.innerText)", polling=100,
                            timeout=WAIT_MS)
    second = _to_drive(browser, server, "second", errors)
    for page in (first, second):  # both get the drive: countdown, then Go
        page.wait_for_selector("#countdown.countdown-go", state="attached", timeout=WAIT_MS)
    return first, second


def _host_and_guest(s) -> tuple[Trial, Trial]:
    """The first's and the second's trial rows, one drive: the first's row holds it."""
    people = {p.label: p for p in s.scalars(select(Participant)).all()}
    rows = {label: s.scalar(select(Trial).where(Trial.participant_id == p.id)) for label, p in people.items()}
    host, guest = rows["first"], rows["second"]
    assert host.partner == guest.partner == "human" and guest.drive_trial_id == host.id
    return host, guest


def _speed_up(page) -> None:
    """Hold ArrowUp until this page's own car (its frame's `human`) has sped up, then let go."""
    page.wait_for_function("() => (window.__driveDebug?.frame?.tick ?? 0) >= 1", polling=100, timeout=WAIT_MS)
    v0 = page.evaluate("() => window.__driveDebug.frame.human.v")
    page.keyboard.down("ArrowUp")
    page.wait_for_function("(v0) => { const f = window.__driveDebug?.frame; "
                           "return !f?.human || f.human.v > v0 + 0.5; }", arg=v0, polling=100, timeout=WAIT_MS)
    page.keyboard.up("ArrowUp")


def _answer(page, q1: int, q2: int) -> None:
    page.wait_for_selector(f'.answer[data-q="q1"][data-value="{q1}"]', timeout=WAIT_MS)
    page.click(f'.answer[data-q="q1"][data-value="{q1}"]')
    page.click(f'.answer[data-q="q2"][data-value="{q2}"]')
    page.click("#answers-submit")


def test_two_pages_are_paired_and_drive_one_trial_with_real_keys(browser, tmp_path):
    protocol = pair_protocol(timeout_s=120.0, time_cap_s=12.0, road_m=200.0)
    with live_server(tmp_path, protocol=protocol, pool_size=1) as server:
        errors: list[str] = []
        first, second = _paired(browser, server, errors)
        # each sees their own car as "you": the first's car is the second's other car and vice versa
        f1 = first.evaluate("() => window.__driveDebug.frame")
        f2 = second.evaluate("() => window.__driveDebug.frame")
        assert f1["human"]["lane"] != f2["human"]["lane"]
        _speed_up(first)
        _speed_up(second)
        _answer(first, 2, 1)
        _answer(second, 0, 2)
        for page in (first, second):
            page.wait_for_function("() => !document.querySelector('#answers-submit')", polling=100, timeout=WAIT_MS)
        assert errors == []
        db = server.db()
        with db.session() as s:
            host, guest = _host_and_guest(s)
            ticks = s.scalars(select(Tick).where(Tick.trial_id == host.id).order_by(Tick.tick)).all()
            assert s.scalars(select(Tick).where(Tick.trial_id == guest.id)).all() == []
            # the one stored drive holds both participants' real keys
            assert "up" in [k.keys for k in ticks] and "up" in [k.partner_keys for k in ticks]
            assert (host.response.q1, host.response.q2) == (2, 1)
            assert (guest.response.q1, guest.response.q2) == (0, 2)
        db.dispose()


def test_a_partner_closing_their_tab_mid_drive_is_replaced_by_the_robot_and_the_other_drives_on(browser, tmp_path):
    """`[pairing] on_partner_lost = "robot"`: the second closes their tab after Go; past partner_grace_s the
    robot drives their car from a stored tick, the first page is told and drives on to its questions."""
    protocol = pair_protocol(timeout_s=120.0, time_cap_s=20.0, road_m=200.0, on_partner_lost="robot",
                             partner_grace_s=2.0)
    with live_server(tmp_path, protocol=protocol, pool_size=1) as server:
        errors: list[str] = []
        first, second = _paired(browser, server, errors)
        # every text the first page's banner shows from here on (a banner may be replaced quickly)
        first.evaluate("""() => { window.__banners = [];
            const el = document.querySelector('#banner');
            new MutationObserver(() => window.__banners.push(el.textContent))
              .observe(el, {childList: true, characterData: true, subtree: true}); }""")
        second.context.close()
        first.wait_for_function("() => window.__banners.some(t => t.includes('The other participant has left')"
                                " && t.includes('computer drives their car'))", polling=100, timeout=WAIT_MS)
        _speed_up(first)
        _answer(first, 1, 1)
        first.wait_for_function("() => !document.querySelector('#answers-submit')", polling=100, timeout=WAIT_MS)
        assert errors == []
        db = server.db()
        with db.session() as s:
            host, guest = _host_and_guest(s)
            assert host.outcome is not None and host.partner_left_tick is not None and host.partner_left_tick > 0
            ticks = s.scalars(select(Tick).where(Tick.trial_id == host.id).order_by(Tick.tick)).all()
            # the second's keys until they left; from the stored tick on, the robot drove their car
            assert all(k.partner_keys is not None for k in ticks[1:host.partner_left_tick])
            assert all(k.partner_keys is None for k in ticks[host.partner_left_tick:] if k.robot_action is not None)
            assert (host.response.q1, host.response.q2) == (1, 1)
        db.dispose()
