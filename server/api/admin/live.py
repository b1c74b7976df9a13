"""Sessions running now, and a spectator socket that receives what the participant's page receives."""

from __future__ import annotations

import asyncio
import secrets
import statistics
import time
from urllib.parse import urlsplit

from fastapi import APIRouter, Request, WebSocket
from sqlalchemy import select

from server.api.admin.context import context
from server.api.admin.schemas import LatenessOut, LiveRow
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin, identify
from server.db import queries
from server.db.models import LiveSession, Node, Participant, Trial, heartbeat_fresh, utcnow
from server.runtime.sessions import LiveTrial

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
socket_router = APIRouter(tags=["admin"])

CLOSE_NOT_LOGGED_IN = 4401
CLOSE_OTHER_ORIGIN = 4403
CLOSE_NOT_LIVE = 4404
REMOTE_FIRST_S = 5.0  # how long a spectator waits for another node's first message [s]


def _lateness(lt: LiveTrial) -> LatenessOut:
    values = list(lt.lateness_ms)
    if not values:
        return LatenessOut(last_ms=None, mean_ms=None, max_ms=None, samples=0)
    return LatenessOut(last_ms=round(values[-1], 2), mean_ms=round(statistics.fmean(values), 2),
                       max_ms=round(max(values), 2), samples=len(values))


def _other_nodes_rows(request: Request) -> list[LiveRow]:
    """The drives of the other live nodes, from the ``live_sessions`` registry (at most one of their
    heartbeats old)."""
    sessions = request.app.state.sessions
    rows = []
    with request.app.state.db.session() as s:
        found = s.execute(
            select(LiveSession, Trial, Participant)
            .join(Trial, Trial.id == LiveSession.trial_id)
            .join(Participant, Participant.id == LiveSession.participant_id)
            .join(Node, Node.id == LiveSession.node_id)
            .where(LiveSession.node_id != sessions.node_id, heartbeat_fresh(sessions.expiry_s), Trial.outcome.is_(None))
            .order_by(LiveSession.started_at)).all()
        now = utcnow()
        for row, trial, p in found:
            sched = queries.get_protocol(p.study).schedule
            rows.append(LiveRow(
                public_id=row.public_id, label=p.label, study_id=p.study_id, trial_id=trial.id,
                trial_index=trial.index, trials_total=sched.practice_trials + sched.trials, practice=trial.practice,
                road_length_m=trial.road_length_m, alpha=trial.alpha, adaptive_rule=trial.adaptive_rule,
                state=row.state, tick=row.tick, t_s=row.t_s,
                running_for_s=round((now - row.started_at).total_seconds(), 1), connected=row.connected,
                spectators=row.spectators, node_id=row.node_id,
                lateness=LatenessOut(last_ms=_round(row.lateness_last_ms), mean_ms=_round(row.lateness_mean_ms),
                                     max_ms=_round(row.lateness_max_ms), samples=row.lateness_samples)))
    return rows


def _partner(lt: LiveTrial) -> dict:
    """A drive's partner (issue 29): a pair's drive (the other participant, and which car this one
    drives), else the robot. (Who waits in the lobby has no drive yet: the lobby route lists them.)"""
    if lt.pair is None:
        return {}
    return {"partner": "human", "partner_public_id": lt.pair.participant_public_id, "car": lt.role}


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 2)


@router.get("/live", response_model=list[LiveRow])
def live_sessions(admin: CurrentAdmin, request: Request) -> list[LiveRow]:
    """Every trial running now: who, which trial, its state and the ticks' lateness (how late the
    worker's 5 Hz steps ran, over the last 50 ticks). This node's drives first, as they are now; with
    several nodes on one PostgreSQL, then the other nodes' drives from the shared registry."""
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
            connected=lt.ws is not None, spectators=len(lt.spectators) + len(lt.remote_watchers),
            lateness=_lateness(lt), node_id=request.app.state.node_id, **_partner(lt)))
    if request.app.state.sessions.shared:
        rows.extend(_other_nodes_rows(request))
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
    return ws.app.state.sessions.find(public_id)


def _running_node(db, public_id: str, expiry_s: float) -> str | None:
    """The live node that runs this participant's drive, from the registry (None: not driving)."""
    with db.session() as s:
        return s.scalar(select(LiveSession.node_id).join(Node, Node.id == LiveSession.node_id)
                        .where(LiveSession.public_id == public_id, heartbeat_fresh(expiry_s)))


async def _spectate_remote(ws: WebSocket, public_id: str, node: str) -> None:
    """Watch a drive of another node: ask it for the drive's messages over the bus (again every
    heartbeat, which keeps them coming), and pass them on until it says the trial is over."""
    sessions = ws.app.state.sessions
    queue = sessions.subscribe(public_id)
    period = ws.app.state.admin.settings.heartbeat_s
    sid = secrets.token_hex(8)  # this spectator: the running node addresses the first messages to it

    async def renew() -> None:
        first = True
        while True:
            await sessions.bus.send(node, {"kind": "watch", "pid": public_id, "from": sessions.node_id,
                                           **({"sid": sid} if first else {})})
            first = False
            await asyncio.sleep(period)

    async def listen() -> None:  # what the spectator sends is ignored; its leaving ends the watch
        try:
            while (await ws.receive())["type"] != "websocket.disconnect":
                pass
        except RuntimeError:
            pass  # closed here

    async def refuse() -> None:
        await ws.send_json({"type": "error", "code": "not_live", "message": "this participant is not driving now"})
        await ws.close(CLOSE_NOT_LIVE, "not driving now")

    renewer, listener = asyncio.create_task(renew()), asyncio.create_task(listen())
    try:
        started = False
        while not listener.done():
            getter = asyncio.create_task(queue.get())
            done, _ = await asyncio.wait({getter, listener}, timeout=REMOTE_FIRST_S if not started else 3 * period,
                                         return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                if done:  # the spectator left
                    break
                if not started:  # the running node never answered
                    await refuse()
                    break
                # quiet (a paused drive): still running there?
                if await asyncio.to_thread(_running_node, ws.app.state.db, public_id, sessions.expiry_s) != node:
                    await ws.close(1000, "trial over")
                    break
                continue
            message = getter.result()
            if message["kind"] == "not_live":
                await (ws.close(1000, "trial over") if started else refuse())
                break
            if message["kind"] == "end":
                await ws.close(1000, "trial over")
                break
            if message["kind"] == "msg":
                to = message.get("to")
                if (to is None and started) or to == sid:  # another spectator's first messages are not ours
                    started = True
                    await ws.send_json(message["msg"])
    except RuntimeError:
        pass  # the spectator went away mid-send
    finally:
        renewer.cancel()
        listener.cancel()
        sessions.unsubscribe(public_id, queue)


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
    sessions = ws.app.state.sessions
    if lt is None and sessions.shared:
        node = await asyncio.to_thread(_running_node, ws.app.state.db, public_id, sessions.expiry_s)
        if node is not None and node != sessions.node_id:
            return await _spectate_remote(ws, public_id, node)
    if lt is None or lt.state == "ended":
        await ws.send_json({"type": "error", "code": "not_live", "message": "this participant is not driving now"})
        return await ws.close(CLOSE_NOT_LIVE, "not driving now")
    for msg in lt.spectator_catch_up():
        await ws.send_json(msg)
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
