"""Real Chromium through nginx with TLS (deploy/nginx/merge-study.conf rendered with a self-signed
certificate the test makes) in front of two real nodes on one real PostgreSQL, as a study runs in the
field: with ``MERGE_STUDY_PUBLIC_URL`` unset (the links are built from the browser's Host and scheme)
and set (to another name of the proxy, so a link from the request would differ).

- An attacker at another client address (127.0.0.2) fails logins until refused: the login limit
  counts that address, not nginx's, so the experimenter's login from Chromium (127.0.0.1) is not
  refused; it is not refused for its origin either (no 403), and its cookie is Secure.
- The admin page shows the study link at the public host with https; the nodes print it so when the
  public URL is set.
- A participant opens that link in Chromium and drives: the driving socket is wss at the public host,
  frames arrive, the drive is stored; the join cookie is Secure. The experimenter watches the drive
  live: the spectator socket (wss) gets frames.
"""

from __future__ import annotations

import ssl
import uuid

import httpx
import psycopg
import pytest
from sqlalchemy import select

from server.auth import hash_password
from server.db import Database, queries
from server.db.models import LoginAttempt, Participant, Tick, Trial
from tests.browser.conftest import CHROMIUM_ARGS, chromium_path
from tests.browser.pages import join_and_answer_demographics
from tests.db.conftest import _libpq
from tests.integration.live_server import quick_protocol
from tests.scaleout.cluster import Nginx, Node, make_certificate

pytestmark = [pytest.mark.integration, pytest.mark.postgres, pytest.mark.browser]

USER, PASSWORD = "experimenter", "correct horse battery staple"
ATTACKER = "127.0.0.2"  # another client address on loopback (Chromium connects from 127.0.0.1)


@pytest.fixture(scope="module")
def chromium():
    path = chromium_path()
    if path is None:
        pytest.fail("chromium is not installed (scripts/test installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(params=["public-url-unset", "public-url-set"])
def field(request, pg_admin_url, tmp_path):
    """Two nodes behind nginx with TLS; yields (nginx, nodes, db, study token, public base, cert)."""
    name = f"ms_tls_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    url = pg_admin_url.set(drivername="postgresql+psycopg", database=name).render_as_string(hide_password=False)
    db = Database(url)
    db.upgrade()
    # the practice drive long enough to watch: the paper's road, the participant braking meanwhile
    protocol = quick_protocol(countdown_s=1, practice_road_m=200.0, trials=1)
    with db.session() as s:
        token = queries.create_study(s, protocol, seed=5, status="open").study_link_token
        queries.create_admin(s, USER, hash_password(PASSWORD))
    nodes = [Node(tmp_path / nid, url, nid, pool_size=1) for nid in ("tls-a", "tls-b")]
    cert, key = make_certificate(tmp_path / "tls")
    nginx = Nginx(tmp_path / "nginx", [n.port for n in nodes], tls=(cert, key))
    public = f"https://localhost:{nginx.port}" if request.param == "public-url-set" else ""
    for node in nodes:
        node.env["MERGE_STUDY_PUBLIC_URL"] = public
    try:
        for node in nodes:
            node.launch()
        for node in nodes:
            node.wait_ready()
        nginx.start()
        yield nginx, nodes, db, token, public or nginx.base, cert
    finally:
        nginx.stop()
        for node in nodes:
            node.stop()
        db.dispose()
        with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _frames(page, path_part: str) -> dict:
    """Counts the frames each socket of `page` whose URL contains `path_part` receives, by URL."""
    got: dict = {}

    def opened(ws):
        if path_part in ws.url:
            got.setdefault(ws.url, 0)
            ws.on("framereceived", lambda _payload: got.__setitem__(ws.url, got[ws.url] + 1))

    page.on("websocket", opened)
    return got


def _poll(page, check, what: str, timeout_ms: int = 60_000) -> None:
    waited = 0
    while not check():
        assert waited < timeout_ms, what
        page.wait_for_timeout(100)
        waited += 100


def test_participant_and_admin_in_chromium_through_nginx_with_tls(field, chromium):
    nginx, nodes, db, token, public, cert = field
    link = f"{public}/join/{token}"
    assert public.startswith("https://")
    if public != nginx.base:  # MERGE_STUDY_PUBLIC_URL set: every node prints the link at it
        for node in nodes:
            assert f"Participant link: {link}" in node.log(), node.log()

    # an attacker at another address fails logins until it is refused, under other users' names
    trust = ssl.create_default_context(cafile=str(cert))
    with httpx.Client(transport=httpx.HTTPTransport(local_address=ATTACKER, verify=trust), timeout=30) as attacker:
        codes = [attacker.post(f"{nginx.base}/api/admin/login",
                               json={"username": f"guess{i}", "password": "wrong"}).status_code for i in range(6)]
    assert codes == [401] * 5 + [429], codes
    with db.session() as s:
        keys = set(s.scalars(select(LoginAttempt.key)))
    assert f"ip:{ATTACKER}" in keys and not any(k.startswith("ip:127.0.0.1") for k in keys), keys

    # the experimenter logs in through nginx from Chromium (its own address, the admin page's origin)
    # ignore_https_errors: the test's self-signed certificate
    admin_ctx = chromium.new_context(ignore_https_errors=True, viewport={"width": 1400, "height": 900})
    participant_ctx = chromium.new_context(ignore_https_errors=True, viewport={"width": 1280, "height": 720})
    try:
        errors: list[str] = []
        logins: list[int] = []
        admin_ctx.on("response", lambda r: logins.append(r.status) if r.url.endswith("/api/admin/login") else None)
        admin = admin_ctx.new_page()
        admin.on("pageerror", lambda exc: errors.append(str(exc)))
        admin.goto(nginx.base + "/admin#/studies")
        admin.wait_for_url("**/admin/login**")
        admin.fill("#username", USER)
        admin.fill("#password", PASSWORD)
        with admin.expect_response(lambda r: r.url.endswith("/api/admin/login")) as login:
            admin.click("#login-submit")
        assert login.value.status == 200, login.value.text()
        admin.wait_for_selector("#new-study", timeout=30_000)
        assert logins == [200], logins
        cookie = next(c for c in admin_ctx.cookies() if c["name"] == "ms_admin")
        assert cookie["secure"] and cookie["httpOnly"], cookie
        with db.session() as s:
            study_id = queries.study_by_link_token(s, token).id
        admin.goto(f"{nginx.base}/admin#/studies/{study_id}")
        shown = admin.locator("tr:has(th:text-is('Study-wide link')) code").inner_text(timeout=30_000)
        assert shown == link, (shown, link)

        # a participant opens the link as shown and drives; the experimenter watches the drive
        page = participant_ctx.new_page()
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        drive_frames = _frames(page, "/ws/p/")
        join_and_answer_demographics(page, shown + "?label=tls")
        page.click("#instructions-start")
        page.wait_for_selector("canvas#road", state="visible", timeout=60_000)
        page.wait_for_selector("#hud-distance:text-matches('[0-9]')", timeout=60_000)
        page.keyboard.down("ArrowDown")  # slow: the drive lasts while the experimenter finds it
        with db.session() as s:
            p = s.scalars(select(Participant).where(Participant.label == "tls")).one()
            p_token, public_id = p.token, p.public_id
        host = public.removeprefix("https://")
        _poll(page, lambda: drive_frames.get(f"wss://{host}/ws/p/{p_token}", 0) > 5,
              f"no frames on the driving socket: {drive_frames}")
        join = next(c for c in participant_ctx.cookies() if c["name"] == "ms_join")
        assert join["secure"], join

        watch_frames = _frames(admin, "/api/admin/live/")
        admin.goto(f"{nginx.base}/admin#/live")
        admin.wait_for_selector("#live tr.clickable", timeout=60_000).click()
        admin.wait_for_selector("#spectator-hud:text-matches('^t ')", timeout=60_000)
        spectate = f"{nginx.ws_base}/api/admin/live/{public_id}/ws"
        _poll(admin, lambda: watch_frames.get(spectate, 0) > 5, f"no frames on the spectator socket: {watch_frames}")
        page.keyboard.up("ArrowDown")

        # the drive ends and is stored, on one of the nodes
        page.wait_for_selector('.answer[data-q="q1"][data-value="2"]', timeout=90_000)
        with db.session() as s:
            trial = s.scalars(select(Trial).where(Trial.participant_id == p.id, Trial.index == 0)).one()
            ticks = len(s.scalars(select(Tick.tick).where(Tick.trial_id == trial.id)).all())
            assert trial.outcome in ("completed", "collision", "timeout") and trial.node_id in ("tls-a", "tls-b")
            assert ticks > 5
        assert errors == []
    finally:
        admin_ctx.close()
        participant_ctx.close()
