"""Who may use the admin routes: the signed session cookie, checked before anything else runs.

The check is in the route class (not a dependency) so that it comes before the body is read: a
request without a valid session learns nothing else (no validation errors, no 404s).
- `AdminAPIRoute`: JSON routes; no session -> 401, a state-changing method without the session's
  CSRF token in ``X-CSRF-Token`` -> 403.
- `AdminPageRoute`: HTML pages; no session -> 303 to ``/admin/login``.
Either way the admin is then in ``request.state.admin`` (`CurrentAdmin`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated
from urllib.parse import quote

from fastapi import Depends, Request, Security
from fastapi.responses import JSONResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.security import APIKeyCookie, APIKeyHeader
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from server.api.admin.context import context
from server.auth import COOKIE_NAME, CSRF_HEADER, csrf_matches, password_fingerprint
from server.db.models import Admin
from server.db.models import AdminSession as AdminSessionRow

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOGIN_PAGE = "/admin/login"

# For the OpenAPI schema only (the route classes do the checking): how a client authenticates.
cookie_scheme = APIKeyCookie(name=COOKIE_NAME, auto_error=False, description="signed admin session (login)")
csrf_scheme = APIKeyHeader(name=CSRF_HEADER, auto_error=False,
                           description="the session's CSRF token (GET /api/admin/session); on every POST")
DOCUMENTED = [Security(cookie_scheme), Security(csrf_scheme)]


@dataclass(frozen=True)
class AdminIdentity:
    admin_id: int
    username: str
    csrf: str
    sid: str


def identify(conn: HTTPConnection) -> AdminIdentity | None:
    """The admin of a request's or socket's session cookie; None if missing, forged, expired or stale."""
    session = context(conn).signer.read(conn.cookies.get(COOKIE_NAME))
    if session is None:
        return None
    with conn.app.state.db.session() as s:
        admin = s.get(Admin, session.admin_id)
        if admin is None or password_fingerprint(admin.password_hash) != session.fingerprint:
            return None
        row = s.get(AdminSessionRow, session.sid)
        if row is None or row.admin_id != admin.id:  # logged out (the row is deleted at logout)
            return None
        return AdminIdentity(admin.id, admin.username, session.csrf, session.sid)


def _error(status: int, code: str, message: str, *, clear_cookie: bool = False) -> JSONResponse:
    response = JSONResponse({"detail": {"code": code, "message": message}}, status_code=status,
                            headers={"Cache-Control": "no-store"})
    if clear_cookie:
        response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
    return response


def _check_api(request: Request) -> Response | None:
    admin = identify(request)
    if admin is None:
        had_cookie = COOKIE_NAME in request.cookies
        return _error(401, "not_logged_in", "log in first (POST /api/admin/login)" if not had_cookie
                      else "the admin session is not valid or has expired: log in again", clear_cookie=had_cookie)
    if request.method not in SAFE_METHODS and not csrf_matches(admin, request.headers.get(CSRF_HEADER)):
        return _error(403, "csrf", f"missing or wrong {CSRF_HEADER} header (GET /api/admin/session gives it)")
    request.state.admin = admin
    return None


def _check_page(request: Request) -> Response | None:
    admin = identify(request)
    if admin is None:
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        return RedirectResponse(f"{LOGIN_PAGE}?next={quote(target, safe='')}", status_code=303,
                                headers={"Cache-Control": "no-store"})
    request.state.admin = admin
    return None


class AdminAPIRoute(APIRoute):
    check = staticmethod(_check_api)

    def get_route_handler(self):
        handler = super().get_route_handler()
        check = self.check

        async def guarded(request: Request) -> Response:
            refused = await run_in_threadpool(check, request)
            if refused is not None:
                return refused
            return await handler(request)

        return guarded


class AdminPageRoute(AdminAPIRoute):
    check = staticmethod(_check_page)


def current_admin(request: Request) -> AdminIdentity:
    return request.state.admin


CurrentAdmin = Annotated[AdminIdentity, Depends(current_admin)]
