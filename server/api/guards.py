"""What every request passes through: the body limit on the bytes read, the pages' security headers,
and the bounds of every integer a request can carry (issue 13).

- `BodyLimit`: a pure ASGI middleware. A ``Content-Length`` over the limit is refused at once; any
  other body (chunked too) is counted as it is received, and once past the limit the request ends
  with 413 before anything is parsed or stored.
- `SecurityHeaders`: every HTTP response gets ``X-Content-Type-Options: nosniff``, ``X-Frame-Options:
  DENY``, a ``Referrer-Policy`` and, unless the route set its own, the strict `DEFAULT_CSP` (scripts,
  styles and connections from this server only; nothing inline; no frames, no plugins).
- `csp_for_html`: a page the server writes with inline ``<style>``/``<script>`` blocks (the message
  pages, the report) gets a CSP allowing exactly those blocks by their SHA-256, nothing else.
- `DbId`, `Int32`: integer path/query/body values the database can hold (32-bit signed, ``le=2**31-1``),
  so an out-of-range value is 422, never an overflow in the database driver.
"""

from __future__ import annotations

import base64
import hashlib
import re
from typing import Annotated

from fastapi import Path
from pydantic import Field
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

INT32_MAX = 2**31 - 1
DbId = Annotated[int, Path(ge=1, le=INT32_MAX, description="a database id")]
Int32 = Annotated[int, Field(ge=-INT32_MAX, le=INT32_MAX)]

MAX_BODY_BYTES = 16 * 1024
TOO_LARGE_MESSAGE = "request body over 16 KiB"

DEFAULT_CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
               "connect-src 'self'{ws}; font-src 'self'; object-src 'none'; base-uri 'none'; "
               "form-action 'self'; frame-ancestors 'none'")
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"same-origin"),
)
_HOST = re.compile(r"^[A-Za-z0-9.\-]+(:[0-9]{1,5})?$|^\[[0-9A-Fa-f:.]+\](:[0-9]{1,5})?$")
INLINE_BLOCK = re.compile(r"<(style|script)>(.*?)</\1>", re.S)


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` once the body read passes the limit (FastAPI passes HTTPException on)."""

    def __init__(self) -> None:
        super().__init__(413, detail={"code": "too_large", "message": TOO_LARGE_MESSAGE},
                         headers={"Connection": "close"})


async def _send_too_large(send: Send) -> None:
    body = b'{"detail":{"code":"too_large","message":"' + TOO_LARGE_MESSAGE.encode() + b'"}}'
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope["headers"]:
            if name == b"content-length":
                if not value.isdigit() or int(value) > self.max_bytes:
                    return await _send_too_large(send)
        received = 0
        started = False

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge()
            return message

        async def watched(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counted, watched)
        except BodyTooLarge:
            if not started:
                await _send_too_large(send)


def _ws_sources(scope: Scope) -> str:
    """The socket origins of this server (CSP 'self' does not cover ws: in every browser)."""
    for name, value in scope["headers"]:
        if name == b"host":
            host = value.decode("latin-1")
            if _HOST.match(host):
                return f" ws://{host} wss://{host}"
    return ""


class SecurityHeaders:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                present = {name.lower() for name, _ in headers}
                for name, value in SECURITY_HEADERS:
                    if name not in present:
                        headers.append((name, value))
                if b"content-security-policy" not in present:
                    headers.append((b"content-security-policy", DEFAULT_CSP.format(ws=_ws_sources(scope)).encode()))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)


def hash_source(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


def csp_for_html(html_text: str, *, img_src: str = "'self' data:") -> str:
    """A CSP for a server-written page: its own inline <style>/<script> blocks by hash, nothing else."""
    styles = [hash_source(body) for kind, body in INLINE_BLOCK.findall(html_text) if kind == "style"]
    scripts = [hash_source(body) for kind, body in INLINE_BLOCK.findall(html_text) if kind == "script"]
    script_src, style_src = " ".join(scripts) or "'none'", " ".join(styles) or "'none'"
    return (f"default-src 'none'; script-src {script_src}; style-src {style_src}; img-src {img_src}; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
