"""The admin login limit shared by every node on one PostgreSQL: `DbLoginLimiter`.

The same rule as `server.auth.LoginLimiter` (which one SQLite node keeps in memory; `key_wait_s`
decides for both): per (account, address) key (``acct:NAME|ADDR``) exponential backoff after
``max_failures`` failures, per address key (``ip:ADDR``) at most ``max_failures`` in a sliding
``window_s``; a place taken before the password is checked and given back when it was right. Here the places are rows of
``login_attempts``, so an attacker gains nothing by spreading tries over the nodes behind the proxy.
`reserve` runs in one transaction holding a transaction-level advisory lock per key (taken in sorted
order: two reserves never deadlock), so a concurrent burst on several nodes cannot slip past.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from datetime import timedelta

from sqlalchemy import delete, func, select, text

from server.auth import (
    LOGIN_BACKOFF_MAX_S,
    LOGIN_MAX_FAILURES,
    LOGIN_WINDOW_S,
    PAIR_PREFIX,
    key_memory_s,
    key_wait_s,
)
from server.db import Database
from server.db.models import LoginAttempt, utcnow


def _lock_key(key: str) -> int:
    """A signed 64-bit advisory-lock key for a limiter key."""
    return int.from_bytes(hashlib.sha256(b"login:" + key.encode()).digest()[:8], "big", signed=True)


class DbLoginLimiter:
    KEPT = 32  # failures read per key: more cannot lengthen the longest lock-out

    def __init__(self, database: Callable[[], Database], max_failures: int = LOGIN_MAX_FAILURES,
                 window_s: float = LOGIN_WINDOW_S, backoff_max_s: float = LOGIN_BACKOFF_MAX_S):
        self._db = database  # the app's database, read when a request comes (it opens in the lifespan)
        self.max_failures = max_failures
        self.window_s = window_s
        self.backoff_max_s = backoff_max_s

    def _wait_s(self, s, keys, now) -> float:
        wait = 0.0
        for key in keys:
            times = s.scalars(select(LoginAttempt.at).where(LoginAttempt.key == key)
                              .order_by(LoginAttempt.at.desc()).limit(self.KEPT)).all()
            if key.startswith(PAIR_PREFIX) and times and (now - times[0]).total_seconds() >= key_memory_s(key):
                continue  # the pair's last failure is old: all forgotten
            seconds = [(t - now).total_seconds() for t in times]  # on one clock: now = 0
            wait = max(wait, key_wait_s(key, seconds, 0.0, self.max_failures, self.window_s, self.backoff_max_s))
        return wait

    def _forget_old(self, s, keys, now) -> None:
        for key in keys:
            memory = key_memory_s(key, self.window_s)
            if key.startswith(PAIR_PREFIX):
                last = s.scalar(select(func.max(LoginAttempt.at)).where(LoginAttempt.key == key))
                if last is not None and now - last >= timedelta(seconds=memory):
                    s.execute(delete(LoginAttempt).where(LoginAttempt.key == key))
            else:
                s.execute(delete(LoginAttempt).where(LoginAttempt.key == key,
                                                     LoginAttempt.at < now - timedelta(seconds=memory)))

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
            self._forget_old(s, keys, now)
            wait = self._wait_s(s, keys, now)
            if wait > 0:
                return max(1, int(wait + 0.999)), ()
            rows = [LoginAttempt(key=key, at=now) for key in keys]
            s.add_all(rows)
            s.flush()
            stamp = tuple(row.id for row in rows)
            if s.scalar(select(func.count(LoginAttempt.id))) > 200_000:  # bound what a flood of names takes
                s.execute(delete(LoginAttempt).where(LoginAttempt.at < now - timedelta(seconds=self.window_s)))
                # a pair's failures beyond the newest KEPT cannot lengthen its lock-out
                ranked = select(LoginAttempt.id, func.row_number().over(
                    partition_by=LoginAttempt.key, order_by=LoginAttempt.at.desc()).label("n")).subquery()
                s.execute(delete(LoginAttempt).where(LoginAttempt.id.in_(
                    select(ranked.c.id).where(ranked.c.n > self.KEPT))))
            return 0, stamp

    def release(self, stamp: tuple[int, ...], pair_key: str, *other_keys: str) -> None:
        """The reserved attempt succeeded: forget the pair's attempts, give the others their place back."""
        with self._db().session() as s:
            s.execute(delete(LoginAttempt).where(LoginAttempt.key == pair_key))
            if stamp:
                s.execute(delete(LoginAttempt).where(LoginAttempt.id.in_(stamp)))
