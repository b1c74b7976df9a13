"""Engines for the study database: SQLite (the embedded default) or PostgreSQL (psycopg 3).

SQLite is set up on every new connection for durability and for several processes at once:
``journal_mode=WAL`` (readers never block the writer), ``synchronous=FULL`` (a commit is on disk
when it returns, WAL included), ``foreign_keys=ON`` and a ``busy_timeout`` so a writer waits for
another one instead of failing.

The pysqlite driver's own transaction handling is kept on purpose: it opens the transaction at the
first write, so a session's reads before that take no snapshot, and its first write waits out
``busy_timeout`` instead of failing at once with SQLITE_BUSY (which a read-then-write transaction
gets when another process committed in between). The price is that SAVEPOINTs are unreliable, so
the queries here never use them: conflicts are resolved with ``INSERT ... ON CONFLICT DO NOTHING``.
"""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import ArgumentError

BUSY_TIMEOUT_MS = 30_000  # how long a SQLite writer waits for another one [ms]


class DatabaseURLError(ValueError):
    """A database URL that cannot be used; the message says why."""


def _parse(url: str | URL) -> URL:
    try:
        return make_url(url)
    except ArgumentError:
        raise DatabaseURLError(f"not a database URL: {str(url)!r}") from None


def normalise_url(url: str | URL) -> str:
    """The URL as a string, with ``postgres://`` and ``postgresql://`` mapped to psycopg 3.

    Refuses URLs that are not SQLite or PostgreSQL (the two backends the migrations are tested on).
    """
    text = url.render_as_string(hide_password=False) if isinstance(url, URL) else str(url)
    if text.startswith("postgres://"):  # Heroku-style spelling
        text = "postgresql://" + text.removeprefix("postgres://")
    parsed = _parse(text)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    backend = parsed.get_backend_name()
    if backend not in ("sqlite", "postgresql"):
        raise DatabaseURLError(f"unsupported database {backend!r} in {parsed.render_as_string(hide_password=True)!r};"
                               " use sqlite:///PATH or postgresql+psycopg://USER:PASS@HOST/DB")
    return parsed.render_as_string(hide_password=False)


def sqlite_path(url: str | URL) -> Path | None:
    """The file of a SQLite URL, or None (in-memory database, or not SQLite)."""
    parsed = _parse(url)
    if parsed.get_backend_name() != "sqlite" or parsed.database in (None, "", ":memory:"):
        return None
    if parsed.query.get("mode") == "memory":
        return None
    return Path(parsed.database)


def command_url(url: str | URL) -> str:
    """The URL as a printed command should pass it (`--db URL`): a SQLite file by its absolute path,
    so the command works from any folder; the password hidden (`***`)."""
    parsed = _parse(url)
    path = sqlite_path(parsed)
    if path is not None and not path.is_absolute():
        parsed = parsed.set(database=str(path.resolve()))
    return parsed.render_as_string(hide_password=True)


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")  # first, so the others wait too
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA synchronous = FULL")
        cursor.execute("PRAGMA foreign_keys = ON")
    finally:
        cursor.close()


def make_engine(url: str | URL, *, pool_size: int = 5, echo: bool = False) -> Engine:
    """An engine for ``url``; SQLite connections get the pragmas above, every time one is opened.

    A SQLite file's folder is created if missing. ``pool_size`` applies to PostgreSQL.
    """
    text = normalise_url(url)
    parsed = make_url(text)
    if parsed.get_backend_name() == "sqlite":
        path = sqlite_path(parsed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            parsed, echo=echo,
            # pysqlite's own lock wait [s], matched to busy_timeout; the pool keeps a connection
            # to one thread at a time, so sharing across threads is safe
            connect_args={"timeout": BUSY_TIMEOUT_MS / 1000, "check_same_thread": False},
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(parsed, echo=echo, pool_size=pool_size, max_overflow=pool_size, pool_pre_ping=True)
