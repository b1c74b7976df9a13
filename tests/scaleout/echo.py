"""A header-echo backend for the proxy tests (tests/scaleout/test_proxy_headers.py): a tiny ASGI app,
run by real uvicorn on loopback in place of the nodes behind nginx. It answers every HTTP request with
JSON of what it got (the path, the peer's address, the request headers) and accepts every WebSocket
upgrade, sends the same JSON as its first message and closes.

    python -m uvicorn tests.scaleout.echo:app --port PORT --no-proxy-headers
"""

from __future__ import annotations

import json


def _seen(scope) -> bytes:
    client = scope.get("client") or ("", 0)
    headers: dict[str, list[str]] = {}
    for name, value in scope["headers"]:
        headers.setdefault(name.decode("latin-1").lower(), []).append(value.decode("latin-1"))
    return json.dumps({"type": scope["type"], "path": scope["path"], "peer": client[0],
                       "headers": headers}).encode()


async def app(scope, receive, send) -> None:
    if scope["type"] == "lifespan":
        while True:
            message = await receive()
            if message["type"] == "lifespan.startup":
                await send({"type": "lifespan.startup.complete"})
            elif message["type"] == "lifespan.shutdown":
                await send({"type": "lifespan.shutdown.complete"})
                return
    if scope["type"] == "http":
        while (await receive()).get("more_body"):  # the body, if any, read and dropped
            pass
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": _seen(scope)})
    elif scope["type"] == "websocket":
        await receive()  # websocket.connect
        await send({"type": "websocket.accept"})
        await send({"type": "websocket.send", "text": _seen(scope).decode()})
        await send({"type": "websocket.close", "code": 1000})
