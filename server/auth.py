"""Experimenter accounts: password hashes, signed session cookies, CSRF tokens, login rate limits.

- Passwords are hashed with argon2id (argon2-cffi's `PasswordHasher` defaults). A login for a user
  that does not exist is checked against a dummy hash, so both cases take the same time.
- A session is the cookie ``ms_admin``: an itsdangerous `URLSafeTimedSerializer` signature (key:
  ``Settings.resolved_secret_key()``) over ``{"a": admin id, "p": password fingerprint, "c": csrf, "s": session id}``.
  It expires after `SESSION_MAX_AGE_S`; a changed password (new fingerprint) ends every session.
- The CSRF token is random per session, carried inside the signed cookie; state-changing requests
  repeat it in the ``X-CSRF-Token`` header, compared with `hmac.compare_digest`.
- `LoginLimiter` counts failed logins per (account, client address) with exponential backoff, and per
  client address in a sliding window (issue 23: failures from elsewhere never lock the experimenter
  out at their own address). `login_keys` names the two keys. After `LOGIN_MAX_FAILURES` failures of
  one account from one address that pair waits `LOGIN_WINDOW_S` after its last failure, and twice as
  long after each further failure, at most `LOGIN_BACKOFF_MAX_S`; its failures are forgotten
  together `LOGIN_MEMORY_S` after the last one, or at a correct password. One address may fail
  `LOGIN_MAX_FAILURES` times in any `LOGIN_WINDOW_S`, whatever the account names. A login takes its
  place in the counts (`reserve`) before the password is checked, in one locked step, so a burst of
  concurrent attempts cannot all pass the check while the slow hash runs; a correct password gives
  the place back (`release`).
- Logout is server-side: the cookie also names a row of ``admin_sessions`` (``"s"``, random); a
  session is valid only while its row exists, and logout deletes it.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError
from itsdangerous import BadSignature, SignatureExpired, URLSafeTimedSerializer

COOKIE_NAME = "ms_admin"
CSRF_HEADER = "X-CSRF-Token"
SESSION_MAX_AGE_S = 12 * 3600  # a working day; then the experimenter logs in again [s]
SESSION_SALT = "merge-study.admin-session"
PASSWORD_MIN_LENGTH = 10  # characters
LOGIN_MAX_FAILURES = 5  # failed logins allowed per (account, address), and per address in a window
LOGIN_WINDOW_S = 300.0  # [s] the per-address window, and the pair's first lock-out
LOGIN_BACKOFF_MAX_S = 24 * 3600.0  # [s] the longest lock-out of one (account, address)
LOGIN_MEMORY_S = 48 * 3600.0  # [s] a pair's failures are forgotten this long after the last one
PAIR_PREFIX = "acct:"  # keys of (account, address); "ip:" keys are the address's own count

_hasher = PasswordHasher()
_DUMMY_HASH = _hasher.hash(secrets.token_urlsafe(16))


def hash_password(password: str) -> str:
    return _hasher.hash(password)


def check_password_strength(password: str, username: str = "") -> str | None:
    """Why a new password is refused, or None when it is acceptable."""
    if len(password) < PASSWORD_MIN_LENGTH:
        return f"the password must have at least {PASSWORD_MIN_LENGTH} characters"
    if username and password.lower() == username.lower():
        return "the password must not be the username"
    return None


def verify_password(password_hash: str | None, password: str) -> bool:
    """Whether ``password`` matches; ``password_hash=None`` (no such user) still costs one verification."""
    try:
        ok = _hasher.verify(password_hash or _DUMMY_HASH, password)
    except (VerifyMismatchError, VerificationError, InvalidHashError):
        return False
    return ok and password_hash is not None


def password_fingerprint(password_hash: str) -> str:
    """A short digest of the stored hash: sessions made before a password change stop matching."""
    return hashlib.sha256(password_hash.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class AdminSession:
    admin_id: int
    fingerprint: str
    csrf: str
    sid: str = ""  # the admin_sessions row; "" in a cookie from before server-side sessions: not valid


class SessionSigner:
    """Makes and reads the signed session cookie's value."""

    def __init__(self, secret_key: str, *, max_age_s: int = SESSION_MAX_AGE_S):
        if not secret_key:
            raise ValueError("the session signer needs a secret key")
        self.max_age_s = max_age_s
        self._serializer = URLSafeTimedSerializer(secret_key, salt=SESSION_SALT)

    def issue(self, admin_id: int, password_hash: str) -> tuple[str, AdminSession]:
        """A new session (store ``session.sid`` in ``admin_sessions`` before handing out the cookie)."""
        session = AdminSession(int(admin_id), password_fingerprint(password_hash), secrets.token_urlsafe(32),
                               secrets.token_urlsafe(32))
        value = self._serializer.dumps({"a": session.admin_id, "p": session.fingerprint, "c": session.csrf,
                                        "s": session.sid})
        return value, session

    def read(self, value: str | None) -> AdminSession | None:
        """The session in a cookie value; None when missing, forged, malformed or expired."""
        if not value:
            return None
        try:
            data = self._serializer.loads(value, max_age=self.max_age_s)
        except (SignatureExpired, BadSignature):
            return None
        if not isinstance(data, dict):
            return None
        admin_id, fingerprint, csrf, sid = data.get("a"), data.get("p"), data.get("c"), data.get("s")
        if not isinstance(admin_id, int) or not isinstance(fingerprint, str) or not isinstance(csrf, str):
            return None
        if not isinstance(sid, str) or not sid:
            return None
        return AdminSession(admin_id, fingerprint, csrf, sid)


def csrf_matches(session: AdminSession, header_value: str | None) -> bool:
    if not header_value:
        return False
    return hmac.compare_digest(session.csrf.encode(), header_value.encode())


def login_keys(username: str, address: str) -> tuple[str, str]:
    """The limiter's keys of a login: (the account at this address, the address)."""
    return f"{PAIR_PREFIX}{username.strip().lower()}|{address}", f"ip:{address}"


def key_wait_s(key: str, times: list[float], now: float, max_failures: int = LOGIN_MAX_FAILURES,
               window_s: float = LOGIN_WINDOW_S, backoff_max_s: float = LOGIN_BACKOFF_MAX_S) -> float:
    """How long ``key`` must wait given its failures' times (any order, seconds on one clock); <= 0: none.

    A pair key (`PAIR_PREFIX`) backs off exponentially from its last failure; an address key allows
    ``max_failures`` in any ``window_s``."""
    if len(times) < max_failures:
        return 0.0
    ordered = sorted(times, reverse=True)
    if key.startswith(PAIR_PREFIX):
        lock = min(window_s * 2.0 ** (len(ordered) - max_failures), backoff_max_s)
        return lock - (now - ordered[0])
    return window_s - (now - ordered[max_failures - 1])


def key_memory_s(key: str, window_s: float = LOGIN_WINDOW_S) -> float:
    """How long a failure of ``key`` still counts [s]."""
    return LOGIN_MEMORY_S if key.startswith(PAIR_PREFIX) else window_s


class LoginLimiter:
    """Failed logins per key (`login_keys`: ``acct:NAME|ADDR``, ``ip:ADDR``); thread-safe.

    Kept in memory, for one SQLite node (a restart forgets them); nodes sharing a PostgreSQL count in
    the database instead (server/api/admin/limits.py, `DbLoginLimiter`).
    """

    KEPT = 32  # failures kept per key: more cannot lengthen the longest lock-out

    def __init__(self, max_failures: int = LOGIN_MAX_FAILURES, window_s: float = LOGIN_WINDOW_S,
                 clock=time.monotonic, backoff_max_s: float = LOGIN_BACKOFF_MAX_S):
        self.max_failures = max_failures
        self.window_s = window_s
        self.backoff_max_s = backoff_max_s
        self._clock = clock
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _prune(self, key: str, now: float) -> deque[float]:
        times = self._failures.get(key)
        if times is None:
            return deque()
        memory = key_memory_s(key, self.window_s)
        if key.startswith(PAIR_PREFIX):
            if times and now - times[-1] >= memory:  # the pair's last failure is old: all forgotten
                times.clear()
        else:
            while times and now - times[0] >= memory:
                times.popleft()
        if not times:
            self._failures.pop(key, None)
        return times

    def _wait(self, keys, now) -> float:
        return max([key_wait_s(key, list(self._prune(key, now)), now, self.max_failures, self.window_s,
                               self.backoff_max_s) for key in keys] + [0.0])

    def retry_after_s(self, *keys: str) -> int:
        """0 when a login may be tried now, else the seconds until every key has room again."""
        now = self._clock()
        with self._lock:
            wait = self._wait(keys, now)
        return 0 if wait <= 0 else max(1, int(wait + 0.999))

    def reserve(self, *keys: str) -> tuple[int, float]:
        """One locked step: ``(0, stamp)`` with an attempt counted against every key when each has room,
        else ``(seconds to wait, 0.0)`` and nothing counted. Check the password only after a 0."""
        now = self._clock()
        with self._lock:
            wait = self._wait(keys, now)
            if wait > 0:
                return max(1, int(wait + 0.999)), 0.0
            for key in keys:
                self._failures.setdefault(key, deque(maxlen=self.KEPT)).append(now)
            self._bound()
        return 0, now

    def release(self, stamp: float, pair_key: str, *other_keys: str) -> None:
        """A reserved attempt succeeded: forget the pair's failures, give the others their place back."""
        with self._lock:
            self._failures.pop(pair_key, None)
            for key in other_keys:
                times = self._failures.get(key)
                if times is not None:
                    try:
                        times.remove(stamp)
                    except ValueError:
                        pass
                    if not times:
                        self._failures.pop(key, None)

    def _bound(self) -> None:
        if len(self._failures) > 100_000:  # bound the memory a flood of random names can take
            for key in list(self._failures)[:50_000]:
                self._failures.pop(key, None)
