"""What the nodes get from nginx: deploy/nginx/merge-study.conf (rendered as docs/deploy.md says, plain
HTTP and TLS with a certificate the test makes) in front of a header-echo backend (tests/scaleout/echo.py,
real uvicorn). On every location, pages, the participant and admin API, the driving socket and the
spectator socket, the backend must see the Host the client asked for, the client's address in
X-Forwarded-For and the client's scheme in X-Forwarded-Proto (nginx drops the server-level
proxy_set_header lines in any location that sets one of its own).

The client connects from 127.0.0.2 (nginx itself reaches the backend from 127.0.0.1), so the
client's address and the proxy's differ.
"""

from __future__ import annotations

import json
import ssl
import subprocess
import sys
import time

import httpx
import pytest
from websockets.sync.client import connect

from tests.procs import free_port
from tests.scaleout.cluster import REPO, Nginx, make_certificate

pytestmark = [pytest.mark.integration]

CLIENT = "127.0.0.2"  # the client's own loopback address (Linux routes all of 127/8 to lo)
PAGES = ["/", "/join/StudyLinkToken123", "/p/ParticipantToken456", "/p/ParticipantToken456/withdraw", "/admin",
         "/admin/login", "/web/participant/app.js"]
API = [("GET", "/api/p/ParticipantToken456"), ("POST", "/api/p/ParticipantToken456/consent"),
       ("POST", "/api/admin/login"), ("GET", "/api/admin/studies/3/links"), ("GET", "/api/admin/live"),
       ("GET", "/healthz")]
SOCKETS = ["/ws/p/ParticipantToken456", "/api/admin/live/Pub789/ws"]


@pytest.fixture(scope="module")
def echo_port(tmp_path_factory):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "tests.scaleout.echo:app", "--host", "127.0.0.1",
                             "--port", str(port), "--no-proxy-headers", "--log-level", "warning"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 30
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                httpx.get(f"http://127.0.0.1:{port}/", timeout=2)
                break
            except httpx.HTTPError:
                assert time.monotonic() < deadline, "the echo backend did not start"
                time.sleep(0.1)
        yield port
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="module", params=["http", "https"])
def proxy(request, echo_port, tmp_path_factory):
    """(nginx, ssl context trusting its certificate or None, scheme)."""
    folder = tmp_path_factory.mktemp(f"proxy-{request.param}")
    tls = make_certificate(folder / "tls") if request.param == "https" else None
    nginx = Nginx(folder / "nginx", [echo_port], tls=tls)
    nginx.start()
    try:
        yield nginx, (ssl.create_default_context(cafile=str(tls[0])) if tls else None), request.param
    finally:
        nginx.stop()


def _client(context) -> httpx.Client:
    return httpx.Client(transport=httpx.HTTPTransport(local_address=CLIENT, verify=context or True), timeout=30)


def _assert_forwarded(seen: dict, *, host: str, scheme: str, client_chain: str = CLIENT, socket: bool = False):
    h = seen["headers"]
    assert h.get("host") == [host], seen
    assert h.get("x-forwarded-for") == [client_chain], seen
    assert h.get("x-forwarded-proto") == [scheme], seen
    assert seen["peer"] != CLIENT, seen  # it came through nginx: the address is the proxy's, not the client's
    if socket:
        assert h.get("upgrade") == ["websocket"] and [v.lower() for v in h.get("connection", [])] == ["upgrade"], seen
    else:
        assert "upgrade" not in h, seen


@pytest.mark.parametrize("path", PAGES + [p for _, p in API])
def test_every_page_and_api_path_gets_host_client_address_and_scheme(proxy, path):
    nginx, context, scheme = proxy
    method = dict((p, m) for m, p in API).get(path, "GET")
    with _client(context) as client:
        for host in (f"127.0.0.1:{nginx.port}", "study.example.test", f"study.example.test:{nginx.port}"):
            r = client.request(method, nginx.base + path, headers={"Host": host},
                               **({"json": {"agree": True}} if method == "POST" else {}))
            assert r.status_code == 200, r.text
            seen = r.json()
            assert seen["type"] == "http" and seen["path"] == path
            _assert_forwarded(seen, host=host, scheme=scheme)
        # a client's own X-Forwarded-For is kept in front, the address nginx saw appended last (the
        # nodes believe only the entries their proxy added: uvicorn's --forwarded-allow-ips)
        r = client.request(method, nginx.base + path, headers={"X-Forwarded-For": "203.0.113.9"})
        _assert_forwarded(r.json(), host=f"127.0.0.1:{nginx.port}", scheme=scheme,
                          client_chain=f"203.0.113.9, {CLIENT}")


@pytest.mark.parametrize("path", SOCKETS)
def test_both_sockets_get_host_client_address_and_scheme(proxy, path):
    nginx, context, scheme = proxy
    for extra, chain in (({}, CLIENT), ({"X-Forwarded-For": "203.0.113.9"}, f"203.0.113.9, {CLIENT}")):
        with connect(nginx.ws_base + path, ssl=context, source_address=(CLIENT, 0), additional_headers=extra,
                     origin=f"{scheme}://127.0.0.1:{nginx.port}", open_timeout=30) as ws:
            seen = json.loads(ws.recv(timeout=30))
        assert seen["type"] == "websocket" and seen["path"] == path
        _assert_forwarded(seen, host=f"127.0.0.1:{nginx.port}", scheme=scheme, client_chain=chain, socket=True)
        assert seen["headers"].get("origin") == [f"{scheme}://127.0.0.1:{nginx.port}"]
