"""The API's own docs, ``/openapi.json``, ``/docs`` (Swagger UI) and ``/redoc``, by ``Settings.api_docs``:

- ``admin`` (default): logged-in experimenters only (the schema lists the admin API); without a session
  ``/openapi.json`` is 401 and the pages send the browser to the login;
- ``public``: anyone (development);
- ``off``: not served (404).

The pages load Swagger UI / ReDoc from their CDN; their CSP allows that and their one inline script by
its hash (ReDoc injects its styles, so ``style-src`` has 'unsafe-inline' on these two pages only).
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.routing import APIRoute

from server.api.admin.security import AdminAPIRoute, AdminPageRoute
from server.api.guards import INLINE_BLOCK, hash_source
from server.settings import Settings

OPENAPI_URL = "/openapi.json"


def _docs_csp(page: str) -> str:
    scripts = " ".join(hash_source(body) for kind, body in INLINE_BLOCK.findall(page) if kind == "script")
    return ("default-src 'none'; "
            f"script-src https://cdn.jsdelivr.net {scripts}; "
            "style-src https://cdn.jsdelivr.net https://fonts.googleapis.com 'unsafe-inline'; "
            "font-src https://fonts.gstatic.com data:; img-src 'self' data: https:; connect-src 'self'; "
            "worker-src blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


def _page(response: HTMLResponse) -> HTMLResponse:
    page = response.body.decode()
    return HTMLResponse(page, headers={"Cache-Control": "no-store", "Content-Security-Policy": _docs_csp(page)})


def install(app: FastAPI, settings: Settings) -> None:
    if settings.api_docs == "off":
        return
    public = settings.api_docs == "public"
    data_routes = APIRouter(route_class=APIRoute if public else AdminAPIRoute)
    page_routes = APIRouter(route_class=APIRoute if public else AdminPageRoute)

    @data_routes.get(OPENAPI_URL, include_in_schema=False)
    def openapi(request: Request) -> JSONResponse:
        return JSONResponse(request.app.openapi(), headers={"Cache-Control": "no-store"})

    @page_routes.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        return _page(get_swagger_ui_html(openapi_url=OPENAPI_URL, title=f"{app.title} - API"))

    @page_routes.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return _page(get_redoc_html(openapi_url=OPENAPI_URL, title=f"{app.title} - API"))

    app.include_router(data_routes)
    app.include_router(page_routes)
