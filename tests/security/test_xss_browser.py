"""Stored XSS (issue 13, point 3): payloads in every field a participant or an experimenter can set
(protocol texts, questions, study name and description, completion codes and redirects, link labels,
crowdsourcing ids), rendered in a real headless Chromium on every page that shows them; none runs.

Detection: every page starts with ``window.__xss = 0`` (an init script) and the payloads add to it or
open a dialog. A positive control first shows the payloads do run when put into a page unprotected.
"""

from __future__ import annotations

from urllib.parse import quote

import httpx
import pytest

from server.db import Database, queries
from study_protocol.schema import Crowdsourcing, Eligibility, Option, Question, StudyInfo
from tests.admin.conftest import drive
from tests.integration.live_server import quick_protocol
from tests.security.conftest import PASSWORD, USERNAME, serve

pytestmark = [pytest.mark.browser, pytest.mark.integration]

MARK = "XSS-MARK"
RUN = "window.__xss=(window.__xss||0)+1"
LONG = (f'<img src=x onerror="{RUN}">{MARK}<script>{RUN};alert(1)</script><svg onload="{RUN}"></svg>'
        f'"\'><iframe src="javascript:parent.{RUN}"></iframe><a href="javascript:{RUN}" id=xl>x</a> '
        f"[md link](javascript:{RUN}) ![md img](x){{onerror={RUN}}} <details open ontoggle=\"{RUN}\">")
SHORT = f'"><img src=x onerror={RUN}>{MARK}<script>alert(1)</script>'  # fields with a length limit


def _protocol():
    p = quick_protocol(countdown_s=1, trials=1)
    texts = {name: f"# Title {MARK}\n\n{LONG}\n" for name in p.text_content}
    questions = [Question(id=q.id, text=f"{q.text} {LONG}", help=LONG,
                          options=[Option(value=o.value, label=f"{o.label} {SHORT}") for o in q.options])
                 for q in p.questionnaire]
    return p.model_copy(update={
        "text_content": texts, "questionnaire": questions,
        "study": StudyInfo(name=f"Study {SHORT}", description=LONG),
        "crowdsourcing": Crowdsourcing(completion_url=f"javascript:{RUN}", completion_code=SHORT),
        "eligibility": Eligibility(driving_licence=True, completion_code=f"S{SHORT}",
                                   completion_url=f"javascript:{RUN}//{{code}}")})


@pytest.fixture(scope="module")
def xss_context(browser):
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    ctx.add_init_script("window.__xss = 0;")
    yield ctx
    ctx.close()


def _executed(page, dialogs: list[str]) -> int:
    page.wait_for_timeout(400)  # image errors, toggles and frames fire after load
    return int(page.evaluate("() => window.__xss")) + len(dialogs)


def _open(context, url: str, *, wait_for: str | None = None, text: bool = True) -> tuple[int, str]:
    """Load ``url``; (how many payloads ran, the page's visible text)."""
    page = context.new_page()
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    try:
        page.goto(url, timeout=240_000)  # the report page runs the analysis: slow on a loaded machine
        if wait_for:
            page.wait_for_selector(wait_for, timeout=20_000)
        page.wait_for_load_state("networkidle")
        for link in page.query_selector_all("a[href^='javascript:'], #completion-link"):
            link.click(no_wait_after=True, timeout=2000)
        ran = _executed(page, dialogs)
        return ran, page.inner_text("body") if text else ""
    finally:
        page.close()


def test_the_payloads_run_on_an_unprotected_page(xss_context):
    """The positive control: without the server's defences the same payloads do run."""
    page = xss_context.new_page()
    dialogs: list[str] = []
    page.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    page.set_content("<main id=m></main>")
    page.evaluate("(html) => { document.getElementById('m').innerHTML = html; }", LONG)
    assert _executed(page, dialogs) >= 1
    page.close()


def test_no_payload_runs_on_any_page(xss_context, tmp_path):
    context = xss_context
    with serve(tmp_path, protocol=_protocol()) as srv:
        seen: dict[str, tuple[int, bool]] = {}

        def check(name: str, url: str, **kw) -> None:
            ran, body = _open(context, url, **kw)
            seen[name] = (ran, MARK in body)

        api = httpx.Client(base_url=srv.base, timeout=60)
        db = Database(srv.db_url)
        # a participant with a payload for a crowdsourcing id and a label, through every step
        r = api.get(f"{srv.study_link}?PROLIFIC_PID={quote(SHORT)}&label={quote(SHORT)}", follow_redirects=False)
        token = r.headers["location"].rsplit("/", 1)[1]
        page = f"{srv.base}/p/{token}"
        check("consent", page, wait_for="#consent-agree")
        assert api.post(f"/api/p/{token}/consent", json={"agree": True}).status_code == 200
        assert api.post(f"/api/p/{token}/demographics", json={"gender": "female", "age": 30,
                                                                "driving_licence": True}).status_code == 200
        check("instructions", page, wait_for="#instructions-start")
        assert api.post(f"/api/p/{token}/instructions", json={}).status_code == 200
        trial_ids = []
        for index in range(2):  # the practice and the one trial
            trial_ids.append(drive(db, token))
            if api.get(f"/api/p/{token}/state").json()["step"] == "questions":
                check(f"questions {index}", page, wait_for="#answers-submit")
                assert api.post(f"/api/p/{token}/answers", json={"trial_index": index, "q1": 1, "q2": 1}
                                ).status_code == 200
        assert api.get(f"/api/p/{token}/state").json()["step"] == "debrief"
        check("debrief", page, wait_for="#completion-code")
        # a participant screened out (no driving licence): the screened-out text, code and redirect
        r = api.get(f"{srv.study_link}?label={quote(SHORT)}", follow_redirects=False)
        other = r.headers["location"].rsplit("/", 1)[1]
        assert api.post(f"/api/p/{other}/consent", json={"agree": True}).status_code == 200
        r = api.post(f"/api/p/{other}/demographics", json={"gender": "male", "age": 40, "driving_licence": False})
        assert r.json()["step"] == "screened_out"
        check("screened out", f"{srv.base}/p/{other}", wait_for="#completion-code")
        # a participant still driving shows on the live view (its label and id)
        r = api.get(f"{srv.study_link}?label={quote(SHORT)}&PROLIFIC_PID=live{quote(SHORT)}",
                    follow_redirects=False)
        # the experimenter: links with payload labels, then every admin view
        r = context.request.post(srv.base + "/api/admin/login", data={"username": USERNAME, "password": PASSWORD})
        assert r.ok, r.text()
        csrf = r.json()["csrf_token"]
        with db.session() as s:
            study_id = queries.list_studies(s)[-1].id
        for body in ({"count": 1, "label": LONG[:180]}, {"count": 3, "label": SHORT}):
            r = context.request.post(f"{srv.base}/api/admin/studies/{study_id}/links", data=body,
                                     headers={"X-CSRF-Token": csrf})
            assert r.status == 201, r.text()
        admin = f"{srv.base}/admin"
        check("admin studies", f"{admin}#/studies", wait_for="main table")
        check("admin overview", f"{admin}#/studies/{study_id}", wait_for="main h1")
        check("admin links", f"{admin}#/studies/{study_id}/links", wait_for="main table")
        check("admin dashboard", f"{admin}#/studies/{study_id}/dashboard", wait_for="main table")
        check("admin trials", f"{admin}#/studies/{study_id}/trials", wait_for="main table")
        check("admin data", f"{admin}#/studies/{study_id}/data", wait_for="main h2")
        check("admin replay", f"{admin}#/trials/{trial_ids[-1]}", wait_for="canvas")
        check("admin live", f"{admin}#/live", wait_for="main h1")
        check("report", f"{srv.base}/api/admin/studies/{study_id}/report")
        check("already taking part", f"{srv.base}{srv.study_link}?PROLIFIC_PID={quote(SHORT)}")
        db.dispose()
        api.close()
        assert "Traceback" not in srv.log()
    ran = {name: n for name, (n, _shown) in seen.items() if n}
    print(f"\nFIGURES xss: pages={len(seen)} payloads_ran={sum(n for n, _s in seen.values())}")
    assert not ran, f"payloads ran on: {ran}"
    shown = {name for name, (_n, s) in seen.items() if s}
    # the payloads' text is on the page (escaped), so each page did show its field
    expected = {"consent", "instructions", "questions 1", "debrief", "screened out", "admin studies",
                "admin overview", "admin links", "admin trials", "report"}
    assert expected <= shown, expected - shown
