"""Live trials in the server process: which participant drives on which worker, over which socket.

The server process never simulates: it starts a trial on a pooled worker, relays the participant's
keys to it and its frames back, pauses the trial when the socket drops, resumes it when the
participant comes back within the grace period, and otherwise lets the worker store it as aborted.
One live socket per participant: a newer connection replaces an older one.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from dataclasses import dataclass, field

from starlette.websockets import WebSocket, WebSocketState

from server.db import Database, queries
from server.db.models import Participant, Trial
from server.runtime import flow
from server.runtime import messages as m
from server.runtime.pool import WorkerHandle, WorkerPool
from study_protocol.loader import protocol_json
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

log = logging.getLogger("merge_study.sessions")

CLOSE_REPLACED = 4000
CLOSE_INTERNAL = 1011


@dataclass
class LiveTrial:
    participant_id: int
    participant_public_id: str
    trial_id: int
    spec: TrialSpec
    protocol: Protocol
    worker: WorkerHandle
    ws: WebSocket | None = None
    state: str = "countdown"  # countdown / running / paused / ended
    last_frame: dict | None = None
    started_at: float = field(default_factory=time.time)
    lateness_ms: deque = field(default_factory=lambda: deque(maxlen=50))
    spectators: set = field(default_factory=set)
    queue: asyncio.Queue = field(default_factory=asyncio.Queue)
    grace_task: asyncio.Task | None = None
    pump_task: asyncio.Task | None = None
    send_lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    def hello(self, resumed: bool) -> dict:
        p, s = self.protocol, self.spec
        return {
            "type": "hello", "trial_index": s.index, "practice": s.practice,
            "trials_total": p.schedule.practice_trials + p.schedule.trials, "resumed": resumed,
            "road": {"length_m": s.road_length_m, "lanes": p.road.lanes, "lane_width_m": p.road.lane_width_m},
            "car": {"length_m": p.car.length_m, "width_m": p.car.width_m},
            "human": {"colour": p.start.human_colour, "goal_lane": s.human_goal},
            "robot": {"colour": s.robot_colour, "goal_lane": s.robot_goal},
            "tick_s": p.dynamics.dt_s, "view": s.view,
        }


class TickTiming:
    """Lateness of every tick run on this node (actual minus scheduled start), for ops and benchmarks."""

    def __init__(self, tick_s: float = 0.2, keep: int = 200_000):
        self.tick_s = tick_s
        self.samples: deque[float] = deque(maxlen=keep)
        self.count = 0
        self.missed = 0  # ticks that started a whole tick or more late

    def add(self, lateness_ms: float, tick_s: float) -> None:
        self.samples.append(lateness_ms)
        self.count += 1
        if lateness_ms >= tick_s * 1000.0:
            self.missed += 1

    def summary(self) -> dict:
        import numpy as np

        out = {"ticks": self.count, "missed": self.missed}
        if self.samples:
            arr = np.fromiter(self.samples, dtype=float)
            out.update(p50_ms=float(np.percentile(arr, 50)), p99_ms=float(np.percentile(arr, 99)),
                       max_ms=float(arr.max()))
        return out

    def reset(self) -> None:
        self.samples.clear()
        self.count = self.missed = 0


class SessionManager:
    def __init__(self, db: Database, pool: WorkerPool, *, world: str = "sumo"):
        self.db = db
        self.pool = pool
        self.world = world
        self.live: dict[int, LiveTrial] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self.timing = TickTiming()

    def _lock(self, participant_id: int) -> asyncio.Lock:
        return self._locks.setdefault(participant_id, asyncio.Lock())

    # --- database helpers (run in a thread: SQLAlchemy here is synchronous) ---------------------
    def _begin(self, token: str) -> tuple[int, str, int, TrialSpec, Protocol]:
        with self.db.session() as s:
            p = queries.participant_by_token(s, token)
            if p is None:
                raise flow.FlowError(404, "unknown_token", "unknown participant")
            protocol = flow.protocol_of(p)
            trial = flow.begin_trial(s, p, planner_mode=protocol.planner.mode, world=self.world,
                                     safety=protocol.planner.safety)
            if trial.outcome is None:
                queries.log_event(s, p, "connect", trial=trial)
                return p.id, p.public_id, trial.id, flow.current_spec(p), protocol
            # ended but the step did not move (a database from before end_trial): repair it, and
            # commit the repair before refusing the socket
            flow.trial_over(s, p, trial.index, trial.outcome)
            step = p.step
        raise flow.FlowError(409, "wrong_step", f"not driving now: step is {step}", step)

    def _event(self, participant_id: int, kind: str, detail: str = "", trial_id: int | None = None) -> None:
        with self.db.session() as s:
            p = s.get(Participant, participant_id)
            trial = s.get(Trial, trial_id) if trial_id is not None else None
            queries.log_event(s, p, kind, detail, trial=trial)

    def _ended(self, lt: LiveTrial, outcome: str) -> str:
        """The participant's step after the trial: the worker stored the end and moved the step in
        one transaction; if it died first, the end (aborted) and the step are stored here, together."""
        with self.db.session() as s:
            p = s.get(Participant, lt.participant_id)
            trial = s.get(Trial, lt.trial_id)
            if trial.outcome is None:  # the worker died before it could store the end
                flow.end_trial(s, lt.trial_id, None, outcome="aborted", reason="the session worker stopped")
            else:
                flow.trial_over(s, p, trial.index, trial.outcome)  # a no-op unless the step lags
            return p.step

    # --- the socket's side ------------------------------------------------------------------------
    async def attach(self, token: str, participant_id: int, ws: WebSocket) -> LiveTrial:
        """Start the participant's current trial on a worker, or resume the paused one."""
        async with self._lock(participant_id):
            lt = self.live.get(participant_id)
            if lt is not None:
                old = lt.ws
                lt.ws = ws
                if old is not None and old is not ws:
                    await _close(old, CLOSE_REPLACED, "replaced by a newer connection")
                if lt.grace_task is not None:
                    lt.grace_task.cancel()
                    lt.grace_task = None
                await self._send(lt, lt.hello(resumed=True))
                if lt.last_frame is not None:
                    await self._send(lt, {"type": "frame", **lt.last_frame})
                if lt.state == "paused":
                    await self._send(lt, {"type": "paused", "reason": "connection lost",
                                          "grace_s": lt.protocol.trial.grace_period_s})
                    lt.worker.send(m.Resume())
                    lt.state = "countdown"
                    await asyncio.to_thread(self._event, participant_id, "resume", "", lt.trial_id)
                return lt
            pid, public_id, trial_id, spec, protocol = await asyncio.to_thread(self._begin, token)
            worker = await self.pool.acquire()
            lt = LiveTrial(pid, public_id, trial_id, spec, protocol, worker, ws=ws)
            self.live[pid] = lt
            loop = asyncio.get_running_loop()
            worker.on_message = lambda msg: loop.call_soon(lt.queue.put_nowait, msg)
            lt.pump_task = asyncio.create_task(self._pump(lt), name=f"pump-{pid}")
            await self._send(lt, lt.hello(resumed=False))
            worker.send(m.RunTrial(trial_id, protocol_json(protocol), spec, protocol.planner.mode, self.world))
            return lt

    async def keys(self, lt: LiveTrial, keys: m.Keys) -> None:
        lt.worker.send(keys)

    async def detach(self, lt: LiveTrial, ws: WebSocket) -> None:
        """The socket closed: pause the trial and give the participant the grace period."""
        async with self._lock(lt.participant_id):
            if lt.ws is not ws:
                return  # a newer connection took over
            lt.ws = None
            if lt.state == "ended":
                return
            lt.worker.send(m.Pause())
            lt.state = "paused"
            lt.grace_task = asyncio.create_task(self._grace(lt))
        await asyncio.to_thread(self._event, lt.participant_id, "disconnect", "", lt.trial_id)

    async def _grace(self, lt: LiveTrial) -> None:
        await asyncio.sleep(lt.protocol.trial.grace_period_s)
        if lt.state != "ended" and lt.ws is None:
            lt.worker.send(m.Abort("not back within the grace period"))

    # --- the worker's side --------------------------------------------------------------------
    async def _pump(self, lt: LiveTrial) -> None:
        while True:
            msg = await lt.queue.get()
            if isinstance(msg, m.Frame):
                lt.last_frame = msg.data
                lt.lateness_ms.append(msg.lateness_ms)
                if msg.data["tick"] > 0:
                    self.timing.add(msg.lateness_ms, lt.protocol.dynamics.dt_s)
                if msg.data["tick"] > 0 and lt.state == "countdown":
                    lt.state = "running"
                await self._send(lt, {"type": "frame", **msg.data})
            elif isinstance(msg, m.Countdown):
                await self._send(lt, {"type": "countdown", "seconds": msg.seconds})
            elif isinstance(msg, m.TrialEnded):
                await self._finish(lt, msg.outcome, None)
                return
            elif isinstance(msg, m.Failed):
                log.error("trial %s failed in its worker: %s", lt.trial_id, msg.message)
                await self._finish(lt, "aborted", msg.message)
                return

    async def _finish(self, lt: LiveTrial, outcome: str, failure: str | None) -> None:
        lt.state = "ended"
        if lt.grace_task is not None:
            lt.grace_task.cancel()
        try:
            next_step = await asyncio.to_thread(self._ended, lt, outcome)
        except Exception:
            log.exception("could not store the end of trial %s", lt.trial_id)
            next_step = None
        async with self._lock(lt.participant_id):
            self.live.pop(lt.participant_id, None)
            self.pool.release(lt.worker)
            ws, lt.ws = lt.ws, None
        if ws is not None:
            if failure is None and outcome != "aborted":
                await _send(ws, lt.send_lock, {"type": "trial_end", "outcome": outcome, "next_step": next_step})
                await _close(ws, 1000, "trial over")
            else:
                await _send(ws, lt.send_lock, {"type": "error", "code": "internal",
                                               "message": "the drive could not continue; it has been stopped"})
                await _close(ws, CLOSE_INTERNAL, "internal error")
        for spectator in list(lt.spectators):
            await _close(spectator, 1000, "trial over")

    async def _send(self, lt: LiveTrial, msg: dict) -> None:
        if lt.ws is not None:
            await _send(lt.ws, lt.send_lock, msg)
        for spectator in list(lt.spectators):
            if not await _send(spectator, None, msg):
                lt.spectators.discard(spectator)

    async def close(self) -> None:
        for lt in list(self.live.values()):
            if lt.pump_task is not None:
                lt.pump_task.cancel()
            if lt.grace_task is not None:
                lt.grace_task.cancel()


async def _send(ws: WebSocket, lock: asyncio.Lock | None, msg: dict) -> bool:
    if ws.application_state != WebSocketState.CONNECTED or ws.client_state != WebSocketState.CONNECTED:
        return False
    try:
        if lock is None:
            await ws.send_json(msg)
        else:
            async with lock:
                await ws.send_json(msg)
        return True
    except Exception:  # the peer went away mid-send; detach() handles the rest
        return False


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    if ws.application_state == WebSocketState.DISCONNECTED:
        return
    try:
        await ws.close(code=code, reason=reason)
    except Exception:
        pass
