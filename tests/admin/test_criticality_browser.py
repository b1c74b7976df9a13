"""The criticality measures on the admin pages in headless Chromium against a real `merge-study serve`:
the dashboard's table per condition, the trial list's min TTC, the replay's measures and, at each
tick, the safety layer's record with its proper response."""

from __future__ import annotations

import dataclasses
import statistics

import pytest

from server.auth import hash_password
from server.db import queries
from server.db.models import Participant, Trial
from study_protocol import load_protocol
from tests.admin.test_admin_browser import CHROMIUM_ARGS, PASSWORD, USERNAME, browser  # noqa: F401
from tests.db.scripted import run_scripted
from tests.integration.live_server import live_server

pytestmark = [pytest.mark.browser, pytest.mark.integration]


def _store(db, protocol) -> list[int]:
    """Two participants' practice and first analysed trials; tick 4 of each records a proper response."""
    with db.session() as s:
        queries.create_admin(s, USERNAME, hash_password(PASSWORD))
        study = queries.list_studies(s)[0]
        pids = [queries.create_participant(s, study, label=f"c{i}").id for i in range(2)]
    ids = []
    for pid in pids:
        with db.session() as s:
            specs = queries.schedule_of(s.get(Participant, pid))[:2]
        for spec in specs:
            result, ticks = run_scripted(protocol, spec)
            ticks = [dataclasses.replace(t, planner={**(t.planner or {}),
                                                     "safety_response": "brake" if t.tick == 4 else None})
                     for t in ticks]
            with db.session() as s:
                trial = queries.start_trial(s, s.get(Participant, pid), spec, planner_mode="exact", world="kinematic")
                queries.add_ticks(s, trial.id, ticks)
                queries.finish_trial(s, trial.id, result)
                ids.append(trial.id)
    return ids


def test_the_admin_pages_show_the_criticality(tmp_path, browser):  # noqa: F811
    protocol = load_protocol()
    with live_server(tmp_path, protocol=protocol, pool_size=1, world="kinematic") as server:
        db = server.db()
        ids = _store(db, protocol)
        with db.session() as s:
            analysed = [t for t in (s.get(Trial, i) for i in ids) if not t.practice]
            with_ttc = [t for t in analysed if t.min_ttc_s is not None]
            replayed = s.get(Trial, ids[1])
            replayed_ttc = replayed.min_ttc_s
        page = browser.new_page(viewport={"width": 1400, "height": 900}, bypass_csp=True)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.set_default_timeout(20_000)
        page.goto(server.base + "/admin#/studies")
        page.wait_for_url("**/admin/login**")
        page.fill("#username", USERNAME)
        page.fill("#password", PASSWORD)
        page.click("#login-submit")
        page.wait_for_selector("#new-study")

        page.goto(f"{server.base}/admin#/studies/1/dashboard")
        page.wait_for_selector("#criticality tr[data-road]")
        rows = page.locator("#criticality tr[data-road]")
        conditions = {(t.road_length_m, t.alpha) for t in analysed}
        assert rows.count() == len(conditions)
        shown = 0
        for i in range(rows.count()):
            cells = rows.nth(i).locator("td").all_inner_texts()
            road, alpha = float(cells[0]), float(cells[1])
            mine = [t for t in analysed if (t.road_length_m, t.alpha) == (road, alpha)]
            shown += int(cells[2])
            assert int(cells[2]) == len(mine)
            ttc = [t.min_ttc_s for t in mine if t.min_ttc_s is not None]
            assert cells[3] == (f"{statistics.median(ttc):.2f} ({len(ttc)})" if ttc else f"– ({len(ttc)})")
        assert shown == len(analysed) == 2

        page.goto(f"{server.base}/admin#/studies/1/trials")
        page.wait_for_selector(f"#trials tr[data-trial='{ids[1]}']")
        cell = page.get_attribute(f"#trials tr[data-trial='{ids[1]}'] td[data-ttc]", "data-ttc")
        assert (cell or None) == (None if replayed_ttc is None else str(replayed_ttc))

        page.goto(f"{server.base}/admin#/trials/{ids[1]}")
        page.wait_for_selector("#replay-play")
        assert "min TTC" in page.inner_text(".viewer")
        page.wait_for_function("document.querySelector('#replay-tick')?.textContent.includes('Safety layer')")
        for k in range(1, 5):  # tick 0 -> tick 4, one arrow key press per tick, each shown before the next
            page.keyboard.press("ArrowRight")
            page.wait_for_function(f"document.querySelector('#replay-tick').textContent.includes('Tick{k} (')")
        page.wait_for_function("document.querySelector('#replay-tick').textContent.includes('response: brake')")
        assert not errors, errors
        assert len(with_ttc) <= len(analysed)
