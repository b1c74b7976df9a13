"""The driving WebSocket (docs/protocol.md, "Driving"): keys in, frames out, one per participant."""

from __future__ import annotations

import asyncio
import json
import time
from collections import deque
from urllib.parse import urlsplit

from fastapi import APIRouter, WebSocket
from pydantic import ValidationError

from server.api.schemas import InputMsg, KeysMsg, PingMsg
from server.db import queries
from server.runtime import flow
from server.runtime import messages as m
from server.runtime.pool import PoolFull
from server.runtime.sessions import LEAVING, LIVE_ELSEWHERE, SessionManager

router = APIRouter(tags=["driving"])

MAX_MESSAGE_BYTES = 1024
MAX_MESSAGES_PER_S = 60

CLOSE_TOO_BIG = 1009
CLOSE_TRY_AGAIN = 1013  # the drive runs on another live node (several nodes on one PostgreSQL)
CLOSE_BAD_MESSAGE = 4400
CLOSE_OTHER_ORIGIN = 4403
CLOSE_UNKNOWN = 4404
CLOSE_NOT_DRIVING = 4409
CLOSE_FINISHED = 4410
CLOSE_FLOOD = 4429
CLOSE_BUSY = 1013  # "try again later": no session worker free on this node (the page reconnects)


class _RateLimit:
    def __init__(self, per_second: int):
        self.per_second = per_second
        self.times: deque[float] = deque()

    def allow(self) -> bool:
        now = time.monotonic()
        self.times.append(now)
        while self.times and now - self.times[0] > 1.0:
            self.times.popleft()
        return len(self.times) <= self.per_second


def _lookup(db, token: str) -> tuple[int | None, str | None]:
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        return (None, None) if p is None else (p.id, p.step)


def same_origin(ws: WebSocket) -> bool:
    """A browser's socket must come from this server's page: its Origin is the request's own host or
    ``public_url``'s. No Origin (not a browser: the bots, scripts) is allowed; the token decides."""
    origin = ws.headers.get("origin")
    if origin is None:
        return True
    netloc = urlsplit(origin).netloc.lower()
    allowed = {ws.headers.get("host", "").lower()}
    public = ws.app.state.admin.settings.public_url
    if public:
        allowed.add(urlsplit(public).netloc.lower())
    return bool(netloc) and netloc in allowed


async def _refuse(ws: WebSocket, code: int, reason: str, error_code: str) -> None:
    await ws.send_json({"type": "error", "code": error_code, "message": reason})
    await ws.close(code=code, reason=reason[:120])


@router.websocket("/ws/p/{token}")
async def drive(ws: WebSocket, token: str) -> None:
    await ws.accept()
    if not same_origin(ws):
        return await _refuse(ws, CLOSE_OTHER_ORIGIN, "another site's page may not drive", "origin")
    manager: SessionManager = ws.app.state.sessions
    pid, step = await asyncio.to_thread(_lookup, ws.app.state.db, token)
    if pid is None:
        return await _refuse(ws, CLOSE_UNKNOWN, "unknown participant", "unknown_token")
    if step in flow.FINISHED:
        return await _refuse(ws, CLOSE_FINISHED, "finished", "finished")
    if step != flow.TRIAL:
        return await _refuse(ws, CLOSE_NOT_DRIVING, f"not driving now: step is {step}", "wrong_step")
    try:
        live = await manager.attach(token, pid, ws)
    except flow.FlowError as exc:
        if exc.code in (LIVE_ELSEWHERE, LEAVING):  # its node is alive, or the withdrawal is being stored: retry
            return await _refuse(ws, CLOSE_TRY_AGAIN, exc.message, exc.code)
        code = {404: CLOSE_UNKNOWN, 410: CLOSE_FINISHED}.get(exc.status, CLOSE_NOT_DRIVING)
        return await _refuse(ws, code, exc.message, exc.code)
    except (PoolFull, TimeoutError):
        return await _refuse(ws, CLOSE_BUSY, "the server is busy: the page tries again in a moment", "busy")
    limit = _RateLimit(MAX_MESSAGES_PER_S)
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
            text = msg.get("text")
            if text is None:
                await _refuse(ws, CLOSE_BAD_MESSAGE, "bad message: binary frames are not part of the protocol",
                              "bad_message")
                break
            if len(text.encode()) > MAX_MESSAGE_BYTES:
                await _refuse(ws, CLOSE_TOO_BIG, "message too large", "too_large")
                break
            if not limit.allow():
                await _refuse(ws, CLOSE_FLOOD, "too many messages", "flood")
                break
            try:
                data = json.loads(text)
                if isinstance(data, dict) and data.get("type") == "ping":
                    ping = PingMsg.model_validate(data)
                    await manager.pong(live, ws, ping.id)
                    continue
                if isinstance(data, dict) and data.get("type") == "input":  # the device and its mapping
                    manager.input_device(live, InputMsg.model_validate(data))
                    continue
                keys = KeysMsg.model_validate(data)
            except json.JSONDecodeError:
                await _refuse(ws, CLOSE_BAD_MESSAGE, "bad message: not JSON", "bad_message")
                break
            except ValidationError as exc:
                first = exc.errors()[0]
                where = ".".join(str(p) for p in first["loc"]) or "message"
                await _refuse(ws, CLOSE_BAD_MESSAGE, f"bad message: {where}: {first['msg']}", "bad_message")
                break
            await manager.keys(live, m.Keys(up=keys.up, down=keys.down, left=keys.left, right=keys.right),
                               events=keys.events, time_origin_ms=keys.time_origin_ms)
    except RuntimeError:
        pass  # the socket was closed under us (replaced by a newer connection, or the trial ended)
    finally:
        await manager.detach(live, ws)
