"""What the admin routes share, kept on ``app.state.admin`` (no module globals)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from fastapi import HTTPException, Request

from server.auth import LoginLimiter, SessionSigner

if TYPE_CHECKING:
    from server.api.admin.limits import DbLoginLimiter
    from server.api.admin.planning import Jobs
from server.settings import Settings


@dataclass
class AdminContext:
    settings: Settings
    limiter: LoginLimiter | DbLoginLimiter = field(default_factory=LoginLimiter)  # DbLoginLimiter: PostgreSQL
    jobs: Jobs = field(default_factory=lambda: _jobs())  # the planning jobs (power, fit) of this node
    _signer: SessionSigner | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @property
    def signer(self) -> SessionSigner:
        # Read on first use: an app that never serves an admin request never creates data/secret.key.
        with self._lock:
            if self._signer is None:
                self._signer = SessionSigner(self.settings.resolved_secret_key())
            return self._signer

    def base_url(self, request: Request) -> str:
        """Where participants reach the server: ``public_url``, else this request's own base."""
        return (self.settings.public_url or str(request.base_url)).rstrip("/")

    def allowed_origins(self, request: Request) -> set[str]:
        """Origins a browser may send state-changing admin requests from: this server's own."""
        own = str(request.base_url).rstrip("/")
        origins = {_origin(own)}
        if self.settings.public_url:
            origins.add(_origin(self.settings.public_url))
        return origins


def _jobs():
    from server.api.admin.planning import Jobs

    return Jobs()


def _origin(url: str) -> str:
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc}".lower()


def context(request_or_ws) -> AdminContext:
    return request_or_ws.app.state.admin


def fail(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> HTTPException:
    """An error in the app's shape, ``{"detail": {"code": ..., "message": ...}}``; raise it."""
    return HTTPException(status_code=status, detail={"code": code, "message": message}, headers=headers)
