"""Who may use the admin routes. Every route is found from the app itself, so a new route is checked
without being listed here: without a session, with forged, tampered, expired or stale cookies, and
(for state-changing methods) without the CSRF token."""

from __future__ import annotations

import re
import time

import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute
from fastapi.testclient import TestClient
from itsdangerous import TimestampSigner, URLSafeTimedSerializer
from sqlalchemy import func, select
from starlette.routing import WebSocketRoute
from starlette.websockets import WebSocketDisconnect

from server import auth
from server.api.admin import FIRST_RUN_HINT, PUBLIC_ROUTES, first_run_hint
from server.auth import COOKIE_NAME, SESSION_SALT, LoginLimiter, hash_password
from server.db import Database, queries
from server.db.engine import command_url
from server.db.models import Admin, Event, Participant, Study
from tests.admin.conftest import PASSWORD, SECRET, USERNAME
from tests.db.conftest import pg_admin_url, pg_url  # noqa: F401  (fixtures)

STATE_CHANGING = {"POST", "PUT", "PATCH", "DELETE"}


def _is_admin_path(path: str) -> bool:
    return path == "/admin" or path.startswith(("/admin/", "/api/admin"))


def admin_routes(app) -> list[tuple[str, str]]:
    """(method or "WS", path) of every admin route of the app, however FastAPI nests included routers."""
    found: list[tuple[str, str]] = []

    def add(route, path: str) -> None:
        if not _is_admin_path(path):
            return
        if isinstance(route, APIWebSocketRoute | WebSocketRoute):
            found.append(("WS", path))
        elif isinstance(route, APIRoute) or getattr(route, "methods", None):
            found.extend((m, path) for m in sorted(set(route.methods) - {"HEAD"}))
        else:
            raise AssertionError(f"an admin route of an unknown kind: {route!r}")

    for route in app.routes:
        if hasattr(route, "effective_route_contexts"):  # FastAPI >= 0.16x keeps included routers nested
            for ctx in route.effective_route_contexts():
                original = ctx.original_route
                add(original if not ctx.methods else ctx, ctx.path or original.path)
        else:
            add(route, getattr(route, "path", ""))
    return sorted(set(found))


def _url(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def _signed(payload: dict, *, key: str = SECRET, age_s: float = 0) -> str:
    class Past(TimestampSigner):
        def get_timestamp(self) -> int:
            return int(time.time() - age_s)

    return URLSafeTimedSerializer(key, salt=SESSION_SALT, signer=Past).dumps(payload)


def _real_payload(admin_app) -> dict:
    with admin_app.db.session() as s:
        admin = queries.admin_by_username(s, USERNAME)
        return {"a": admin.id, "p": auth.password_fingerprint(admin.password_hash), "c": "csrf-token-x"}


def _bad_cookies(admin_app) -> dict[str, str]:
    real = _real_payload(admin_app)
    good = _signed(real)
    body, stamp, sig = good.rsplit(".", 2)
    return {
        "garbage": "not-a-session",
        "other key": _signed(real, key="another-servers-key"),
        "tampered": _signed({**real, "a": real["a"] + 1})[: -len(sig)] + sig,
        "unsigned": body,
        "expired": _signed(real, age_s=auth.SESSION_MAX_AGE_S + 60),
        "stale password": _signed({**real, "p": "0" * 16}),
        "unknown admin": _signed({**real, "a": 999}),
        "not a dict": _signed(["a", 1]),
    }


def test_the_route_list_is_complete_and_every_route_is_in_the_openapi_schema(admin_app):
    routes = admin_routes(admin_app.app)
    assert ("GET", "/admin") in routes and ("POST", "/api/admin/studies") in routes
    assert ("WS", "/api/admin/live/{public_id}/ws") in routes
    assert len(routes) >= 20
    paths = admin_app.app.openapi()["paths"]
    for method, path in routes:
        if method != "WS":
            assert method.lower() in paths.get(path, {}), f"{method} {path} is not in the OpenAPI schema"
    assert PUBLIC_ROUTES <= set(routes)


@pytest.mark.parametrize("cookie", [None, "garbage", "other key", "tampered", "unsigned", "expired", "stale password",
                                    "unknown admin", "not a dict"])
def test_every_admin_route_refuses_without_a_valid_session(admin_app, cookie):
    client = TestClient(admin_app.app, follow_redirects=False)
    if cookie is not None:
        client.cookies.set(COOKIE_NAME, _bad_cookies(admin_app)[cookie])
    before = _counts(admin_app)
    checked = 0
    for method, path in admin_routes(admin_app.app):
        if (method, path) in PUBLIC_ROUTES:
            continue
        url = _url(path)
        if method == "WS":
            with client.websocket_connect(url) as ws:
                assert ws.receive_json()["code"] == "not_logged_in"
                with pytest.raises(WebSocketDisconnect) as closed:
                    ws.receive_json()
                assert closed.value.code == 4401
        else:
            r = client.request(method, url, json={} if method in STATE_CHANGING else None,
                               headers={"X-CSRF-Token": "csrf-token-x"})
            if path == "/admin" or path.startswith("/admin/"):
                assert r.status_code == 303, (method, path, r.status_code)
                assert r.headers["location"].startswith("/admin/login?next=")
            else:
                assert r.status_code == 401, (method, path, r.status_code, r.text)
                assert r.json()["detail"]["code"] == "not_logged_in"
                if cookie is not None:  # a bad cookie is cleared
                    assert f'{COOKIE_NAME}=""' in r.headers.get("set-cookie", "")
        checked += 1
    assert checked >= 19
    assert _counts(admin_app) == before


def _counts(admin_app) -> tuple:
    with admin_app.db.session() as s:
        return tuple(s.scalar(select(func.count()).select_from(t)) for t in (Study, Participant, Event, Admin))


def test_state_changing_requests_without_the_csrf_token_are_refused(logged_in):
    admin_app, good = logged_in
    client = admin_app.client
    before = _counts(admin_app)
    changing = [(m, p) for m, p in admin_routes(admin_app.app) if m in STATE_CHANGING and (m, p) not in PUBLIC_ROUTES]
    assert ("POST", "/api/admin/studies") in changing and ("POST", "/api/admin/logout") in changing
    sid = admin_app.default_study_id()
    for method, path in changing:
        url = _url(path).replace("/studies/1", f"/studies/{sid}")
        for headers in ({}, {"X-CSRF-Token": ""}, {"X-CSRF-Token": good["X-CSRF-Token"][:-1] + "x"}):
            r = client.request(method, url, json={"shipped": "paper", "status": "closed", "count": 3}, headers=headers)
            assert r.status_code == 403, (method, path, headers, r.text)
            assert r.json()["detail"]["code"] == "csrf"
    assert _counts(admin_app) == before
    with admin_app.db.session() as s:
        assert queries.study_by_id(s, sid).status == "open"
    # the same requests with the token work
    assert client.post(f"/api/admin/studies/{sid}/status", json={"status": "paused"}, headers=good).status_code == 200
    assert client.get("/api/admin/session").json()["csrf_token"] == good["X-CSRF-Token"]


def test_login_sets_a_signed_httponly_samesite_cookie(admin_app):
    r = admin_app.client.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
    assert r.status_code == 200 and r.json()["username"] == USERNAME
    cookie = r.headers["set-cookie"]
    assert cookie.startswith(f"{COOKIE_NAME}=")
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie and f"Max-Age={auth.SESSION_MAX_AGE_S}" in cookie
    assert "Secure" not in cookie  # plain http (a test server); https below
    assert admin_app.client.get("/api/admin/session").status_code == 200
    https = TestClient(admin_app.app, base_url="https://testserver")
    r = https.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
    assert r.status_code == 200 and "Secure" in r.headers["set-cookie"]


def test_wrong_password_and_unknown_user_look_the_same_and_both_verify_a_hash(admin_app, monkeypatch):
    calls = []
    real = auth._hasher

    class Spy:
        def verify(self, password_hash, password):
            calls.append(password_hash)
            return real.verify(password_hash, password)

    monkeypatch.setattr(auth, "_hasher", Spy())
    r1 = admin_app.client.post("/api/admin/login", json={"username": USERNAME, "password": "wrong"})
    r2 = admin_app.client.post("/api/admin/login", json={"username": "nobody", "password": "wrong"})
    assert r1.status_code == r2.status_code == 401
    assert r1.json() == r2.json() == {"detail": {"code": "bad_credentials", "message": "wrong username or password"}}
    assert len(calls) == 2 and calls[1] == auth._DUMMY_HASH  # the unknown user costs one argon2 check too
    assert COOKIE_NAME not in admin_app.client.cookies
    assert admin_app.client.get("/api/admin/session").status_code == 401


def test_failed_logins_are_limited_per_account_and_address_and_per_address(admin_app):
    a = TestClient(admin_app.app, client=("10.0.0.1", 1000))
    b = TestClient(admin_app.app, client=("10.0.0.2", 1000))
    for _ in range(auth.LOGIN_MAX_FAILURES):
        assert a.post("/api/admin/login", json={"username": USERNAME, "password": "guess"}).status_code == 401
    r = a.post("/api/admin/login", json={"username": USERNAME.upper(), "password": PASSWORD})
    assert r.status_code == 429 and r.json()["detail"]["code"] == "too_many_attempts"
    assert 1 <= int(r.headers["Retry-After"]) <= auth.LOGIN_WINDOW_S
    # a stranger's failures do not lock the experimenter out at their own address (issue 23)
    assert b.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD}).status_code == 200
    assert a.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD}).status_code == 429
    # an address that failed too often is locked for every username
    c = TestClient(admin_app.app, client=("10.0.0.3", 1000))
    for i in range(auth.LOGIN_MAX_FAILURES):
        assert c.post("/api/admin/login", json={"username": f"user{i}", "password": "x"}).status_code == 401
    assert c.post("/api/admin/login", json={"username": "someone-else", "password": "x"}).status_code == 429
    assert c.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD}).status_code == 429
    assert b.post("/api/admin/login", json={"username": "someone-else", "password": "x"}).status_code == 401


def test_the_address_count_forgets_failures_after_its_window():
    now = [1000.0]
    limiter = LoginLimiter(max_failures=3, window_s=60, clock=lambda: now[0])
    for _ in range(3):
        assert limiter.retry_after_s("ip:1") == 0
        wait, _stamp = limiter.reserve("ip:1")
        assert wait == 0
        now[0] += 10
    # now t = 1030: failures at 1000, 1010, 1020; the first leaves the window at t = 1060
    assert limiter.retry_after_s("ip:1") == 30 and limiter.retry_after_s("ip:2") == 0
    assert limiter.reserve("ip:1") == (30, 0.0)  # refused: nothing counted
    now[0] += 29
    assert limiter.retry_after_s("ip:1") == 1
    now[0] += 1
    assert limiter.retry_after_s("ip:1") == 0


def test_an_account_at_one_address_backs_off_exponentially_and_a_correct_password_forgives():
    now = [0.0]
    limiter = LoginLimiter(max_failures=3, window_s=60, clock=lambda: now[0], backoff_max_s=600)
    pair, ip = auth.login_keys(" Alice ", "10.0.0.9")
    assert pair == auth.login_keys("alice", "10.0.0.9")[0] != auth.login_keys("alice", "10.0.0.8")[0]
    waits = []
    for _ in range(8):
        wait = limiter.retry_after_s(pair)
        now[0] += wait  # wait out the lock, then fail again
        assert limiter.reserve(pair)[0] == 0
        waits.append(limiter.retry_after_s(pair))
    # free for the first failures, then 60 s after the third, doubling each time, at most 600 s
    assert waits == [0, 0, 60, 120, 240, 480, 600, 600], waits
    # the pair's failures are forgotten long after the last one ...
    now[0] += auth.LOGIN_MEMORY_S
    assert limiter.retry_after_s(pair) == 0
    assert [limiter.reserve(pair)[0] for _ in range(3)] == [0, 0, 0] and limiter.retry_after_s(pair) == 60
    # ... or at once by a correct password, which gives the address its place back too
    now[0] += 60
    wait, stamp = limiter.reserve(pair, ip)
    assert wait == 0
    limiter.release(stamp, pair, ip)
    assert limiter.retry_after_s(pair, ip) == 0


@pytest.mark.postgres
def test_the_shared_limiter_backs_off_per_account_and_address(request):
    """The database limiter of several nodes (server/api/admin/limits.py) follows the same rule."""
    from server.api.admin.limits import DbLoginLimiter

    database = Database(request.getfixturevalue("pg_url"))
    database.upgrade()
    try:
        a, b = DbLoginLimiter(lambda: database), DbLoginLimiter(lambda: database)
        pair_a, ip_a = auth.login_keys(USERNAME, "10.0.0.1")
        for i in range(auth.LOGIN_MAX_FAILURES):
            wait, stamp = (a if i % 2 else b).reserve(pair_a, ip_a)
            assert wait == 0 and len(stamp) == 2
        wait, stamp = b.reserve(pair_a, ip_a)
        assert auth.LOGIN_WINDOW_S - 5 <= wait <= auth.LOGIN_WINDOW_S and stamp == ()
        # the same account from another address is not locked out; its success leaves A's count alone
        pair_b, ip_b = auth.login_keys(USERNAME, "10.0.0.2")
        wait, stamp = a.reserve(pair_b, ip_b)
        assert wait == 0
        a.release(stamp, pair_b, ip_b)
        assert b.retry_after_s(pair_a) > 0 and b.retry_after_s(pair_b, ip_b) == 0
        # one more failure after the lock: twice as long (the rows are moved back in time)
        from sqlalchemy import text

        with database.session() as s:
            s.execute(text("UPDATE login_attempts SET at = at - make_interval(secs => :s)"),
                      {"s": auth.LOGIN_WINDOW_S + 1})
        assert a.retry_after_s(pair_a, ip_a) == 0
        assert a.reserve(pair_a)[0] == 0
        assert 2 * auth.LOGIN_WINDOW_S - 5 <= a.retry_after_s(pair_a) <= 2 * auth.LOGIN_WINDOW_S
    finally:
        database.dispose()


@pytest.mark.parametrize("headers", [{"Origin": "https://evil.example"}, {"Origin": "null"},
                                     {"Sec-Fetch-Site": "cross-site"}])
def test_a_login_from_another_site_is_refused(admin_app, headers):
    r = admin_app.client.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD}, headers=headers)
    assert r.status_code == 403 and r.json()["detail"]["code"] == "origin"
    assert COOKIE_NAME not in admin_app.client.cookies


def test_a_login_from_the_own_origin_works_and_a_form_post_is_not_json(admin_app):
    r = admin_app.client.post("/api/admin/login", json={"username": USERNAME, "password": PASSWORD},
                              headers={"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"})
    assert r.status_code == 200
    # what a cross-site HTML form can send (no CORS preflight) is not accepted as a login body
    r = TestClient(admin_app.app).post("/api/admin/login", content=f"username={USERNAME}&password={PASSWORD}",
                                        headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert r.status_code == 422


def test_logout_deletes_the_cookie_and_a_password_change_ends_every_session(admin_app):
    csrf = admin_app.login()
    other = TestClient(admin_app.app)
    admin_app.login(other)
    r = admin_app.client.post("/api/admin/logout", headers={"X-CSRF-Token": csrf})
    assert r.status_code == 200 and f'{COOKIE_NAME}=""' in r.headers["set-cookie"]
    assert admin_app.client.get("/api/admin/session").status_code == 401
    assert other.get("/api/admin/session").status_code == 200
    with admin_app.db.session() as s:
        queries.admin_by_username(s, USERNAME).password_hash = hash_password("a new long password")
    assert other.get("/api/admin/session").status_code == 401


def test_pages_redirect_to_the_login_and_carry_the_csrf_token_once_logged_in(admin_app):
    client = admin_app.client
    r = client.get("/admin", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/admin/login?next=%2Fadmin"
    login = client.get("/admin/login")
    assert login.status_code == 200 and 'id="login-form"' in login.text
    assert "frame-ancestors 'none'" in login.headers["content-security-policy"]
    csrf = admin_app.login()
    page = client.get("/admin")
    assert page.status_code == 200 and f'<meta name="csrf-token" content="{csrf}">' in page.text
    assert f'<meta name="admin-user" content="{USERNAME}">' in page.text
    assert page.headers["cache-control"] == "no-store" and page.headers["x-frame-options"] == "DENY"
    r = client.get("/admin/login", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/admin"


def test_the_spectator_socket_refuses_other_origins_and_unknown_sessions(logged_in):
    admin_app, _ = logged_in
    with admin_app.client.websocket_connect("/api/admin/live/" + "0" * 32 + "/ws",
                                            headers={"Origin": "https://evil.example"}) as ws:
        assert ws.receive_json()["code"] == "origin"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4403
    with admin_app.client.websocket_connect("/api/admin/live/" + "0" * 32 + "/ws") as ws:
        assert ws.receive_json()["code"] == "not_live"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 4404


def test_first_run_says_how_to_create_an_admin(admin_app):
    import io

    out = io.StringIO()
    assert first_run_hint(admin_app.db, out) is False  # the fixture made one
    with admin_app.db.session() as s:
        s.delete(queries.admin_by_username(s, USERNAME))
    assert first_run_hint(admin_app.db, out) is True
    assert out.getvalue().strip() == FIRST_RUN_HINT.format(db=command_url(admin_app.db.url))
    assert f"merge-study admin create NAME --db {command_url(admin_app.db.url)}" in out.getvalue()
