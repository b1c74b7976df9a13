"""Experimenter accounts: password hashes, signed session cookies, CSRF tokens, login rate limits.

- Passwords are hashed with argon2id (argon2-cffi's `PasswordHasher` defaults). A login for a user
  that does not exist is checked against a dummy hash, so both cases take the same time.
- A session is the cookie ``ms_admin``: an itsdangerous `URLSafeTimedSerializer` signature (key:
  ``Settings.resolved_secret_key()``) over ``{"a": admin id, "p": password fingerprint, "c": csrf, "s": session id}``.
  It expires after `SESSION_MAX_AGE_S`; a changed password (new fingerprint) ends every session.
- The CSRF token is random per session, carried inside the signed cookie; state-changing requests
  repeat it in the ``X-CSRF-Token`` header, compared with `hmac.compare_digest`.
- `LoginLimiter` counts failed logins per username and per client address in a sliding window. A
  login takes its place in the count (`reserve`) before the password is checked, in one locked step,
  so a burst of concurrent attempts cannot all pass the check while the slow hash runs; a correct
  password gives the place back (`release`).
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
LOGIN_MAX_FAILURES = 5  # failed logins allowed per window, per username and per client address
LOGIN_WINDOW_S = 300.0  # [s]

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


class LoginLimiter:
    """Failed logins per key (``user:NAME``, ``ip:ADDR``) in a sliding window; thread-safe.

    Kept in memory, for one SQLite node (a restart forgets them); nodes sharing a PostgreSQL count in
    the database instead (server/api/admin/limits.py, `DbLoginLimiter`).
    """

    def __init__(self, max_failures: int = LOGIN_MAX_FAILURES, window_s: float = LOGIN_WINDOW_S,
                 clock=time.monotonic):
        self.max_failures = max_failures
        self.window_s = window_s
        self._clock = clock
        self._failures: dict[str, deque[float]] = {}
        self._lock = threading.Lock()

    def _prune(self, key: str, now: float) -> deque[float]:
        times = self._failures.get(key)
        if times is None:
            return deque()
        while times and now - times[0] >= self.window_s:
            times.popleft()
        if not times:
            self._failures.pop(key, None)
        return times

    def retry_after_s(self, *keys: str) -> int:
        """0 when a login may be tried now, else the seconds until one of the keys has room again."""
        now = self._clock()
        wait = 0.0
        with self._lock:
            for key in keys:
                times = self._prune(key, now)
                if len(times) >= self.max_failures:
                    wait = max(wait, self.window_s - (now - times[-self.max_failures]))
        return 0 if wait <= 0 else max(1, int(wait + 0.999))

    def reserve(self, *keys: str) -> tuple[int, float]:
        """One locked step: ``(0, stamp)`` with an attempt counted against every key when each has room,
        else ``(seconds to wait, 0.0)`` and nothing counted. Check the password only after a 0."""
        now = self._clock()
        with self._lock:
            wait = 0.0
            for key in keys:
                times = self._prune(key, now)
                if len(times) >= self.max_failures:
                    wait = max(wait, self.window_s - (now - times[-self.max_failures]))
            if wait > 0:
                return max(1, int(wait + 0.999)), 0.0
            for key in keys:
                self._failures.setdefault(key, deque()).append(now)
            self._bound()
        return 0, now

    def release(self, stamp: float, user_key: str, *other_keys: str) -> None:
        """A reserved attempt succeeded: forget the user's failures, give the others their place back."""
        with self._lock:
            self._failures.pop(user_key, None)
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

    def failed(self, *keys: str) -> None:
        now = self._clock()
        with self._lock:
            for key in keys:
                self._prune(key, now)
                self._failures.setdefault(key, deque()).append(now)
            self._bound()

    def succeeded(self, key: str) -> None:
        with self._lock:
            self._failures.pop(key, None)
