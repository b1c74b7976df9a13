"""Security tests: a real `merge-study serve` on loopback (kinematic world) with an admin account, and
helpers to log in and to read what is stored."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from sqlalchemy import create_engine, inspect, text

from server.auth import hash_password
from server.db import Database, queries
from study_protocol.schema import Protocol
from tests.browser.conftest import browser  # noqa: F401  (the headless Chromium fixture)
from tests.integration.live_server import free_port

USERNAME, PASSWORD = "erin", "a long enough password"


@dataclass
class Server:
    base: str
    ws_base: str
    db_url: str
    study_link: str
    process: subprocess.Popen
    output: list[str] = field(default_factory=list)

    def log(self) -> str:
        return "".join(self.output)

    def login(self, client: httpx.Client) -> str:
        """Log ``client`` in as the admin; returns the CSRF token."""
        r = client.post(self.base + "/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
        assert r.status_code == 200, r.text
        return r.json()["csrf_token"]


@contextmanager
def serve(tmp_path: Path, *args: str, protocol: Protocol | None = None, env: dict[str, str] | None = None,
          pool_size: int = 0, timeout_s: float = 60.0):
    """`merge-study serve` (kinematic world) on a free loopback port, with the admin USERNAME; ``protocol``:
    a study of it (open) is created first and is the study of the printed link."""
    db_url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    db = Database(db_url)
    db.upgrade()
    with db.session() as s:
        if protocol is not None:
            queries.create_study(s, protocol, seed=5, status="open")
        queries.create_admin(s, USERNAME, hash_password(PASSWORD))
    db.dispose()
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "server", "serve", "--port", str(port), "--db", db_url, "--pool-size",
         str(pool_size), "--world", "kinematic", "--log-level", "info", *args],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "MERGE_STUDY_SECRET_KEY": "security-tests", **(env or {})})
    output: list[str] = []
    threading.Thread(target=lambda: [output.append(line) for line in proc.stdout], daemon=True).start()
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while True:
        if proc.poll() is not None:
            raise RuntimeError("server exited:\n" + "".join(output))
        found = re.search(r"Participant link: \S+(/join/\S+)", "".join(output))
        if found:
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError("server did not start:\n" + "".join(output))
        time.sleep(0.1)
    server = Server(base, f"ws://127.0.0.1:{port}", db_url, found.group(1), proc, output)
    try:
        yield server
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def stored_rows(db_url: str, skip: frozenset[tuple[str, str]] = frozenset()) -> dict[str, list[str]]:
    """Every stored row (every table, ordered, as text), less the (table, column)s in ``skip``."""
    engine = create_engine(db_url)
    try:
        out = {}
        with engine.connect() as conn:
            for table in sorted(inspect(conn).get_table_names()):
                cols = [f'"{c["name"]}"' for c in inspect(conn).get_columns(table)
                        if (table, c["name"]) not in skip]
                rows = conn.execute(text(f'SELECT {", ".join(cols)} FROM "{table}"')).all()
                out[table] = sorted(repr(tuple(r)) for r in rows)
        return out
    finally:
        engine.dispose()


def stored_digest(db_url: str, skip: frozenset[tuple[str, str]] = frozenset()) -> str:
    """A digest of `stored_rows`."""
    h = hashlib.sha256()
    for table, rows in stored_rows(db_url, skip).items():
        h.update(table.encode())
        for row in rows:
            h.update(row.encode())
    return h.hexdigest()


def changed(before: dict[str, list[str]], after: dict[str, list[str]]) -> dict[str, tuple[list[str], list[str]]]:
    """Per table: (rows gone, rows new) where they differ."""
    out = {}
    for table in sorted(set(before) | set(after)):
        b, a = set(before.get(table, [])), set(after.get(table, []))
        if a != b:
            out[table] = (sorted(b - a), sorted(a - b))
    return out
