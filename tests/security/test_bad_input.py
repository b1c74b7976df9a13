"""Bad input at the boundary on both databases (issue 23): control characters in any text, loose JSON
types, other charsets and byte-order marks are refused (422 / 415 / 400 with the field named), and
nothing stored changes; the same answers on SQLite and PostgreSQL (where a NUL used to be a 500,
``psycopg.DataError``, and on SQLite was stored)."""

from __future__ import annotations

import json
from urllib.parse import quote

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from server.api.app import create_app
from server.auth import hash_password
from server.db import queries
from server.settings import Settings
from tests.admin.conftest import drive, reach_trial
from tests.db.conftest import BACKENDS, pg_admin_url, pg_url  # noqa: F401  (fixtures)
from tests.security.conftest import changed, stored_rows

USERNAME, PASSWORD = "erin", "a long enough password"
VOLATILE = frozenset({("participants", "last_seen_at"), ("nodes", "heartbeat_at")})  # PostgreSQL: the heartbeat
# NUL, other C0, DEL, C1 (NEL), a lone surrogate: each refused wherever a text comes in
BAD = ["\x00", "\x01", "\x1b", "\x7f", "\x85", "\x9f"]


class App:
    def __init__(self, app, client: TestClient, db_url: str, link: str):
        self.app, self.client, self.db_url, self.link = app, client, db_url, link
        self.csrf = ""

    def login(self) -> dict[str, str]:
        r = self.client.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
        assert r.status_code == 200, r.text
        return {"X-CSRF-Token": r.json()["csrf_token"]}

    def join(self, query: str = "") -> str:
        r = self.client.get(self.link + query, follow_redirects=False)
        assert r.status_code == 303, r.text
        return r.headers["location"].rsplit("/", 1)[1]

    def rows(self):
        return stored_rows(self.db_url, VOLATILE)


@pytest.fixture(params=BACKENDS)
def app(request, tmp_path):
    if request.param == "sqlite":
        db_url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    else:
        db_url = request.getfixturevalue("pg_url")
    lines: list[str] = []
    fastapi_app = create_app(Settings(db_url=db_url, pool_size=0, secret_key="bad-input-tests",
                                      monitor_token="monitor-token-of-the-tests"),
                             world="kinematic", announce=lines.append)
    with TestClient(fastapi_app, client=("10.1.0.1", 5000)) as client:
        with fastapi_app.state.db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
        link = lines[0].split("Participant link: ")[1].replace("http://127.0.0.1:8000", "")
        yield App(fastapi_app, client, db_url, link)


def _problem(r) -> str:
    return r.json()["detail"]["message"]


def test_control_characters_in_any_text_are_refused_and_nothing_is_stored(app):
    c = app.client
    csrf = app.login()
    token = app.join("?PROLIFIC_PID=pid-1&label=first")
    study = 1
    for ch in BAD:
        q = quote(f"a{ch}b")
        before = app.rows()
        # public routes: the query, the path, JSON bodies
        for path in (f"{app.link}?label={q}", f"{app.link}?PROLIFIC_PID={q}", f"/p/{q}", f"/join/{q}",
                     f"/api/p/{q}/state", f"{app.link}?PROLIFIC_PID=pid-2&x{q}=1"):
            r = c.get(path, follow_redirects=False)
            assert r.status_code == 422, (repr(ch), path, r.status_code, r.text[:200])
        r = c.post(f"/api/p/{q}/withdraw", json={"confirm": True})
        assert r.status_code == 422 and "path" in _problem(r), r.text
        r = c.post(f"/api/p/{token}/demographics", json={"gender": f"a{ch}", "age": 30, "driving_licence": True})
        assert r.status_code == 422 and "gender" in _problem(r), r.text
        r = c.post("/api/admin/login", json={"username": ch, "password": PASSWORD})
        assert r.status_code == 422 and "username" in _problem(r), r.text
        # admin routes: a link label, a study name, the trial and CSV filters, a deletion's reason
        r = c.post(f"/api/admin/studies/{study}/links", json={"label": f"a{ch}b"}, headers=csrf)
        assert r.status_code == 422 and "label" in _problem(r), r.text
        r = c.post("/api/admin/studies", json={"shipped": "paper", "name": f"a{ch}b"}, headers=csrf)
        assert r.status_code == 422 and "name" in _problem(r), r.text
        r = c.post("/api/admin/studies", json={"shipped": "paper", "texts": {f"a{ch}.md": "x"}}, headers=csrf)
        assert r.status_code == 422, r.text
        for path in (f"/api/admin/studies/{study}/trials?participant={q}", f"/api/admin/studies/{study}/links.csv"
                     f"?batch={q}"):
            r = c.get(path)
            assert r.status_code == 422 and "query." in _problem(r), (path, r.text)
        with app.app.state.db.session() as s:
            public_id = queries.participant_by_token(s, token).public_id
        r = c.post(f"/api/admin/participants/{public_id}/delete", json={"reason": f"a{ch}b"}, headers=csrf)
        assert r.status_code == 422 and "reason" in _problem(r), r.text
        assert not changed(before, app.rows()), repr(ch)
    # a lone surrogate (a JSON escape) is not Unicode: no database can store it
    r = c.post(f"/api/admin/studies/{study}/links", content=b'{"label": "a\\ud800b"}',
               headers={**csrf, "Content-Type": "application/json"})
    assert r.status_code == 422 and "surrogate" in _problem(r), r.text
    # single-line texts refuse tab and newline too; a free-text reason keeps its lines
    for ch in "\t\n\r":
        r = c.post(f"/api/admin/studies/{study}/links", json={"label": f"a{ch}b"}, headers=csrf)
        assert r.status_code == 422 and "single-line" in _problem(r), r.text
        assert c.get(f"{app.link}?label={quote(f'a{ch}b')}", follow_redirects=False).status_code == 422
    r = c.post(f"/api/admin/participants/{public_id}/delete", json={"reason": "line one\n\tline two"},
               headers=csrf)
    assert r.status_code == 200 and r.json()["reason"] == "line one\n\tline two", r.text
    # text that is fine is taken: other scripts, emoji, U+2028
    r = c.post(f"/api/admin/studies/{study}/links", json={"label": "Zoë \u2028北京 🚗"}, headers=csrf)
    assert r.status_code == 201 and r.json()["links"][0]["label"] == "Zoë \u2028北京 🚗"


def test_a_client_address_with_a_control_character_is_refused(app):
    """The address a configured proxy forwards is stored by the login limit (on PostgreSQL)."""
    before = app.rows()
    for address in ("10.0.0.1\x85", "10.0.0.1\x00"):
        forwarded = TestClient(app.app, client=(address, 5000))
        r = forwarded.post("/api/admin/login", json={"username": USERNAME, "password": "wrong password"})
        assert r.status_code == 422 and "client address" in _problem(r), r.text
    assert not changed(before, app.rows())


def test_a_socket_path_with_a_control_character_is_closed_with_a_reason(app):
    with app.client.websocket_connect("/ws/p/a%00b") as ws:
        assert ws.receive_json()["code"] == "invalid"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4400 and "control character" in closed.value.reason


def test_loose_json_types_are_refused_not_acted_on(app):
    c = app.client
    csrf = app.login()
    token = app.join()
    before = app.rows()
    for path, body in [("consent", {"agree": 0}), ("consent", {"agree": "yes"}), ("consent", {"agree": None})]:
        r = c.post(f"/api/p/{token}/{path}", json=body)
        assert r.status_code == 422 and "agree" in _problem(r), r.text
    assert c.get(f"/api/p/{token}/state").json()["step"] == "consent"  # not declined
    assert c.post(f"/api/p/{token}/consent", json={"agree": True}).status_code == 200
    before = app.rows()
    for body in [{"gender": "female", "age": 30, "driving_licence": 0},
                 {"gender": "female", "age": "30", "driving_licence": True},
                 {"gender": "female", "age": 30.0, "driving_licence": True},
                 {"gender": 1, "age": 30, "driving_licence": True}]:
        r = c.post(f"/api/p/{token}/demographics", json=body)
        assert r.status_code == 422, (body, r.text)
    assert not changed(before, app.rows())
    assert c.get(f"/api/p/{token}/state").json()["step"] == "demographics"  # not screened out
    for body in [{"confirm": 1}, {"confirm": "true"}, {"confirm": False}]:
        assert c.post(f"/api/p/{token}/withdraw", json=body).status_code == 422, body
    for body in [{"count": True}, {"count": "3"}, {"count": 2.0}, {"label": 5}]:
        r = c.post("/api/admin/studies/1/links", json=body, headers=csrf)
        assert r.status_code == 422, (body, r.text)
    r = c.post("/api/admin/studies/1/status", json={"status": "paused", "x": 1}, headers=csrf)
    assert r.status_code == 422
    for query in ("include_simulated=1", "include_simulated=yes", "include_simulated=True"):
        r = c.get(f"/api/admin/studies/1/dashboard?{query}")
        assert r.status_code == 422 and "true or false" in _problem(r), (query, r.text)
    assert c.get("/api/admin/studies/1/dashboard?include_simulated=true").status_code == 200
    assert c.get("/api/admin/studies/1/trials?answered=0").status_code == 422
    assert not changed(before, app.rows())
    # NaN and Infinity are not JSON
    reach = app.join()
    reach_trial(c, reach)
    drive(app.app.state.db, reach)
    r = c.post(f"/api/p/{reach}/answers", content=b'{"trial_index": 0, "q1": 1, "q2": 1, "response_time_s": NaN}',
               headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "NaN" in _problem(r), r.text


def test_a_json_body_is_utf8_without_a_byte_order_mark(app):
    c = app.client
    token = app.join()
    body = json.dumps({"agree": True}).encode()
    before = app.rows()
    for content_type in ("application/json; charset=utf-16", "application/json; charset=latin-1",
                         "application/json; charset=ascii"):
        r = c.post(f"/api/p/{token}/consent", content=body, headers={"Content-Type": content_type})
        assert r.status_code == 415 and "charset" in _problem(r), (content_type, r.text)
    for raw in (b"\xef\xbb\xbf" + body, "\ufeff".encode("utf-16-le") + json.dumps({"agree": True}).encode("utf-16-le"),
                json.dumps({"agree": True}).encode("utf-16-be")):
        r = c.post(f"/api/p/{token}/consent", content=raw, headers={"Content-Type": "application/json"})
        assert r.status_code in (400, 422), (raw, r.text)
        assert r.status_code != 400 or "body" in _problem(r)
    r = c.post(f"/api/p/{token}/demographics", content='{"gender": "Zoë", "age": 3}'.encode("latin-1"),
               headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and "UTF-8" in _problem(r), r.text
    assert not changed(before, app.rows())
    assert c.get(f"/api/p/{token}/state").json()["step"] == "consent"
    r = c.post(f"/api/p/{token}/consent", content=body, headers={"Content-Type": "application/json; charset=UTF-8"})
    assert r.status_code == 200 and r.json()["step"] == "demographics"


def test_healthz_is_bare_and_the_node_figures_need_an_experimenter_or_the_monitor_token(app):
    c = app.client
    r = c.get("/healthz")
    assert r.status_code == 200 and r.json() == {"ok": True}
    anonymous = TestClient(app.app)
    for method, path in (("GET", "/api/ops/status"), ("GET", "/api/ops/timing"), ("GET", "/api/ops/timing?reset=true"),
                         ("POST", "/api/ops/timing/reset")):
        r = anonymous.request(method, path)
        assert r.status_code == 401 and r.json()["detail"]["code"] == "not_logged_in", (path, r.text)
        r = anonymous.request(method, path, headers={"X-Monitor-Token": "monitor-token-of-the-test"})
        assert r.status_code == 401, path
    monitor = {"X-Monitor-Token": "monitor-token-of-the-tests"}
    r = anonymous.get("/api/ops/status", headers=monitor)
    assert r.status_code == 200 and r.json()["node_id"] == app.app.state.node_id and "idle_workers" in r.json()
    assert anonymous.get("/api/ops/timing", headers=monitor).status_code == 200
    assert anonymous.post("/api/ops/timing/reset", headers=monitor).status_code == 200
    csrf = app.login()
    assert c.get("/api/ops/status").status_code == 200 and c.get("/api/ops/timing").status_code == 200
    r = c.post("/api/ops/timing/reset")
    assert r.status_code == 403 and r.json()["detail"]["code"] == "csrf"
    assert c.post("/api/ops/timing/reset", headers=csrf).status_code == 200
    # a GET never resets: the old ?reset=true is an unknown parameter, ignored
    timing = app.app.state.sessions.timing
    calls = []
    real = timing.reset
    timing.reset = lambda: calls.append(1) or real()
    try:
        assert c.get("/api/ops/timing?reset=true").status_code == 200 and calls == []
    finally:
        timing.reset = real


def test_the_monitor_token_is_off_unless_set(tmp_path):
    app = create_app(Settings(db_url=f"sqlite:///{tmp_path / 's.sqlite'}", pool_size=0, secret_key="k"),
                     world="kinematic", announce=lambda line: None)
    with TestClient(app) as c:
        assert c.get("/api/ops/status", headers={"X-Monitor-Token": ""}).status_code == 401
        assert c.get("/healthz").json() == {"ok": True}


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_issues_nul_requests_against_a_real_server(backend, request, tmp_path):
    """The requests of issue 23 through uvicorn (its own percent-decoding of the path and query), on
    each database: 422 each (PostgreSQL answered 500, psycopg.DataError; SQLite stored the NUL)."""
    import httpx

    from tests.security.conftest import PASSWORD as SERVE_PASSWORD
    from tests.security.conftest import USERNAME as SERVE_USERNAME
    from tests.security.conftest import serve

    db_url = None if backend == "sqlite" else request.getfixturevalue("pg_url")
    with serve(tmp_path, db_url=db_url) as srv, httpx.Client(base_url=srv.base, timeout=30) as c:
        r = c.post("/api/admin/login", json={"username": SERVE_USERNAME, "password": SERVE_PASSWORD})
        csrf = {"X-CSRF-Token": r.json()["csrf_token"]}
        token = c.get(srv.study_link, follow_redirects=False).headers["location"].rsplit("/", 1)[1]
        before = stored_rows(srv.db_url, VOLATILE)
        for path in (f"{srv.study_link}?label=a%00b", f"{srv.study_link}?PROLIFIC_PID=a%00b", "/p/a%00b",
                     "/join/a%00b", "/api/p/a%00b/state", "/api/admin/studies/1/trials?participant=a%00b",
                     "/api/admin/studies/1/links.csv?batch=a%00b"):
            r = c.get(path, follow_redirects=False)
            assert r.status_code == 422, (path, r.status_code, r.text[:300])
        for path, body in ((f"/api/p/{token}/withdraw", b'{"confirm": true, "x\\u0000": 1}'),
                           ("/api/p/a%00b/withdraw", b'{"confirm": true}'),
                           ("/api/admin/login", b'{"username": "\\u0000", "password": "x"}'),
                           ("/api/admin/studies/1/links", b'{"label": "a\\u0000b"}'),
                           ("/api/admin/studies", b'{"shipped": "paper", "name": "a\\u0000b"}')):
            r = c.post(path, content=body, headers={**csrf, "Content-Type": "application/json"})
            assert r.status_code == 422, (path, r.status_code, r.text[:300])
            assert r.json()["detail"]["code"] == "invalid"
        assert not changed(before, stored_rows(srv.db_url, VOLATILE))
        assert c.get(f"/api/p/{token}/state").json()["step"] == "consent"
        assert "Traceback" not in srv.log() and "DataError" not in srv.log()
