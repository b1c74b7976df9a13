"""Sessions running now, and a spectator socket that receives what the participant's page receives."""

from __future__ import annotations

import asyncio
import statistics
import time
from urllib.parse import urlsplit

from fastapi import APIRouter, Request, WebSocket
from sqlalchemy import select

from server.api.admin.context import context
from server.api.admin.schemas import LatenessOut, LiveRow
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin, identify
from server.db.models import Participant
from server.runtime.sessions import LiveTrial

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
socket_router = APIRouter(tags=["admin"])

CLOSE_NOT_LOGGED_IN = 4401
CLOSE_OTHER_ORIGIN = 4403
CLOSE_NOT_LIVE = 4404


def _lateness(lt: LiveTrial) -> LatenessOut:
    values = list(lt.lateness_ms)
    if not values:
        return LatenessOut(last_ms=None, mean_ms=None, max_ms=None, samples=0)
    return LatenessOut(last_ms=round(values[-1], 2), mean_ms=round(statistics.fmean(values), 2),
                       max_ms=round(max(values), 2), samples=len(values))


@router.get("/live", response_model=list[LiveRow])
def live_sessions(admin: CurrentAdmin, request: Request) -> list[LiveRow]:
    """Every trial running on this server now: who, which trial, its state and the ticks' lateness
    (how late the worker's 5 Hz steps ran, over the last 50 ticks)."""
    running: list[LiveTrial] = sorted(request.app.state.sessions.live.values(), key=lambda lt: lt.started_at)
    ids = [lt.participant_id for lt in running]
    with request.app.state.db.session() as s:
        who = {pid: (label, sid) for pid, label, sid in s.execute(
            select(Participant.id, Participant.label, Participant.study_id).where(Participant.id.in_(ids)))}
    now = time.time()
    rows = []
    for lt in running:
        frame = lt.last_frame or {}
        label, study_id = who.get(lt.participant_id, (None, None))
        p = lt.protocol
        rows.append(LiveRow(
            public_id=lt.participant_public_id, label=label, study_id=study_id, trial_id=lt.trial_id,
            trial_index=lt.spec.index, trials_total=p.schedule.practice_trials + p.schedule.trials,
            practice=lt.spec.practice, road_length_m=lt.spec.road_length_m, alpha=lt.spec.alpha,
            adaptive_rule=lt.spec.adaptive, state=lt.state,
            tick=frame.get("tick"), t_s=frame.get("t"), running_for_s=round(now - lt.started_at, 1),
            connected=lt.ws is not None, spectators=len(lt.spectators), lateness=_lateness(lt)))
    return rows


def _same_origin(ws: WebSocket) -> bool:
    origin = ws.headers.get("origin")
    if origin is None:
        return True  # not a browser: the cookie alone decides
    netloc = urlsplit(origin).netloc.lower()
    allowed = {ws.headers.get("host", "").lower()}
    public = context(ws).settings.public_url
    if public:
        allowed.add(urlsplit(public).netloc.lower())
    return netloc in allowed


def _find(ws: WebSocket, public_id: str) -> LiveTrial | None:
    for lt in ws.app.state.sessions.live.values():
        if lt.participant_public_id == public_id:
            return lt
    return None


@socket_router.websocket("/api/admin/live/{public_id}/ws")
async def spectate(ws: WebSocket, public_id: str) -> None:
    """Watch a running trial: ``hello``, the current ``frame`` (and ``paused``), then every message the
    participant's page gets, until the trial ends (close 1000). Anything the spectator sends is ignored."""
    await ws.accept()
    if await asyncio.to_thread(identify, ws) is None:
        await ws.send_json({"type": "error", "code": "not_logged_in", "message": "log in first"})
        return await ws.close(CLOSE_NOT_LOGGED_IN, "not logged in")
    if not _same_origin(ws):
        await ws.send_json({"type": "error", "code": "origin", "message": "another site's page may not watch"})
        return await ws.close(CLOSE_OTHER_ORIGIN, "other origin")
    lt = _find(ws, public_id)
    if lt is None or lt.state == "ended":
        await ws.send_json({"type": "error", "code": "not_live", "message": "this participant is not driving now"})
        return await ws.close(CLOSE_NOT_LIVE, "not driving now")
    await ws.send_json(lt.hello(resumed=False))
    if lt.last_frame is not None:
        await ws.send_json({"type": "frame", **lt.last_frame})
    if lt.state == "paused":
        await ws.send_json({"type": "paused", "reason": "connection lost", "grace_s": lt.protocol.trial.grace_period_s})
    if lt.state == "ended" or ws.app.state.sessions.live.get(lt.participant_id) is not lt:
        return await ws.close(1000, "trial over")
    lt.spectators.add(ws)  # no await since the check above: the manager's end of trial will close us
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
    except RuntimeError:
        pass  # closed by the manager at the trial's end
    finally:
        lt.spectators.discard(ws)
