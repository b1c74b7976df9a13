"""A real `merge-study serve` subprocess for the tests that start one (`ServeProcess`), and the
session worker processes of such a server, read from /proc (Linux).

Workers are forked by the server's fork server (multiprocessing's `forkserver`, the default start
method: server/runtime/pool.py), so they are the fork server's children, not the server's; with
`MERGE_STUDY_WORKER_START=spawn` they are the server's own children running `spawn_main`.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_pids(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:  # the process is gone
        return out
    for task in tasks:
        try:
            out.extend(int(c) for c in (task / "children").read_text().split())
        except OSError:
            continue
    return out


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return b""


def session_workers(server_pid: int) -> tuple[list[int], list[int]]:
    """(worker pids, fork server pids) of the server process `server_pid`; not the resource tracker."""
    workers: list[int] = []
    fork_servers: list[int] = []
    for pid in child_pids(server_pid):
        cmd = cmdline(pid)
        if b"spawn_main" in cmd:
            workers.append(pid)
        elif b"forkserver" in cmd:
            fork_servers.append(pid)
            workers.extend(child_pids(pid))
    return workers, fork_servers


_LINK = re.compile(r"Participant link: \S+(/join/\S+)")
MONITOR_TOKEN = "tests-monitor-token"  # every test server's MERGE_STUDY_MONITOR_TOKEN (`ServeProcess.ops`)


class ServeProcess:
    """`python -m server serve` on a loopback port, its output collected line by line.

    `launch` starts it (again, after a kill: on a new port with `new_port`), `wait_ready` waits until
    it answers /healthz (and has printed the participant link, or /api/ops/status names `node_id`); `kill`,
    `terminate` and `stop` end it. Every session worker and fork server seen (`workers`) is
    remembered, so `stop` leaves nothing of the server running and `alive_children` can tell which
    outlived it.
    """

    def __init__(self, cwd: Path, db_url: str, *, pool_size: int = 1, world: str = "sumo",
                 log_level: str = "warning", args: tuple[str, ...] = (), env: dict[str, str] | None = None):
        self.cwd, self.db_url, self.pool_size, self.world = cwd, db_url, pool_size, world
        self.log_level, self.args = log_level, tuple(args)
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", "MERGE_STUDY_MONITOR_TOKEN": MONITOR_TOKEN, **(env or {})}
        self.proc: subprocess.Popen | None = None
        self.output: list[str] = []
        self.children: set[int] = set()
        self.study_link: str | None = None
        self._use_port(free_port())

    def _use_port(self, port: int) -> None:
        self.port = port
        self.base, self.ws_base = f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}"

    def log(self) -> str:
        return "".join(self.output)

    def ops(self, path: str = "status", method: str = "GET") -> dict:
        """``/api/ops/{path}`` with the monitoring token (docs/protocol.md, "Operations")."""
        r = httpx.request(method, f"{self.base}/api/ops/{path}", headers={"X-Monitor-Token": MONITOR_TOKEN},
                          timeout=10)
        r.raise_for_status()
        return r.json()

    def launch(self, new_port: bool = False) -> ServeProcess:
        if new_port:
            self._use_port(free_port())
        self.output = []
        self.study_link = None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "server", "serve", "--port", str(self.port), "--db", self.db_url,
             "--pool-size", str(self.pool_size), "--world", self.world, "--log-level", self.log_level, *self.args],
            cwd=self.cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=self.env)
        out, proc = self.output, self.proc
        threading.Thread(target=lambda: [out.append(line) for line in proc.stdout], daemon=True).start()
        return self

    def wait_ready(self, timeout_s: float = 60.0, node_id: str | None = None) -> ServeProcess:
        """Until /healthz answers 200 and the participant link is printed (with `node_id`: until
        /api/ops/status names that node instead); a server that exits or takes longer is an error with
        its output."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError("server exited:\n" + self.log())
            found = _LINK.search(self.log())
            if found or node_id is not None:
                try:
                    r = httpx.get(self.base + ("/healthz" if node_id is None else "/api/ops/status"), timeout=2,
                                  headers={"X-Monitor-Token": MONITOR_TOKEN})
                    if r.status_code == 200 and (node_id is None or r.json().get("node_id") == node_id):
                        self.study_link = found and found.group(1)
                        return self
                except (httpx.HTTPError, ValueError):
                    pass
            time.sleep(0.1)
        self.proc.kill()
        raise RuntimeError("server did not start:\n" + self.log())

    def workers(self) -> list[int]:
        """Pids of the server's session worker processes; the fork server is remembered with them
        (`alive_children`): it must not outlive the server either."""
        pids, fork_servers = session_workers(self.proc.pid)
        self.children.update(pids, fork_servers)
        return pids

    def kill(self, workers_too: bool = False) -> None:
        """SIGKILL the server (`workers_too`: and its session workers at once, a machine that dies)."""
        pids = self.workers()
        self.proc.kill()
        if workers_too:
            _kill(pids)
        self.proc.wait(10)

    def terminate(self, timeout_s: float = 30.0) -> int:
        self.workers()
        self.proc.terminate()
        return self.proc.wait(timeout_s)

    def stop(self, wait_s: float = 15.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.workers()
            self.proc.terminate()
            try:
                self.proc.wait(wait_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        _kill(self.children)  # orphans of a killed server: they should be gone already

    def alive_children(self) -> list[int]:
        alive = []
        for pid in self.children:
            try:
                state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
            except OSError:
                continue
            if state != "Z":
                alive.append(pid)
        return alive


def _kill(pids) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
