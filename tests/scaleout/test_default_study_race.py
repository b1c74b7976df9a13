"""Nodes starting together on a database without a study create the paper's study once
(`ensure_default_study`, server/api/app.py): exactly one study, and every node prints its link.

- Two real `merge-study serve` nodes launched at once on a new, empty PostgreSQL database (the
  deployment of docs/deploy.md, where the first start migrates and creates the study).
- The race forced, on PostgreSQL: the test holds a SHARE lock on `studies` (reads pass, inserts wait)
  while both nodes start, and lets go only once both are waiting on a lock; a node that had only
  checked for a study and then inserted one would have both nodes insert.
- The race forced on one SQLite file with two processes: the test holds the file's write lock and
  lets go once both processes are about to write (their next statement, printed by a SQLAlchemy
  event, is not a read): a check before the write lock would let both insert.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
import uuid

import psycopg
import pytest
from sqlalchemy import select

from server.db import Database
from server.db.models import Study
from tests.db.conftest import _libpq
from tests.procs import ServeProcess

SECRET_KEY = "default-study-race-" + "r" * 40
_MIGRATION_LOCK = 0x6D657267  # server/db/database.py: nodes wait on it in turn while migrating


def _nodes(folder, db_url: str, n: int = 2) -> list[ServeProcess]:
    out = []
    for i in range(n):
        cwd = folder / f"node-{i}"
        cwd.mkdir()
        out.append(ServeProcess(cwd, db_url, pool_size=1, world="kinematic",
                                env={"MERGE_STUDY_SECRET_KEY": SECRET_KEY, "MERGE_STUDY_NODE_ID": f"race-{i}"}))
    return out


def _studies(db_url: str) -> list[Study]:
    db = Database(db_url)
    try:
        with db.session() as s:
            return list(s.scalars(select(Study).order_by(Study.id)))
    finally:
        db.dispose()


def _assert_one_study_printed_by_all(nodes: list[ServeProcess], db_url: str) -> None:
    studies = _studies(db_url)
    assert len(studies) == 1, [(s.id, s.name) for s in studies]
    links = [n.study_link for n in nodes]
    assert links == [f"/join/{studies[0].study_link_token}"] * len(nodes), links


@pytest.mark.integration
@pytest.mark.postgres
def test_two_nodes_started_at_once_on_an_empty_database_create_one_study(pg_url, tmp_path):
    nodes = _nodes(tmp_path, pg_url)
    try:
        for node in nodes:  # together: both migrate (in turn) and look for the study
            node.launch()
        for node in nodes:
            node.wait_ready(120)
        _assert_one_study_printed_by_all(nodes, pg_url)
    finally:
        for node in nodes:
            node.stop()


def _waiting_backends(conn, dbname: str) -> int:
    """Backends of database `dbname` waiting for a lock, other than the migration lock."""
    return conn.execute(
        "SELECT count(DISTINCT l.pid) FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid "
        "WHERE NOT l.granted AND a.datname = %s "
        "AND NOT (l.locktype = 'advisory' AND l.classid = 0 AND l.objid = %s)",
        (dbname, _MIGRATION_LOCK)).fetchone()[0]


@pytest.mark.integration
@pytest.mark.postgres
def test_the_check_then_insert_race_forced_on_postgresql_still_makes_one_study(pg_admin_url, tmp_path):
    name = f"ms_race_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    url = pg_admin_url.set(drivername="postgresql+psycopg", database=name)
    db_url = url.render_as_string(hide_password=False)
    nodes = _nodes(tmp_path, db_url)
    try:
        db = Database(db_url)
        db.upgrade()  # the tables exist, no study yet
        db.dispose()
        with psycopg.connect(**_libpq(url)) as holder, psycopg.connect(**_libpq(url), autocommit=True) as watch:
            holder.execute("LOCK TABLE studies IN SHARE MODE")  # reads pass, an INSERT waits
            for node in nodes:
                node.launch()
            deadline = time.monotonic() + 120
            while _waiting_backends(watch, name) < 2:
                assert time.monotonic() < deadline, "the nodes never waited: " + " | ".join(n.log() for n in nodes)
                for node in nodes:
                    assert node.proc.poll() is None, node.log()
                time.sleep(0.05)
            holder.rollback()  # both nodes are past any check that does not wait: let them go
        for node in nodes:
            node.wait_ready(120)
        _assert_one_study_printed_by_all(nodes, db_url)
    finally:
        for node in nodes:
            node.stop()
        with psycopg.connect(**_libpq(pg_admin_url), autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


# One process of the SQLite race: prints every statement before it runs it, then the open studies.
_SQLITE_PROCESS = textwrap.dedent("""
    import sys
    from sqlalchemy import event
    from server.api.app import ensure_default_study
    from server.db import Database

    db = Database(sys.argv[1])

    @event.listens_for(db.engine, "before_cursor_execute")
    def said(conn, cursor, statement, parameters, context, executemany):
        print("SQL", " ".join(statement.split()), flush=True)

    studies = ensure_default_study(db)
    print("STUDIES", " ".join(s.study_link_token for s in studies), flush=True)
""")


class _Lines:
    def __init__(self, proc: subprocess.Popen):
        self.proc, self.lines = proc, []
        threading.Thread(target=lambda: [self.lines.append(line.rstrip("\n")) for line in proc.stdout],
                         daemon=True).start()

    def about_to_write(self) -> bool:
        sql = [line[4:] for line in self.lines if line.startswith("SQL ")]
        return bool(sql) and not sql[-1].upper().startswith(("SELECT", "PRAGMA"))


@pytest.mark.integration
def test_the_check_then_insert_race_forced_on_one_sqlite_file_still_makes_one_study(tmp_path):
    import sqlite3

    path = tmp_path / "study.sqlite"
    db_url = f"sqlite:///{path}"
    db = Database(db_url)
    db.upgrade()
    db.dispose()
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")  # the write lock: reads pass (WAL), every writer waits
    procs = [subprocess.Popen([sys.executable, "-c", _SQLITE_PROCESS, db_url], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outs = [_Lines(p) for p in procs]
    try:
        deadline = time.monotonic() + 60
        while not all(o.about_to_write() for o in outs):
            assert time.monotonic() < deadline, "\n".join("\n".join(o.lines) for o in outs)
            for o in outs:
                assert o.proc.poll() is None, "\n".join(o.lines)
            time.sleep(0.05)
        holder.rollback()  # both are past their reads: let them write, one after the other
        for p in procs:
            assert p.wait(60) == 0, "\n".join("\n".join(o.lines) for o in outs)
    finally:
        holder.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
    studies = _studies(db_url)
    assert len(studies) == 1, [(s.id, s.name) for s in studies]
    printed = [[line for line in o.lines if line.startswith("STUDIES ")] for o in outs]
    assert printed == [[f"STUDIES {studies[0].study_link_token}"]] * 2, printed
