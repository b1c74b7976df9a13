"""Security tests: a real `merge-study serve` on loopback (kinematic world) with an admin account, and
helpers to log in and to read what is stored."""

from __future__ import annotations

import hashlib
import subprocess
from contextlib import contextmanager
from pathlib import Path

import httpx
from sqlalchemy import create_engine, inspect, text
from sqlalchemy.pool import NullPool

from server.auth import hash_password
from server.db import Database, queries
from study_protocol.schema import Protocol
from tests.browser.conftest import browser  # noqa: F401  (the headless Chromium fixture)
from tests.procs import ServeProcess

USERNAME, PASSWORD = "erin", "a long enough password"


class Server(ServeProcess):
    """The running server (tests/procs.py: addresses, `study_link`, `output`, `log()`), its admin's login."""

    @property
    def process(self) -> subprocess.Popen:
        return self.proc

    def login(self, client: httpx.Client) -> str:
        """Log ``client`` in as the admin; returns the CSRF token."""
        r = client.post(self.base + "/api/admin/login", json={"username": USERNAME, "password": PASSWORD})
        assert r.status_code == 200, r.text
        return r.json()["csrf_token"]


@contextmanager
def serve(tmp_path: Path, *args: str, protocol: Protocol | None = None, env: dict[str, str] | None = None,
          pool_size: int = 0, timeout_s: float = 60.0, db_url: str | None = None):
    """`merge-study serve` (kinematic world) on a free loopback port, with the admin USERNAME; ``protocol``:
    a study of it (open) is created first and is the study of the printed link. ``db_url``: an empty
    database to use (PostgreSQL: tests/db/conftest.py, ``pg_url``) instead of a SQLite file."""
    db_url = db_url or f"sqlite:///{tmp_path / 'study.sqlite'}"
    db = Database(db_url)
    db.upgrade()
    with db.session() as s:
        if protocol is not None:
            queries.create_study(s, protocol, seed=5, status="open")
        queries.create_admin(s, USERNAME, hash_password(PASSWORD))
    db.dispose()
    server = Server(tmp_path, db_url, pool_size=pool_size, world="kinematic", log_level="info", args=args,
                    env={"MERGE_STUDY_SECRET_KEY": "security-tests", **(env or {})}).launch()
    try:
        yield server.wait_ready(timeout_s)
    finally:
        server.stop()


def stored_rows(db_url: str, skip: frozenset[tuple[str, str]] = frozenset()) -> dict[str, list[str]]:
    """Every stored row (every table, ordered, as text), less the (table, column)s in ``skip``.

    One connection and one reading of the schema per database (`_tables`): the servers' schema does not
    change while a test runs, and reading it for every request made the fuzzing slow on PostgreSQL."""
    engine = _engine(db_url)
    out = {}
    with engine.connect() as conn:
        for table, columns in _tables(db_url).items():
            cols = [f'"{c}"' for c in columns if (table, c) not in skip]
            rows = conn.execute(text(f'SELECT {", ".join(cols)} FROM "{table}"')).all()
            out[table] = sorted(repr(tuple(r)) for r in rows)
    return out


_ENGINES: dict[str, object] = {}
_TABLES: dict[str, dict[str, list[str]]] = {}


def _engine(db_url: str):
    if db_url not in _ENGINES:
        _ENGINES[db_url] = create_engine(db_url, poolclass=NullPool)  # no connection kept between calls
    return _ENGINES[db_url]


def _tables(db_url: str) -> dict[str, list[str]]:
    if db_url not in _TABLES:
        with _engine(db_url).connect() as conn:
            found = inspect(conn)
            _TABLES[db_url] = {t: [c["name"] for c in found.get_columns(t)] for t in sorted(found.get_table_names())}
    return _TABLES[db_url]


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
