"""The node's figures for experimenters and monitoring (docs/protocol.md, "Operations").

``/healthz`` (server/api/app.py) answers a bare liveness to anyone; what a node runs (its id, its
workers) and its tick timing are here, for a logged-in experimenter or for a monitor that sends
``X-Monitor-Token`` equal to ``MERGE_STUDY_MONITOR_TOKEN`` (unset: no token is accepted). The
experimenter's state-changing request (the reset) needs the session's CSRF token, as every admin POST.
"""

from __future__ import annotations

import hmac

from fastapi import APIRouter, Request
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from server.api.admin.security import SAFE_METHODS, identify
from server.api.schemas import ErrorOut
from server.auth import CSRF_HEADER, csrf_matches

MONITOR_HEADER = "X-Monitor-Token"
_ERRORS = {401: {"model": ErrorOut}, 403: {"model": ErrorOut}}


def monitor_token_ok(request: Request) -> bool:
    expected = request.app.state.admin.settings.monitor_token
    given = request.headers.get(MONITOR_HEADER)
    return bool(expected) and given is not None and hmac.compare_digest(expected.encode(), given.encode())


def _check(request: Request) -> Response | None:
    if monitor_token_ok(request):
        return None
    admin = identify(request)
    if admin is None:
        return JSONResponse({"detail": {"code": "not_logged_in", "message": "log in as an experimenter (POST "
                                        f"/api/admin/login) or send {MONITOR_HEADER}"}}, status_code=401,
                            headers={"Cache-Control": "no-store"})
    if request.method not in SAFE_METHODS and not csrf_matches(admin, request.headers.get(CSRF_HEADER)):
        return JSONResponse({"detail": {"code": "csrf", "message": f"missing or wrong {CSRF_HEADER} header"}},
                            status_code=403, headers={"Cache-Control": "no-store"})
    return None


class OpsRoute(APIRoute):
    """Checked before anything else runs, as the admin routes (server/api/admin/security.py)."""

    def get_route_handler(self):
        handler = super().get_route_handler()

        async def guarded(request: Request) -> Response:
            refused = await run_in_threadpool(_check, request)
            if refused is not None:
                return refused
            return await handler(request)

        return guarded


router = APIRouter(prefix="/api/ops", tags=["ops"], route_class=OpsRoute, responses=_ERRORS)


@router.get("/status")
def status(request: Request) -> dict:
    """This node: its id, live trials and session workers (idle, running, starting, spawned, target)."""
    pool = request.app.state.pool
    return {"ok": True, "node_id": request.app.state.node_id,
            "live_trials": len(request.app.state.sessions.live), "idle_workers": pool.idle,
            "workers": pool.running, "workers_starting": pool.starting, "workers_spawned": pool.spawned,
            "idle_target": pool.target_idle()}


@router.get("/timing")
def timing(request: Request) -> dict:
    """Tick lateness on this node since start (or the last reset): p50/p99/max, missed ticks."""
    return request.app.state.sessions.timing.summary()


@router.get("/lobby")
def lobby(request: Request) -> dict:
    """This node's lobby of human partners (issue 29): waiting now, pairs formed, fallbacks to the robot at
    the timeout, waits left by their page; the waits' p50/p95/max [s]."""
    return request.app.state.sessions.lobby.summary()


@router.post("/timing/reset")
def timing_reset(request: Request) -> dict:
    """The figures so far (as `GET /api/ops/timing`), then start counting again."""
    t = request.app.state.sessions.timing
    out = t.summary()
    t.reset()
    return out
