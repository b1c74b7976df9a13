"""Several real `merge-study serve` nodes on one real PostgreSQL behind a real nginx, on loopback.

`Cluster` renders deploy/nginx/merge-study.conf (the configuration docs/deploy.md gives) with its
ports into a minimal nginx.conf of its own (pid, logs and temp files in the test's folder), starts
the nodes with the proxy's address in ``--forwarded-allow-ips`` and short heartbeats, and can SIGKILL
a node with its session workers (a machine that dies) or start it again.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx

from tests.procs import ServeProcess, free_port

REPO = Path(__file__).resolve().parents[2]
SITE_CONF = REPO / "deploy" / "nginx" / "merge-study.conf"
SECRET_KEY = "scaleout-tests-" + "s" * 40
HEARTBEAT_S, EXPIRY_S = 1.0, 4.0


def nginx_binary() -> str:
    found = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if found is None:
        raise RuntimeError("nginx is not installed (scripts/test installs Debian's nginx)")
    return found


def make_certificate(folder: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and localhost, valid for a day: (certificate, key)."""
    folder.mkdir(parents=True, exist_ok=True)
    cert, key = folder / "cert.pem", folder / "key.pem"
    made = subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                           "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
                           "-keyout", str(key), "-out", str(cert)], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    return cert, key


def render_site(listen: str, node_ports: list[int], tls: tuple[Path, Path] | None = None) -> str:
    """deploy/nginx/merge-study.conf with its placeholders replaced (each alone on its line), as
    docs/deploy.md says: with ``tls`` (certificate, key) nginx listens with TLS on ``listen``."""
    text = SITE_CONF.read_text(encoding="utf-8")
    listen = f"{listen} ssl" if tls else listen
    text, n_listen = re.subn(r"^(\s*listen )@LISTEN@;$", rf"\g<1>{listen};", text, flags=re.M)
    n_tls = len(re.findall(r"^\s*# @TLS@$", text, flags=re.M))  # a comment unless replaced
    if tls:
        certificate = f"ssl_certificate {tls[0]}; ssl_certificate_key {tls[1]};"
        text = re.sub(r"^(\s*)# @TLS@$", lambda m: m.group(1) + certificate, text, flags=re.M)

    def nodes(match: re.Match) -> str:
        indent = match.group(1)
        return "\n".join(f"{indent}server 127.0.0.1:{port} max_fails=1 fail_timeout=10s;" for port in node_ports)

    text, n_nodes = re.subn(r"^(\s*)@NODES@$", nodes, text, flags=re.M)
    assert n_listen == 1 and n_tls == 1 and n_nodes == 2, "deploy/nginx/merge-study.conf lost a placeholder"
    left = re.findall(r"@[A-Z_]+@", re.sub(r"#.*", "", text))
    assert not left, f"deploy/nginx/merge-study.conf has placeholders this renderer does not know: {left}"
    return text


class Nginx:
    """nginx running the rendered deploy/nginx/merge-study.conf on a free loopback port; with ``tls``
    (certificate, key) it speaks https/wss there."""

    def __init__(self, folder: Path, node_ports: list[int], tls: tuple[Path, Path] | None = None):
        self.folder = folder
        self.port = free_port()
        http, ws = ("https", "wss") if tls else ("http", "ws")
        self.base, self.ws_base = f"{http}://127.0.0.1:{self.port}", f"{ws}://127.0.0.1:{self.port}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "merge-study.conf").write_text(render_site(f"127.0.0.1:{self.port}", node_ports, tls))
        user = "user root;\n" if os.geteuid() == 0 else ""  # its workers write temp files in the test's folder
        (folder / "nginx.conf").write_text(f"""\
{user}worker_processes 1;
daemon off;
pid {folder}/nginx.pid;
error_log {folder}/error.log warn;
events {{ worker_connections 512; }}
http {{
    access_log off;
    client_body_temp_path {folder}/body;
    proxy_temp_path {folder}/proxy;
    fastcgi_temp_path {folder}/fastcgi;
    uwsgi_temp_path {folder}/uwsgi;
    scgi_temp_path {folder}/scgi;
    include {folder}/merge-study.conf;
}}
""")
        self.proc: subprocess.Popen | None = None

    def start(self) -> Nginx:
        conf = str(self.folder / "nginx.conf")
        check = subprocess.run([nginx_binary(), "-t", "-p", str(self.folder), "-c", conf],
                               capture_output=True, text=True)
        assert check.returncode == 0, check.stderr
        self.proc = subprocess.Popen([nginx_binary(), "-p", str(self.folder), "-c", conf],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                httpx.get(self.base + "/healthz", timeout=2, verify=False)  # the test's own certificate
                return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("nginx did not start: " + (self.folder / "error.log").read_text())

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # fast shutdown: the test is over, nothing to drain
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


class Node(ServeProcess):
    """One `merge-study serve` node of the cluster: its port stays the same when it starts again (the
    proxy's configuration names it)."""

    def __init__(self, folder: Path, db_url: str, node_id: str, *, pool_size: int = 2, world: str = "sumo"):
        folder.mkdir(parents=True, exist_ok=True)
        super().__init__(folder, db_url, pool_size=pool_size, world=world,
                         args=("--forwarded-allow-ips", "127.0.0.1"),
                         env={"MERGE_STUDY_SECRET_KEY": SECRET_KEY, "MERGE_STUDY_NODE_ID": node_id,
                              "MERGE_STUDY_HEARTBEAT_S": str(HEARTBEAT_S), "MERGE_STUDY_NODE_EXPIRY_S": str(EXPIRY_S)})
        self.node_id = node_id

    def start(self, timeout_s: float = 90.0) -> Node:
        return self.launch().wait_ready(timeout_s)

    def wait_ready(self, timeout_s: float = 90.0) -> Node:
        try:
            super().wait_ready(timeout_s, node_id=self.node_id)
        except RuntimeError as e:
            raise RuntimeError(f"node {self.node_id}: {e}") from None
        self.workers()  # its fork server known from the start: `kill_machine` leaves nothing running
        return self

    def kill_machine(self) -> None:
        """SIGKILL the node and its session workers at once: nothing of it stores anything any more."""
        self.kill(workers_too=True)

    def stop(self) -> None:
        super().stop(wait_s=20)


class Cluster:
    def __init__(self, folder: Path, db_url: str, node_ids: tuple[str, ...] = ("node-a", "node-b"),
                 pool_size: int = 2):
        self.db_url = db_url
        self.nodes = {nid: Node(folder / nid, db_url, nid, pool_size=pool_size) for nid in node_ids}
        self.nginx = Nginx(folder / "nginx", [n.port for n in self.nodes.values()])

    def start(self) -> Cluster:
        for node in self.nodes.values():  # together (the database is migrated already)
            node.launch()
        for node in self.nodes.values():
            node.wait_ready()
        self.nginx.start()
        return self

    def stop(self) -> None:
        self.nginx.stop()
        for node in self.nodes.values():  # all at once, then wait for each
            if node.proc is not None and node.proc.poll() is None:
                node.workers()
                node.proc.terminate()
        for node in self.nodes.values():
            node.stop()
