"""The admin pages: ``/admin`` (the single-page admin app, web/admin/) and ``/admin/login``.

Both are static files from web/admin/; the app page gets the session's CSRF token and the username
written into its ``<meta>`` tags. Headers keep the pages out of caches and out of other sites' frames.
"""

from __future__ import annotations

import html

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from server.api.admin.security import DOCUMENTED, AdminPageRoute, CurrentAdmin, identify
from server.web_files import WEB_DIR

ADMIN_DIR = WEB_DIR / "admin"
# the Content-Security-Policy is the app's strict default (server/api/guards.py, with the socket origins)
PAGE_HEADERS = {
    "Cache-Control": "no-store",
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "same-origin",
}

public = APIRouter(tags=["admin pages"])
router = APIRouter(tags=["admin pages"], route_class=AdminPageRoute, dependencies=DOCUMENTED)


def _page(name: str, **meta: str) -> HTMLResponse:
    text = (ADMIN_DIR / name).read_text(encoding="utf-8")
    for key, value in meta.items():
        text = text.replace(f'<meta name="{key}" content="">', f'<meta name="{key}" content="{html.escape(value)}">')
    return HTMLResponse(text, headers=PAGE_HEADERS)


@router.get("/admin", response_class=HTMLResponse)
def admin_app(admin: CurrentAdmin) -> HTMLResponse:
    """The admin app (studies, links, dashboard, live, trials, data); without a session, 303 to the login."""
    return _page("index.html", **{"csrf-token": admin.csrf, "admin-user": admin.username})


@public.get("/admin/login", response_class=HTMLResponse)
def login_page(request: Request):
    """The login form (public). Already logged in: 303 to /admin."""
    if identify(request) is not None:
        return RedirectResponse("/admin", status_code=303, headers={"Cache-Control": "no-store"})
    return _page("login.html")
