"""The admin login limit shared by every node on one PostgreSQL: `DbLoginLimiter`.

The same rule as `server.auth.LoginLimiter` (which one SQLite node keeps in memory): at most
``max_failures`` attempts per key (``user:NAME``, ``ip:ADDR``) in a sliding ``window_s``, a place
taken before the password is checked and given back when it was right. Here the places are rows of
``login_attempts``, so an attacker gains nothing by spreading tries over the nodes behind the proxy.
`reserve` runs in one transaction holding a transaction-level advisory lock per key (taken in sorted
order: two reserves never deadlock), so a concurrent burst on several nodes cannot slip past.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy import delete, func, select, text

from server.auth import LOGIN_MAX_FAILURES, LOGIN_WINDOW_S
from server.db import Database
from server.db.models import LoginAttempt, utcnow


def _lock_key(key: str) -> int:
    """A signed 64-bit advisory-lock key for a limiter key."""
    return int.from_bytes(hashlib.sha256(b"login:" + key.encode()).digest()[:8], "big", signed=True)


class DbLoginLimiter:
    def __init__(self, database: Callable[[], Database], max_failures: int = LOGIN_MAX_FAILURES,
                 window_s: float = LOGIN_WINDOW_S):
        self._db = database  # the app's database, read when a request comes (it opens in the lifespan)
        self.max_failures = max_failures
        self.window_s = window_s

    def _wait_s(self, s, keys, now) -> float:
        wait = 0.0
        for key in keys:
            times = s.scalars(select(LoginAttempt.at).where(LoginAttempt.key == key)
                              .order_by(LoginAttempt.at.desc()).limit(self.max_failures)).all()
            if len(times) >= self.max_failures:
                wait = max(wait, self.window_s - (now - times[-1]).total_seconds())
        return wait

    def retry_after_s(self, *keys: str) -> int:
        now = utcnow()
        with self._db().session() as s:
            wait = self._wait_s(s, keys, now)
        return 0 if wait <= 0 else max(1, int(wait + 0.999))

    def reserve(self, *keys: str) -> tuple[int, tuple[int, ...]]:
        """``(0, ids of the attempts counted)`` when every key has room, else ``(seconds to wait, ())``."""
        with self._db().session() as s:
            for key in sorted(set(keys)):
                s.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _lock_key(key)})
            now = utcnow()
            s.execute(delete(LoginAttempt).where(LoginAttempt.key.in_(keys),
                                                 LoginAttempt.at < now - timedelta(seconds=self.window_s)))
            wait = self._wait_s(s, keys, now)
            if wait > 0:
                return max(1, int(wait + 0.999)), ()
            rows = [LoginAttempt(key=key, at=now) for key in keys]
            s.add_all(rows)
            s.flush()
            stamp = tuple(row.id for row in rows)
            if s.scalar(select(func.count(LoginAttempt.id))) > 200_000:  # bound what a flood of names takes
                s.execute(delete(LoginAttempt).where(LoginAttempt.at < now - timedelta(seconds=self.window_s)))
            return 0, stamp

    def release(self, stamp: tuple[int, ...], user_key: str, *other_keys: str) -> None:
        """The reserved attempt succeeded: forget the user's attempts, give the others their place back."""
        with self._db().session() as s:
            s.execute(delete(LoginAttempt).where(LoginAttempt.key == user_key))
            if stamp:
                s.execute(delete(LoginAttempt).where(LoginAttempt.id.in_(stamp)))
