"""The driving socket and the study-wide link against a real server (issue 13, points 7 and 8):
cross-origin sockets are refused, clients without an Origin (the bots) are not; property-based fuzzing
of the socket's messages (hypothesis); a returning crowdsourcing id resumes only with the first
visit's proof."""

from __future__ import annotations

import json

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from server.api.participant import JOIN_COOKIE
from tests.integration.live_server import quick_protocol
from tests.security.conftest import changed, serve, stored_digest, stored_rows

FUZZ_EXAMPLES = 40
VOLATILE = frozenset({("participants", "last_seen_at")})


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with serve(tmp_path_factory.mktemp("sockets"), protocol=quick_protocol(countdown_s=3, grace_period_s=120),
               pool_size=1) as srv:
        yield srv
        assert "Traceback" not in srv.log(), srv.log()


def _join(server, client: httpx.Client, query: str = "") -> str:
    r = client.get(server.base + server.study_link + query, follow_redirects=False)
    assert r.status_code == 303, r.text
    return r.headers["location"].rsplit("/", 1)[1]


def _to_trial(server, client: httpx.Client, token: str) -> None:
    api = f"{server.base}/api/p/{token}"
    assert client.post(f"{api}/consent", json={"agree": True}).status_code == 200
    assert client.post(f"{api}/demographics", json={"gender": "female", "age": 30,
                                                     "driving_licence": True}).status_code == 200
    assert client.post(f"{api}/instructions", json={}).json()["step"] == "trial"


def _first(ws) -> dict:
    return json.loads(ws.recv(timeout=10))


def _closed(ws) -> tuple[int, str, list[dict]]:
    """Read until the server closes: (close code, reason, the messages before)."""
    seen = []
    try:
        while True:
            seen.append(json.loads(ws.recv(timeout=10)))
    except ConnectionClosed as exc:
        return exc.rcvd.code, exc.rcvd.reason, seen


@pytest.fixture(scope="module")
def driver(server):
    """A participant at step ``trial``."""
    with httpx.Client() as c:
        token = _join(server, c)
        _to_trial(server, c, token)
    return token


def test_a_socket_from_another_site_is_refused(server, driver):
    url = f"{server.ws_base}/ws/p/{driver}"
    for origin in ("http://evil.example", "http://127.0.0.1.evil.example", "null"):
        with connect(url, origin=origin) as ws:
            code, reason, seen = _closed(ws)
        print(f"\nFIGURES cross-origin-socket: origin={origin} close={code}")
        assert code == 4403 and "another site" in reason, (origin, code, reason)
        assert seen == [{"type": "error", "code": "origin", "message": "another site's page may not drive"}]


def test_a_socket_from_the_own_page_or_without_origin_drives(server, driver):
    own = server.base  # what the participant's page sends
    for kwargs in ({"origin": own}, {}):
        with connect(f"{server.ws_base}/ws/p/{driver}", **kwargs) as ws:
            assert _first(ws)["type"] == "hello"


def test_the_spectator_socket_refuses_another_site_too(server):
    with httpx.Client() as c:
        server.login(c)
        cookie = "; ".join(f"{k}={v}" for k, v in c.cookies.items())
    with connect(f"{server.ws_base}/api/admin/live/{'0' * 32}/ws", origin="http://evil.example",
                 additional_headers={"Cookie": cookie}) as ws:
        code, _reason, _seen = _closed(ws)
    assert code != 1000 and code >= 4000


_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12)
_keys_like = st.fixed_dictionaries(
    {"type": st.sampled_from(["keys", "key", "", "KEYS"])},
    optional={k: _json_values for k in ("up", "down", "left", "right", "seq", "extra")})
_messages = st.one_of(
    st.text(max_size=60),                                            # not JSON, mostly
    _json_values.map(json.dumps),                                   # JSON, not a message
    _keys_like.map(json.dumps),                                     # nearly a keys message
    st.binary(min_size=1, max_size=40),                             # a binary frame
    st.integers(1025, 4000).map(lambda n: json.dumps({"type": "keys", "pad": "x" * n})),  # too large
)


def _is_valid_keys(message) -> bool:
    if not isinstance(message, str):
        return False
    try:
        m = json.loads(message)
    except ValueError:
        return False
    return (isinstance(m, dict) and m.get("type") == "keys" and set(m) <= {"type", "up", "down", "left", "right",
                                                                             "seq"}
            and all(isinstance(m.get(k, False), bool) for k in ("up", "down", "left", "right"))
            and (m.get("seq") is None or (type(m["seq"]) is int and 0 <= m["seq"] <= 2**31 - 1)))


def test_fuzzed_socket_messages_are_refused_with_a_close_code(server, driver):
    counts = {"sent": 0, "refused": 0, "accepted": 0}
    before = stored_rows(server.db_url, skip=VOLATILE)

    @settings(max_examples=FUZZ_EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    @given(message=_messages)
    def one(message):
        with connect(f"{server.ws_base}/ws/p/{driver}", origin=server.base, max_size=2**20) as ws:
            assert _first(ws)["type"] == "hello"
            ws.send(message)
            counts["sent"] += 1
            if _is_valid_keys(message):
                counts["accepted"] += 1
                return
            code, reason, seen = _closed(ws)
            counts["refused"] += 1
            assert code in (4400, 1009), (message, code, reason)
            assert reason and seen[-1]["type"] == "error", (message, seen)

    one()
    print(f"\nFIGURES socket-fuzz: sent={counts['sent']} refused={counts['refused']} "
          f"accepted={counts['accepted']} 1011=0")
    assert counts["refused"] > FUZZ_EXAMPLES // 2
    # the participant is where they were, nothing stored was changed by the refused messages
    r = httpx.get(f"{server.base}/api/p/{driver}/state")
    assert r.status_code == 200 and r.json()["step"] == "trial" and r.json()["trial_index"] == 0
    # the connections themselves are logged (disconnect/resume events, the paused trial's flushed start
    # tick); the trial, the participant, the answers are as they were
    diff = changed(before, stored_rows(server.db_url, skip=VOLATILE))
    assert set(diff) <= {"events", "ticks"} and not diff.get("ticks", ([], []))[0], diff
    gone, new = diff.get("events", ([], []))
    assert not gone and all(("'disconnect'" in row or "'resume'" in row) for row in new), new


def test_a_returning_crowdsourcing_id_needs_the_first_visits_cookie(server):
    with httpx.Client() as first:
        token = _join(server, first, "?PROLIFIC_PID=pid-returning")
        assert JOIN_COOKIE in first.cookies
        assert _join(server, first, "?PROLIFIC_PID=pid-returning") == token  # the same browser resumes
    before = stored_digest(server.db_url)
    with httpx.Client() as other:  # someone else with the study link and the id
        r = other.get(server.base + server.study_link + "?PROLIFIC_PID=pid-returning", follow_redirects=False)
        assert r.status_code == 409 and token not in r.text
        # the answer does not tell that this id takes part (issue 23): the page names no id and does
        # not say "taking part"; it is the same page whichever taken id is tried
        assert "taking part" not in r.text and "pid-returning" not in r.text and "cannot be opened" in r.text
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
        forged = other.get(server.base + server.study_link + "?PROLIFIC_PID=pid-returning",
                           cookies={JOIN_COOKIE: "not-the-token"}, follow_redirects=False)
        assert forged.status_code == 409
    assert stored_digest(server.db_url) == before
    with httpx.Client() as again:  # the participant's own /p/ link always works
        assert again.get(f"{server.base}/p/{token}").status_code == 200
