"""Property-based fuzzing of every HTTP route in the app's OpenAPI schema (schemathesis), against a real
server on loopback, as a logged-in experimenter (issue 13): valid and invalid requests of every
operation, each sent as generated and again with its path pointing at a real participant, study and
trial. No answer is a 5xx, the server logs no traceback, and a refused request (4xx) changes nothing
stored. On SQLite and on PostgreSQL (issue 23: a NUL byte was a 500 there). The figures of the run are
printed (docs/reliability.md, "Bad input and security")."""

from __future__ import annotations

import time
from collections import Counter

import httpx
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from server.api.guards import text_problem
from server.db import Database
from tests.admin.conftest import drive
from tests.db.conftest import BACKENDS, pg_admin_url, pg_url  # noqa: F401  (fixtures)
from tests.security.conftest import changed, serve, stored_rows

EXAMPLES = 8  # per operation and generation mode (each sent up to four times)
HUGE = 2**63  # past every database integer column: such values must be refused by the schema (422)
# what changes without a request: a participant's last visit, and on PostgreSQL the node's heartbeat
VOLATILE = frozenset({("participants", "last_seen_at"), ("nodes", "heartbeat_at")})


def _huge(value):
    """``value`` with every integer in it replaced by HUGE (None when it holds no integer)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return HUGE
    if isinstance(value, dict):
        out = {k: _huge(v) for k, v in value.items()}
        return None if all(v is None for v in out.values()) else {k: (value[k] if out[k] is None else out[k])
                                                                 for k in value}
    if isinstance(value, list):
        out = [_huge(v) for v in value]
        return None if all(v is None for v in out) else [v if o is None else o for v, o in zip(value, out, strict=True)]
    return None


@pytest.fixture(params=BACKENDS)
def server(request, tmp_path):
    db_url = None if request.param == "sqlite" else request.getfixturevalue("pg_url")
    with serve(tmp_path, db_url=db_url) as srv:
        srv.backend = request.param
        yield srv


def _session(srv) -> tuple[requests.Session, str]:
    s = requests.Session()
    r = s.post(srv.base + "/api/admin/login", json={"username": "erin", "password": "a long enough password"})
    assert r.status_code == 200, r.text
    csrf = r.json()["csrf_token"]
    s.headers["X-CSRF-Token"] = csrf
    return s, csrf


@pytest.mark.timeout(900)  # about 1000 requests, every stored row read before and after each
def test_every_route_survives_fuzzing(server):
    session, _csrf = _session(server)
    with httpx.Client(base_url=server.base) as c:  # a participant past the practice drive, and its trial
        r = c.get(server.study_link, follow_redirects=False)
        token = r.headers["location"].rsplit("/", 1)[1]
        assert c.post(f"/api/p/{token}/consent", json={"agree": True}).status_code == 200
        assert c.post(f"/api/p/{token}/demographics", json={"gender": "female", "age": 30,
                                                              "driving_licence": True}).status_code == 200
        assert c.post(f"/api/p/{token}/instructions", json={}).status_code == 200
        schema_doc = session.get(server.base + "/openapi.json").json()
    db = Database(server.db_url)
    try:
        trial_id = drive(db, token)  # the practice trial: stored, not analysed (the report stays quick)
    finally:
        db.dispose()
    real = {"token": token, "study_id": 1, "trial_id": trial_id}
    schema = schemathesis.openapi.from_dict(schema_doc)
    # logout would end the fuzzing session: it is sent without the session (test_http_guards covers it)
    volatile = VOLATILE
    figures: Counter = Counter()
    failures: list[str] = []
    t0 = time.monotonic()

    def send(case, path_parameters=None):
        if path_parameters:
            case.path_parameters = {**case.path_parameters, **path_parameters}
        before = stored_rows(server.db_url, volatile)
        logout = case.path == "/api/admin/logout"
        response = case.call(base_url=server.base, session=requests.Session() if logout else session, timeout=60)
        figures["sent"] += 1
        status = response.status_code
        if status >= 500:
            figures["5xx"] += 1
            failures.append(f"{case.method} {case.formatted_path} {case.query} {case.body!r:.200} -> {status}")
        elif status >= 400:
            figures["refused"] += 1
            diff = changed(before, stored_rows(server.db_url, volatile))
            if case.path == "/api/admin/login" and status == 401:
                diff.pop("login_attempts", None)  # a failed login is counted (on PostgreSQL, in this table)
            if diff:
                failures.append(f"refused {case.method} {case.formatted_path} ({status}) changed {diff}")
        else:
            figures["accepted"] += 1

    def fuzz_operation(op, mode) -> None:
        names = {p.name for p in op.path_parameters}

        @settings(max_examples=EXAMPLES, deadline=None, database=None, phases=[Phase.generate],
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy(generation_mode=mode))
        def fuzz(case):
            send(case)
            if names:
                send(case, {name: real[name] for name in names if name in real})
            # and the same with every integer (path, query, body) past 64 bits
            huge = {part: _huge(getattr(case, part)) for part in ("path_parameters", "query", "body")}
            if any(v is not None for v in huge.values()):
                for part, value in huge.items():
                    if value is not None:
                        setattr(case, part, value)
                send(case)

        try:
            fuzz()
        except Unsatisfiable:
            pass  # an operation without parameters has no invalid request to generate

    operations = [result.ok() for result in schema.get_all_operations()]
    for op in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            fuzz_operation(op, mode)
    elapsed = time.monotonic() - t0
    log = server.log()
    print(f"\nFIGURES http-fuzz ({server.backend}): operations={len(operations)} sent={figures['sent']} "
          f"refused={figures['refused']} accepted={figures['accepted']} 5xx={figures['5xx']} "
          f"tracebacks={log.count('Traceback')} seconds={elapsed:.0f}")
    assert not failures, "\n".join(failures[:20])
    assert "Traceback" not in log, log[-5000:]
    assert len(operations) >= 25 and figures["refused"] > figures["sent"] // 3


def test_the_links_outside_the_schema_survive_fuzzing(server):
    """The HTML routes the schema leaves out: ``/p/{token}``, ``/join/{study}`` with any query."""
    from urllib.parse import quote

    from hypothesis import strategies as st

    volatile = VOLATILE
    figures: Counter = Counter()
    # any text, control characters too (a NUL was stored on SQLite and a 500 on PostgreSQL: issue 23)
    texts = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=40) | st.sampled_from(
        ["a\x00b", "\x00", "id\x1b[31m", "x\x85y", "tab\there", "line\nbreak", "\x7f"])

    @settings(max_examples=60, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(token=texts, params=st.dictionaries(st.sampled_from(["PROLIFIC_PID", "label", "simulated", "x"]),
                                                texts, max_size=3),
           real_link=st.booleans(), page=st.sampled_from(["join", "p"]))
    def one(token, params, real_link, page):
        with httpx.Client(base_url=server.base) as c:
            path = (server.study_link if real_link else f"/join/{quote(token, safe='')}") if page == "join" \
                else f"/p/{quote(token, safe='')}"
            before = stored_rows(server.db_url, volatile)
            r = c.get(path, params=params, follow_redirects=False)
            figures["sent"] += 1
            assert r.status_code in (200, 303, 404, 409, 422), (path, params, r.status_code)
            sent = list(params.values()) + ([] if page == "join" and real_link else [token])
            if any(text_problem(t) for t in sent):  # a control character anywhere: refused, said so
                assert r.status_code == 422, (path, params, r.status_code)
                figures["control"] += 1
            if r.status_code >= 400:
                figures["refused"] += 1
                assert not changed(before, stored_rows(server.db_url, volatile)), (path, params)
            assert "content-security-policy" in r.headers

    one()
    print(f"\nFIGURES link-fuzz ({server.backend}): sent={figures['sent']} refused={figures['refused']} "
          f"control={figures['control']} 5xx=0")
    assert "Traceback" not in server.log()
