"""Logging in and out: ``POST /api/admin/login`` (public), ``/logout`` and ``GET /session``."""

from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import delete

from server.api.admin.context import context, fail
from server.api.admin.schemas import LoginIn, OkOut, SessionOut
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.schemas import ErrorOut
from server.auth import COOKIE_NAME, SESSION_MAX_AGE_S, login_keys, verify_password
from server.db import queries
from server.db.models import AdminSession, utcnow

public = APIRouter(prefix="/api/admin", tags=["admin"])
router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)


def _is_https(request: Request) -> bool:
    return request.url.scheme == "https" or context(request).settings.public_url.startswith("https://")


def _check_origin(request: Request) -> None:
    """Login has no session yet to carry a CSRF token: SameSite cookies plus this same-origin check."""
    if request.headers.get("sec-fetch-site") == "cross-site":
        raise fail(403, "origin", "a login from another site is refused")
    origin = request.headers.get("origin")
    if origin is not None and origin.lower() not in context(request).allowed_origins(request):
        raise fail(403, "origin", f"a login from origin {origin!r} is refused")


@public.post("/login", response_model=SessionOut, responses={401: {"model": ErrorOut}, 403: {"model": ErrorOut},
                                                               429: {"model": ErrorOut}})
def login(body: LoginIn, request: Request):
    """Check the password and set the session cookie (HttpOnly, SameSite=Strict, 12 h)."""
    _check_origin(request)
    ctx = context(request)
    # per (account, client address) and per address: failures elsewhere never lock the experimenter
    # out here (behind a configured proxy the address is the forwarded one: --forwarded-allow-ips)
    keys = login_keys(body.username, request.client.host if request.client else "?")
    # counted before the (slow) password check, in one locked step: a concurrent burst cannot slip past
    wait, stamp = ctx.limiter.reserve(*keys)
    if wait:
        raise fail(429, "too_many_attempts", f"too many failed logins: try again in {wait} s",
                   headers={"Retry-After": str(wait)})
    with request.app.state.db.session() as s:
        admin = queries.admin_by_username(s, body.username)
        password_hash = admin.password_hash if admin is not None else None
        ok = verify_password(password_hash, body.password)
        admin_id, username = (admin.id, admin.username) if admin is not None else (None, body.username)
    if not ok:
        raise fail(401, "bad_credentials", "wrong username or password")
    ctx.limiter.release(stamp, *keys)
    value, session = ctx.signer.issue(admin_id, password_hash)
    with request.app.state.db.session() as s:
        stale = utcnow() - timedelta(seconds=ctx.signer.max_age_s)
        s.execute(delete(AdminSession).where(AdminSession.admin_id == admin_id, AdminSession.created_at < stale))
        s.add(AdminSession(id=session.sid, admin_id=admin_id))
    response = JSONResponse(SessionOut(username=username, csrf_token=session.csrf,
                                       max_age_s=ctx.signer.max_age_s).model_dump(),
                            headers={"Cache-Control": "no-store"})
    response.set_cookie(COOKIE_NAME, value, max_age=SESSION_MAX_AGE_S, path="/", httponly=True,
                        samesite="strict", secure=_is_https(request))
    return response


@router.post("/logout", response_model=OkOut)
def logout(admin: CurrentAdmin, request: Request):
    """End the session on the server (its row is deleted: the cookie is refused from now on, even if it
    was copied) and delete the cookie in this browser. The account's other sessions go on."""
    with request.app.state.db.session() as s:
        s.execute(delete(AdminSession).where(AdminSession.id == admin.sid))
    response = JSONResponse({"ok": True}, headers={"Cache-Control": "no-store"})
    response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
    return response


@router.get("/session", response_model=SessionOut)
def session(admin: CurrentAdmin, request: Request) -> SessionOut:
    """Who is logged in, and the CSRF token to send with every state-changing request."""
    return SessionOut(username=admin.username, csrf_token=admin.csrf, max_age_s=context(request).signer.max_age_s)
