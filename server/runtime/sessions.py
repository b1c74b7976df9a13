"""Live trials in the server process: which participant drives on which worker, over which socket.

The server process never simulates: it starts a trial on a pooled worker, relays the participant's
keys to it and its frames back, pauses the trial when the socket drops, resumes it when the
participant comes back within the grace period, and otherwise lets the worker store it as aborted.
One live socket per participant: a newer connection replaces an older one.

Several nodes on one PostgreSQL (``shared``, server/runtime/nodes.py): each trial records the node
that runs it, this node's drives are listed in ``live_sessions`` for the others, and spectators of
other nodes are fed over the bus (server/runtime/bus.py): `remote_watchers` on the running side,
`remote_spectators` on the watching side. A participant whose open trial belongs to a node that is
alive is told to try again (close 1013); one whose node is dead has that trial stored aborted here and
drives the next one.

Human partners (issue 29): a participant at a human-partner trial waits in this node's lobby
(server/runtime/lobby.py, `lobby`) until another participant of the study arrives at one; the pair's
drive runs on ONE worker (RunTrial.pair): the one who waited drives the "human" car and owns the worker,
the arrival the "robot" car by its keys (Keys.partner), each with a LiveTrial of its own (`pair` links
them), each seeing their own car as "you" (the second's hello and frames mirrored: `mirror_frame`). A
participant still alone after `[pairing] timeout_s` drives with the robot ("fallback"). A pair member's
dropped socket pauses the drive for `[pairing] partner_grace_s`; then, by `on_partner_lost`, the robot
planner takes their car over (TakeOver) and the other drives on, or the drive is stored aborted.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections import deque
from dataclasses import dataclass, field, replace

from sqlalchemy import delete, select
from starlette.websockets import WebSocket, WebSocketState

from server.db import Database, queries
from server.db.inputlog import MAX_KEY_EVENTS_PER_TRIAL
from server.db.models import KeyEvent, LiveSession, Node, Participant, Trial, heartbeat_fresh, utcnow
from server.runtime import flow
from server.runtime import messages as m
from server.runtime.keys import keys_label
from server.runtime.lobby import LOBBY_EVERY_S, Lobby
from server.runtime.pool import WorkerHandle, WorkerPool
from server.runtime.worker import live_budget_s
from study_protocol.loader import protocol_json
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

log = logging.getLogger("merge_study.sessions")

CLOSE_REPLACED = 4000
CLOSE_INTERNAL = 1011
CLOSE_WITHDRAWN = 4411  # the participant withdrew (or the experimenter deleted their data) during the drive
STOP_WAIT_S = 15.0  # how long `stop` waits for the worker to store the stopped trial
# the tick is split into this many phases; each drive of the node takes the least used one
PHASE_SLOTS = 20
LIVE_ELSEWHERE = "live_elsewhere"  # FlowError code: the trial runs on another live node
LEAVING = "leaving"  # FlowError code: the participant's withdrawal (or deletion) is being stored: try again


@dataclass
class LiveTrial:
    participant_id: int
    participant_public_id: str
    trial_id: int
    spec: TrialSpec
    protocol: Protocol
    worker: WorkerHandle | None  # None while in the lobby (state "lobby")
    ws: WebSocket | None = None
    state: str = "countdown"  # lobby / countdown / running / paused / ended
    last_frame: dict | None = None
    last_estimate: dict | None = None  # the spectators' estimate of the last frame (never the participant's)
    started_at: float = field(default_factory=time.time)
    lateness_ms: deque = field(default_factory=lambda: deque(maxlen=50))
    spectators: set = field(default_factory=set)
    queue: asyncio.Queue = field(default_factory=asyncio.Queue)
    grace_task: asyncio.Task | None = None
    pump_task: asyncio.Task | None = None
    send_lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    stop_close: tuple[int, str] | None = None  # the close code and reason of a stop (withdrawal)
    remote_watchers: dict = field(default_factory=dict)  # node id -> monotonic time its watch lapses
    phase_slot: int = 0  # which of the node's PHASE_SLOTS this drive's ticks fall in
    store_backlog: int = 0  # the worker's ticks not stored yet, as of its last frame (server/runtime/nodes.py)
    key_events: list = field(default_factory=list)  # the raw input log not stored yet (KeyEvent rows' values)
    key_seq: int = 0  # the next key event's number within the trial (numbered on arrival)
    # the page's `input` message (issue 28): "keyboard" or "gamepad" (sticky: once a gamepad drove, the
    # trial stays "gamepad") and the mapping's JSON; None until the page says (bots, older pages)
    input_device: str | None = None
    input_mapping: str | None = None
    # human partners (issue 29): the study (the lobby pairs within it), when the lobby was entered, the task
    # that tells the page how long it waits and falls back at the timeout; in a pair's drive the car this
    # participant drives ("human": the one who waited, owner of the worker; "robot": the arrival), the other
    # participant's LiveTrial, and whether this one left the drive (their car driven by the robot since)
    study_id: int = 0
    lobby_since: float = 0.0
    lobby_task: asyncio.Task | None = None
    role: str = "human"
    pair: LiveTrial | None = field(default=None, repr=False, compare=False)
    left: bool = False
    held_keys: str = ""  # the keys this participant's page holds now ("up+left"), for a pair's spectators
    # the keys that drove each car at the last frame's tick, from this side (the worker's per-tick sample)
    tick_keys: dict | None = None

    @property
    def owns_worker(self) -> bool:
        return self.role == "human"

    def hello(self, resumed: bool) -> dict:
        p, s = self.protocol, self.spec
        partner = {} if self.pair is None else {"partner": "human"}  # a pair's drive: the other car is a person
        return {**partner,
            "type": "hello", "trial_index": s.index, "practice": s.practice,
            "trials_total": p.schedule.practice_trials + p.schedule.trials, "resumed": resumed,
            "road": {"length_m": s.road_length_m, "lanes": p.road.lanes, "lane_width_m": p.road.lane_width_m},
            "car": {"length_m": p.car.length_m, "width_m": p.car.width_m},
            "human": {"colour": p.start.human_colour, "goal_lane": s.human_goal},
            "robot": {"colour": s.robot_colour, "goal_lane": s.robot_goal},
            "tick_s": p.dynamics.dt_s, "view": s.view,
            "view_options": {**p.view.first_person.model_dump(), "sound": p.view.sound},
        }

    def spectators_only(self) -> dict | None:
        """What the spectators' copy of the last frame adds to the participant's: its estimate; in a pair's
        drive, the keys that drove each car at that frame's tick, from this side ("human": this participant's
        car; None: the robot drives it), as stored with the tick (before the first frame: the keys each
        page holds)."""
        extra = {} if self.last_estimate is None else {"estimate": self.last_estimate}
        if self.pair is not None:
            extra["keys"] = self.tick_keys if self.tick_keys is not None else {
                "human": None if self.left else self.held_keys,
                "robot": None if self.pair.left else self.pair.held_keys}
        return extra or None

    def mirror_frame(self, data: dict) -> dict:
        """The second participant's copy of a pair's frame (they drive the "robot" car): the cars swapped,
        the other car's indicator toward its goal lane (as the robot's blinks), the distance from their car."""
        own, other = data.get("robot"), data.get("human")
        goal = self.spec.robot_goal  # the other (first participant's) car's goal, from this side
        signal = None if other is None or other["lane"] == goal else ("left" if goal > (other["lane"] or 0)
                                                                          else "right")
        distance = 0.0 if own is None else max(self.spec.road_length_m - own["y"], 0.0)
        return {**data, "human": own, "robot": other, "robot_signal": signal, "distance_to_end_m": round(distance, 2)}

    def spectator_catch_up(self) -> list[dict]:
        """What a spectator who starts watching gets first: the hello, the last frame as the
        spectators got it (with its estimate) and, in a pause, the pause."""
        out = [self.hello(resumed=False)]
        if self.last_frame is not None:
            out.append({"type": "frame", **self.last_frame, **(self.spectators_only() or {})})
        if self.state == "paused":
            out.append({"type": "paused", "reason": "connection lost", "grace_s": self.protocol.trial.grace_period_s})
        return out


class _PartnerSide:
    """The second participant's handle on a pair's worker (issue 29): their keys drive the "robot" car
    (Keys with partner=True); everything else goes to the worker as it is."""

    def __init__(self, worker: WorkerHandle):
        self.worker = worker

    def send(self, msg) -> None:
        self.worker.send(replace(msg, partner=True) if isinstance(msg, m.Keys) else msg)

    def __getattr__(self, name: str):
        return getattr(self.worker, name)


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
    def __init__(self, db: Database, pool: WorkerPool, *, world: str = "sumo", node_id: str | None = None,
                 shared: bool = False, expiry_s: float = 10.0):
        self.db = db
        self.pool = pool
        self.world = world
        self.node_id = node_id
        self.shared = shared  # several nodes on this database (PostgreSQL)
        self.expiry_s = expiry_s
        self.bus = None  # server/runtime/bus.NodeBus when shared
        self.live: dict[int, LiveTrial] = {}
        self._locks: dict[int, asyncio.Lock] = {}
        self.timing = TickTiming()
        self.remote_spectators: dict[str, set[asyncio.Queue]] = {}  # public id -> queues of local sockets
        self._leaving: set[int] = set()  # participants whose withdrawal or deletion is being stored (`leaving`)
        self.lobby = Lobby()  # human partners (issue 29): who waits for a partner on this node
        self._lobby_lock = asyncio.Lock()  # taken after a participant's lock, never before

    def _lock(self, participant_id: int) -> asyncio.Lock:
        return self._locks.setdefault(participant_id, asyncio.Lock())

    # --- database helpers (run in a thread: SQLAlchemy here is synchronous) ---------------------
    def _begin(self, token: str) -> tuple[int, str, int, TrialSpec, Protocol]:
        """(participant id, public id, trial id, spec, protocol) of the participant's current trial."""
        return self._begin_drive(token)[:5]

    def _begin_drive(self, token: str) -> tuple[int, str, int, TrialSpec, Protocol, int, bool]:
        """`_begin`, with the study id and whether to enter the lobby (a human-partner trial not yet paired
        nor fallen back)."""
        lost_pair = None
        with self.db.session() as s:
            p = queries.participant_by_token(s, token)
            if p is None:
                raise flow.FlowError(404, "unknown_token", "unknown participant")
            protocol = flow.protocol_of(p)
            spec = flow.current_spec(p)  # the worker seeds the robot's tie-breaking with the trial's seed
            trial = flow.begin_trial(s, p, planner_mode=protocol.planner.mode, world=self.world,
                                     safety=protocol.planner.safety, tiebreak_seed=spec.seed,
                                     planner_budget_s=live_budget_s(protocol), node_id=self.node_id)
            if trial.outcome is None and trial.node_id != self.node_id:
                trial = self._take_over(s, p, trial, protocol)
            if trial is not None and trial.outcome is None and (trial.partner_participant_id is not None
                                                                or trial.drive_trial_id is not None):
                # a pair's drive that no live pair of this node holds (a restart): it cannot go on
                drive_id = trial.drive_trial_id if trial.drive_trial_id is not None else trial.id
                flow.end_trial(s, drive_id, None, outcome="aborted", reason="the pair's drive was lost")
                lost_pair = p.step  # committed when the block ends, then refused
            elif trial is not None and trial.outcome is None:
                queries.log_event(s, p, "connect", trial=trial)
                if self.shared:
                    s.execute(delete(LiveSession).where(LiveSession.participant_id == p.id))
                    s.add(LiveSession(participant_id=p.id, node_id=self.node_id, trial_id=trial.id,
                                      public_id=p.public_id, state="countdown", connected=True, spectators=0,
                                      lateness_samples=0, started_at=utcnow(), updated_at=utcnow()))
                spec = flow.current_spec(p)
                lobby = spec.partner == "human" and trial.partner == "human"  # not yet paired nor fallen back
                return p.id, p.public_id, trial.id, spec, protocol, p.study_id, lobby
            # ended but the step did not move (a database from before end_trial): repair it, and
            # commit the repair (or a dead node's trial stored aborted) before refusing the socket
            elif trial is not None:
                flow.trial_over(s, p, trial.index, trial.outcome)
            step = p.step
        if lost_pair is not None:
            raise flow.FlowError(409, "wrong_step", "the drive with your partner was lost: go on", lost_pair)
        raise flow.FlowError(409, "wrong_step", f"not driving now: step is {step}", step)

    def _take_over(self, s, p: Participant, trial: Trial, protocol: Protocol) -> Trial | None:
        """The participant's open trial was started by another node (or by none). If that node is alive
        the drive is its: refuse (the page tries again; the proxy sends it there while the node lives).
        If it is dead, store the trial aborted now, as the sweep would, and begin the next one here
        (None: the participant has no trial left)."""
        if trial.node_id is None or not self.shared:
            trial.node_id = self.node_id  # an unclaimed open trial (from before nodes): this node runs it
            return trial
        alive = s.scalar(select(Node.id).where(Node.id == trial.node_id, heartbeat_fresh(self.expiry_s)))
        if alive is not None:
            raise flow.FlowError(409, LIVE_ELSEWHERE, "this drive is running on another server node: try again")
        flow.end_trial(s, trial.id, None, outcome="aborted", reason=f"server node {trial.node_id} stopped")
        if p.step != flow.TRIAL:
            return None
        return flow.begin_trial(s, p, planner_mode=protocol.planner.mode, world=self.world,
                                safety=protocol.planner.safety, tiebreak_seed=flow.current_spec(p).seed,
                                planner_budget_s=live_budget_s(protocol), node_id=self.node_id)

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
            if trial is None:  # a pair's second participant withdrew and their data were deleted meanwhile
                return None if p is None else p.step
            if trial.outcome is None:  # the worker died before it could store the end
                drive_id = trial.drive_trial_id if trial.drive_trial_id is not None else lt.trial_id
                flow.end_trial(s, drive_id, None, outcome="aborted", reason="the session worker stopped")
                s.refresh(trial)
            else:
                flow.trial_over(s, p, trial.index, trial.outcome, left=trial.left_tick is not None)  # a no-op
                # unless the step lags
            if lt.left or trial.left_tick is not None:  # left a pair's drive: no questions on it
                flow.left_drive(s, p, trial)
            if self.shared:
                s.execute(delete(LiveSession).where(LiveSession.participant_id == lt.participant_id,
                                                    LiveSession.trial_id == lt.trial_id))
            _store_key_events(s, lt)
            _store_input_device(trial, lt)
            return p.step

    def _flush_key_events(self, lt: LiveTrial) -> None:
        """Store the input log received so far (the socket dropped: the drive pauses)."""
        with self.db.session() as s:
            _store_key_events(s, lt)
            trial = s.get(Trial, lt.trial_id)
            if trial is not None:
                _store_input_device(trial, lt)

    def _phase_slot(self) -> int:
        """The phase slot with the fewest live drives (the lowest of equals): drives that start
        together (a burst of arrivals, a study's first minute) still tick at spread-out instants, so
        the node's cores get their planner calls one after another instead of all at once."""
        counts = [0] * PHASE_SLOTS
        for lt in self.live.values():
            counts[lt.phase_slot % PHASE_SLOTS] += 1
        return min(range(PHASE_SLOTS), key=lambda i: (counts[i], i))

    # --- the socket's side ------------------------------------------------------------------------
    async def attach(self, token: str, participant_id: int, ws: WebSocket) -> LiveTrial:
        """Start the participant's current trial on a worker, or resume the paused one; at a human-partner
        trial, enter the lobby (or pair with the participant waiting there)."""
        async with self._lock(participant_id):
            lt = self.live.get(participant_id)
            if lt is not None:
                if lt.left:  # the pair's drive goes on without them; their next trial once it ends
                    raise flow.FlowError(409, LIVE_ELSEWHERE, "your partner's drive goes on without you: try again "
                                         "in a moment")
                old = lt.ws
                lt.ws = ws
                if old is not None and old is not ws:
                    await _close(old, CLOSE_REPLACED, "replaced by a newer connection")
                if lt.grace_task is not None:
                    lt.grace_task.cancel()
                    lt.grace_task = None
                await self._send(lt, lt.hello(resumed=True))
                if lt.last_frame is not None:  # the spectators' copy keeps its estimate, as in _pump
                    await self._send(lt, {"type": "frame", **lt.last_frame}, spectators_only=lt.spectators_only())
                if lt.state == "paused":
                    partner_away = lt.pair is not None and lt.pair.ws is None and not lt.pair.left
                    await self._send(lt, {"type": "paused", "reason": "partner connection lost" if partner_away
                                          else "connection lost", "grace_s": self._grace_s(lt)})
                    if not partner_away:
                        lt.worker.send(m.Resume())
                        lt.state = "countdown"
                        if lt.pair is not None and not lt.pair.left:
                            lt.pair.state = "countdown"
                    await asyncio.to_thread(self._event, participant_id, "resume", "", lt.trial_id)
                return lt
            async with self._lobby_lock:
                waiting = self.lobby.waiting.get(participant_id)
                if waiting is not None:  # a second socket while waiting: it takes over, the wait goes on
                    old, waiting.ws = waiting.ws, ws
                    if old is not None and old is not ws:
                        await _close(old, CLOSE_REPLACED, "replaced by a newer connection")
                    await self._send(waiting, self.lobby.status(waiting))
                    return waiting
            if participant_id in self._leaving:  # no new drive between the stop and the withdrawal's commit
                raise flow.FlowError(409, LEAVING, "you are leaving the study: try again in a moment")
            begun = await asyncio.to_thread(self._begin_drive, token)
            pid, public_id, trial_id, spec, protocol, study_id, lobby = begun
            if lobby:
                lt = LiveTrial(pid, public_id, trial_id, spec, protocol, None, ws=ws, state="lobby",
                               study_id=study_id, lobby_since=time.monotonic())
                return await self._enter_lobby(lt)
            worker = await self.pool.acquire()
            lt = LiveTrial(pid, public_id, trial_id, spec, protocol, worker, ws=ws, phase_slot=self._phase_slot())
            self._start(lt)
            await self._send(lt, lt.hello(resumed=False))
            self._run(lt)
            return lt

    def _start(self, lt: LiveTrial) -> None:
        """Register a live trial that has its worker and pump the worker's messages to it."""
        self.live[lt.participant_id] = lt
        loop = asyncio.get_running_loop()
        lt.worker.on_message = lambda msg: loop.call_soon(lt.queue.put_nowait, msg)
        lt.pump_task = asyncio.create_task(self._pump(lt), name=f"pump-{lt.participant_id}")

    def _run(self, lt: LiveTrial, pair: bool = False) -> None:
        protocol = lt.protocol
        phase_s = lt.phase_slot * protocol.dynamics.dt_s / PHASE_SLOTS
        lt.worker.send(m.RunTrial(lt.trial_id, protocol_json(protocol), lt.spec, protocol.planner.mode, self.world,
                                  phase_s=phase_s, pair=pair))

    def _grace_s(self, lt: LiveTrial) -> float:
        """How long a dropped socket is waited for: the trial's grace period, in a pair's drive the pairing's."""
        if lt.pair is None:
            return lt.protocol.trial.grace_period_s
        return lt.protocol.pairing_settings.partner_grace_s

    # --- the lobby (issue 29) -------------------------------------------------------------------
    async def _enter_lobby(self, lt: LiveTrial) -> LiveTrial:
        """Wait for a partner, or pair `lt` with the participant of its study who waits longest (under
        `lt`'s lock). The pair's drive starts under the lobby's lock, so the one who waited cannot leave
        the lobby half paired."""
        async with self._lobby_lock:
            host = self.lobby.partner_for(lt)
            if host is None:
                self.lobby.add(lt)
                lt.lobby_task = asyncio.create_task(self._wait_in_lobby(lt), name=f"lobby-{lt.participant_id}")
                await self._send(lt, self.lobby.status(lt))
                return lt
            worker = await self.pool.acquire()  # PoolFull: the arrival is refused (busy), the host waits on
            self.lobby.remove(host.participant_id)
            if host.lobby_task is not None:
                host.lobby_task.cancel()
                host.lobby_task = None
            now = time.monotonic()
            waits = (now - host.lobby_since, now - lt.lobby_since)
            try:
                await asyncio.to_thread(self._pair_rows, host.trial_id, lt.trial_id, *waits)
            except Exception:
                self.pool.release(worker)
                self.lobby.add(host)
                host.lobby_task = asyncio.create_task(self._wait_in_lobby(host), name=f"lobby-{host.participant_id}")
                raise
            self.lobby.paired += 1
            self.lobby.waits.extend(waits)
            hs = host.spec
            lt.spec = replace(hs, index=lt.spec.index, practice=lt.spec.practice, view=lt.spec.view,
                              human_lane=hs.robot_lane, robot_lane=hs.human_lane,
                              human_speed_mps=hs.robot_speed_mps, robot_speed_mps=hs.human_speed_mps)
            slot = self._phase_slot()
            for one, role, handle in ((host, "human", worker), (lt, "robot", _PartnerSide(worker))):
                one.worker, one.role, one.state, one.phase_slot = handle, role, "countdown", slot
            host.pair, lt.pair = lt, host
            self.live[lt.participant_id] = lt
            self._start(host)
            await self._send(host, host.hello(resumed=False))
            await self._send(lt, lt.hello(resumed=False))
            self._run(host, pair=True)
        for one in (host, lt):
            await asyncio.to_thread(self._event, one.participant_id, "paired",
                                    f"partner {one.pair.participant_public_id}", one.trial_id)
        return lt

    def _pair_rows(self, host_trial_id: int, guest_trial_id: int, host_wait_s: float, guest_wait_s: float) -> None:
        with self.db.session() as s:
            queries.pair_trials(s, host_trial_id, guest_trial_id, host_wait_s=host_wait_s, guest_wait_s=guest_wait_s)

    def _fall_back_row(self, trial_id: int, wait_s: float) -> None:
        with self.db.session() as s:
            queries.fall_back(s, trial_id, wait_s)

    async def _wait_in_lobby(self, lt: LiveTrial) -> None:
        """Tell the waiting page how long it has waited, every LOBBY_EVERY_S; at the timeout, fall back."""
        timeout = lt.protocol.pairing_settings.timeout_s
        try:
            while True:
                left = lt.lobby_since + timeout - time.monotonic()
                if left <= 0:
                    break
                await asyncio.sleep(min(LOBBY_EVERY_S, left))
                if time.monotonic() < lt.lobby_since + timeout:
                    await self._send(lt, self.lobby.status(lt))
            await self._fall_back(lt)
        except asyncio.CancelledError:
            return
        except Exception:
            log.exception("the lobby could not start the fallback of trial %s", lt.trial_id)
            if lt.ws is not None:
                await _send(lt.ws, lt.send_lock, {"type": "error", "code": "internal",
                                                  "message": "the drive could not start; the page tries again"})
                await _close(lt.ws, CLOSE_INTERNAL, "internal error")

    async def _fall_back(self, lt: LiveTrial) -> None:
        """No partner within the timeout: the trial is driven with the robot, as any robot trial."""
        async with self._lock(lt.participant_id):
            async with self._lobby_lock:
                if self.lobby.waiting.get(lt.participant_id) is not lt:
                    return  # paired, or gone, meanwhile
                self.lobby.remove(lt.participant_id)
            lt.lobby_task = None
            wait = time.monotonic() - lt.lobby_since
            await asyncio.to_thread(self._fall_back_row, lt.trial_id, wait)
            self.lobby.fallbacks += 1
            self.lobby.waits.append(wait)
            await asyncio.to_thread(self._event, lt.participant_id, "fallback",
                                    f"no partner within {lt.protocol.pairing_settings.timeout_s:g} s", lt.trial_id)
            await self._send(lt, {"type": "partner", "kind": "robot", "reason": "timeout"})
            try:
                worker = await self.pool.acquire()
            except Exception:  # busy: the page comes back and drives the fallen-back trial with the robot
                lt.state = "ended"
                if lt.ws is not None:
                    await _send(lt.ws, lt.send_lock, {"type": "error", "code": "busy", "message":
                                                      "the server is busy: the page tries again in a moment"})
                    await _close(lt.ws, 1013, "busy")
                return
            lt.worker, lt.state, lt.phase_slot = worker, "countdown", self._phase_slot()
            self._start(lt)
            await self._send(lt, lt.hello(resumed=False))
            self._run(lt)

    async def keys(self, lt: LiveTrial, keys: m.Keys, events=(), time_origin_ms: float | None = None) -> None:
        """Pass the participant's keys to the trial's worker, while the trial runs: once it has ended
        the worker is back in the pool and may drive another participant's trial, so late keys (a page
        that sent them before it read the trial's end) are dropped. The key events that came with them
        (the raw input log) are kept with the tick relayed last and the server's clock, and stored
        when the drive ends or its socket drops."""
        if lt.state in ("ended", "lobby"):
            return
        lt.held_keys = keys_label(keys.as_dict())
        lt.worker.send(keys)  # the second participant of a pair: their handle marks them (_PartnerSide)
        if events:
            now = time.time()
            frame = lt.last_frame or {}
            for e in events:
                if lt.key_seq >= MAX_KEY_EVENTS_PER_TRIAL:
                    break  # a page gone wrong: the drive goes on, its log stops
                lt.key_seq += 1
                lt.key_events.append({
                    "trial_id": lt.trial_id, "seq": lt.key_seq - 1, "key": e.key, "down": e.down,
                    "client_t_ms": float(e.t_ms), "time_origin_ms": float(time_origin_ms), "received_at_s": now,
                    "server_tick": frame.get("tick"), "tick_sent_at_s": frame.get("sent_at"),
                    "drive_state": lt.state})

    def input_device(self, lt: LiveTrial, msg) -> None:
        """The page's input device and mapping (an `InputMsg`), kept with the live trial and stored with
        it at its end (or when the socket drops). "gamepad" once said stays: any gamepad input drove it."""
        if lt.state == "ended":
            return
        mapping = None if msg.mapping is None else json.dumps(msg.mapping.model_dump(), sort_keys=True,
                                                               separators=(",", ":"))
        if msg.device == "gamepad":
            lt.input_device, lt.input_mapping = "gamepad", mapping
        elif lt.input_device != "gamepad":
            lt.input_device, lt.input_mapping = "keyboard", mapping

    async def pong(self, lt: LiveTrial, ws: WebSocket, ping_id: int) -> None:
        """Answer the page's round-trip probe on its own socket (never to spectators)."""
        await _send(ws, lt.send_lock, {"type": "pong", "id": ping_id, "server_time": time.time()})

    async def detach(self, lt: LiveTrial, ws: WebSocket) -> None:
        """The socket closed: pause the trial and give the participant the grace period."""
        async with self._lock(lt.participant_id):
            if lt.ws is not ws:
                return  # a newer connection took over
            lt.ws = None
            async with self._lobby_lock:
                if self.lobby.waiting.get(lt.participant_id) is lt:  # left the lobby: the trial waits for them
                    self.lobby.remove(lt.participant_id)
                    self.lobby.left += 1
                    if lt.lobby_task is not None:
                        lt.lobby_task.cancel()
                    lt.state = "ended"
                    return
            if lt.state in ("ended", "lobby") or lt.worker is None or lt.left:
                return
            lt.worker.send(m.Pause())
            lt.state = "paused"
            if lt.pair is not None and not lt.pair.left:
                lt.pair.state = "paused"
                await self._send(lt.pair, {"type": "paused", "reason": "partner connection lost",
                                           "grace_s": self._grace_s(lt)})
            lt.grace_task = asyncio.create_task(self._grace(lt))
        await asyncio.to_thread(self._event, lt.participant_id, "disconnect", "", lt.trial_id)
        try:
            await asyncio.to_thread(self._flush_key_events, lt)
        except Exception:  # kept in memory: the trial's end stores them
            log.exception("could not store the key events of trial %s", lt.trial_id)

    @contextlib.asynccontextmanager
    async def leaving(self, participant_id: int):
        """While the participant's withdrawal (or the deletion of their data) is stopped and stored: no new
        drive begins for them (`attach` answers "try again"). Without it, a page told that the stopped
        trial ended could open the next trial before the withdrawal's commit, and drive it to the end."""
        self._leaving.add(participant_id)
        try:
            yield
        finally:
            self._leaving.discard(participant_id)

    async def stop(self, participant_id: int, reason: str) -> bool:
        """Stop the participant's running trial for good (a withdrawal, a deletion): the worker
        stores it as aborted with `reason`, and the socket closes with CLOSE_WITHDRAWN. Returns
        whether the trial was stored before STOP_WAIT_S (False: nothing was running, or the worker
        did not answer in time)."""
        # The participant's lock: a socket being attached (its trial begun, a worker being acquired) has
        # registered its trial before this looks, so the stop reaches it instead of missing it.
        async with self._lock(participant_id):
            lt = self.live.get(participant_id)
            if lt is None:
                async with self._lobby_lock:  # waiting for a partner: out of the lobby, the socket closed
                    waiting = self.lobby.remove(participant_id)
                if waiting is not None:
                    if waiting.lobby_task is not None:
                        waiting.lobby_task.cancel()
                    waiting.state = "ended"
                    if waiting.ws is not None:
                        await _send(waiting.ws, waiting.send_lock, {"type": "error", "code": "withdrawn",
                                                                    "message": "you have left the study"})
                        await _close(waiting.ws, CLOSE_WITHDRAWN, "withdrawn")
                return False
            if lt.left:
                return True
            lt.stop_close = (CLOSE_WITHDRAWN, "withdrawn")
            if lt.grace_task is not None:
                lt.grace_task.cancel()
            if (lt.pair is not None and lt.role == "robot" and not lt.pair.left
                    and lt.protocol.pairing_settings.on_partner_lost == "robot"):
                # the second participant withdrew: the robot drives their car, the first drives on
                await self._partner_lost(lt, reason)
                ws, lt.ws = lt.ws, None
                if ws is not None:
                    await _send(ws, lt.send_lock, {"type": "error", "code": "withdrawn",
                                                   "message": "the drive was stopped: you have left the study"})
                    await _close(ws, *lt.stop_close)
                return True
            if lt.pair is not None and not lt.pair.left:
                await self._send(lt.pair, {"type": "partner_left", "then": "abort"})
            lt.worker.send(m.Abort(reason))
        try:  # not under the lock: the trial's end takes it
            await asyncio.wait_for(lt.ended.wait(), STOP_WAIT_S)
        except TimeoutError:
            log.error("trial %s: the worker did not store the stop within %.0f s", lt.trial_id, STOP_WAIT_S)
            return False
        return True

    async def _grace(self, lt: LiveTrial) -> None:
        await asyncio.sleep(self._grace_s(lt))
        if lt.state != "ended" and lt.ws is None:
            if lt.pair is not None:
                async with self._lock(lt.participant_id):
                    if lt.ws is None and lt.state != "ended" and not lt.left:
                        await self._partner_lost(lt, "not back within the grace period")
                return
            lt.worker.send(m.Abort("not back within the grace period"))

    async def _partner_lost(self, lt: LiveTrial, reason: str) -> None:
        """`lt`'s participant left a pair's drive (gone past the grace period, or withdrew): by the
        protocol's on_partner_lost, the robot planner takes their car over and the other drives on (the
        drive resumes if the other is connected), or the drive is stored aborted. Both left: aborted."""
        partner = lt.pair
        if lt.protocol.pairing_settings.on_partner_lost == "abort" or partner.left:
            if not partner.left:
                await self._send(partner, {"type": "partner_left", "then": "abort"})
            lt.worker.send(m.Abort(f"a participant of the pair left: {reason}"))
            return
        lt.left = True
        lt.worker.send(m.TakeOver(lt.role))
        await asyncio.to_thread(self._event, lt.participant_id, "left_drive", reason, lt.trial_id)
        await self._send(partner, {"type": "partner_left", "then": "robot"})
        if partner.ws is not None and lt.state == "paused":
            lt.worker.send(m.Resume())
            lt.state = partner.state = "countdown"

    def _took_over(self, lt: LiveTrial, car: str, tick: int) -> None:
        """Store the tick from which the robot drove `car` of the pair's drive (`lt`: its first participant)."""
        gone, stayed = (lt, lt.pair) if car == "human" else (lt.pair, lt)
        with self.db.session() as s:
            for one, column in ((gone, "left_tick"), (stayed, "partner_left_tick")):
                row = s.get(Trial, one.trial_id)
                if row is not None:  # None: a withdrawn participant's data deleted meanwhile
                    setattr(row, column, int(tick))

    # --- the worker's side --------------------------------------------------------------------
    async def _pump(self, lt: LiveTrial) -> None:
        while True:
            msg = await lt.queue.get()
            if isinstance(msg, m.TookOver):
                try:
                    await asyncio.to_thread(self._took_over, lt, msg.car, msg.tick)
                except Exception:
                    log.exception("could not store the takeover of trial %s", lt.trial_id)
                continue
            if isinstance(msg, m.Frame) and lt.pair is not None:  # a pair's drive: the second's copy first
                guest = lt.pair
                guest.last_frame = guest.mirror_frame(msg.data)
                if msg.keys is not None:
                    lt.tick_keys = msg.keys
                    guest.tick_keys = {"human": msg.keys["robot"], "robot": msg.keys["human"]}
                if msg.data["tick"] > 0 and guest.state == "countdown":
                    guest.state = "running"
                if not guest.left:
                    await self._send(guest, {"type": "frame", **guest.last_frame},
                                     spectators_only=guest.spectators_only())
            elif isinstance(msg, m.Countdown) and lt.pair is not None and not lt.pair.left:
                await self._send(lt.pair, {"type": "countdown", "seconds": msg.seconds})
            elif isinstance(msg, m.TrialEnded | m.Failed) and lt.pair is not None:
                guest = lt.pair
                failure = msg.message if isinstance(msg, m.Failed) else None
                outcome = msg.outcome if isinstance(msg, m.TrialEnded) else "aborted"
                await self._finish(lt, outcome, failure)
                await self._finish(guest, outcome, failure)
                return
            if isinstance(msg, m.Frame):
                lt.last_frame, lt.last_estimate = msg.data, msg.estimate
                lt.lateness_ms.append(msg.lateness_ms)
                lt.store_backlog = msg.store_backlog
                if msg.data["tick"] > 0:
                    self.timing.add(msg.lateness_ms, lt.protocol.dynamics.dt_s)
                if msg.data["tick"] > 0 and lt.state == "countdown":
                    lt.state = "running"
                await self._send(lt, {"type": "frame", **msg.data}, spectators_only=lt.spectators_only())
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
            if lt.owns_worker:
                self.pool.release(lt.worker)
            ws, lt.ws = lt.ws, None
        if ws is not None:
            if lt.pair is not None and failure is None and lt.stop_close is None:
                # a pair's drive: its end, aborted too (the partner left), as trial_end with the next step
                await _send(ws, lt.send_lock, {"type": "trial_end", "outcome": outcome, "next_step": next_step})
                await _close(ws, 1000, "trial over")
            elif lt.stop_close is not None:
                await _send(ws, lt.send_lock, {"type": "error", "code": "withdrawn",
                                               "message": "the drive was stopped: you have left the study"})
                await _close(ws, *lt.stop_close)
            elif failure is None and outcome != "aborted":
                await _send(ws, lt.send_lock, {"type": "trial_end", "outcome": outcome, "next_step": next_step})
                await _close(ws, 1000, "trial over")
            else:
                await _send(ws, lt.send_lock, {"type": "error", "code": "internal",
                                               "message": "the drive could not continue; it has been stopped"})
                await _close(ws, CLOSE_INTERNAL, "internal error")
        for spectator in list(lt.spectators):
            await _close(spectator, 1000, "trial over")
        lt.ended.set()
        for node in list(lt.remote_watchers):
            await self.bus.send(node, {"kind": "end", "pid": lt.participant_public_id})
        lt.remote_watchers.clear()

    async def _send(self, lt: LiveTrial, msg: dict, spectators_only: dict | None = None) -> None:
        """`msg` to the participant and the spectators; `spectators_only` adds fields the participant
        never sees (the robot's estimate of their selfishness)."""
        if lt.ws is not None:
            await _send(lt.ws, lt.send_lock, msg)
        seen = msg if spectators_only is None else {**msg, **spectators_only}
        for spectator in list(lt.spectators):
            if not await _send(spectator, None, seen):
                lt.spectators.discard(spectator)
        if lt.remote_watchers:
            now = time.monotonic()
            for node, until in list(lt.remote_watchers.items()):
                if until < now:  # its spectator left (no renewal): stop sending
                    lt.remote_watchers.pop(node, None)
                else:
                    await self.bus.send(node, {"kind": "msg", "pid": lt.participant_public_id, "msg": seen})

    # --- spectators on other nodes (the bus) --------------------------------------------------------
    def find(self, public_id: str) -> LiveTrial | None:
        for lt in self.live.values():
            if lt.participant_public_id == public_id:
                return lt
        return None

    async def on_bus_message(self, message: dict) -> None:
        """A message of another node: a watch request for one of this node's drives, or what a drive
        of another node sends to this node's spectators."""
        kind, pid = message.get("kind"), str(message.get("pid", ""))
        if kind == "watch":
            await self._watch(pid, str(message.get("from", "")), message.get("sid"))
            return
        for queue in list(self.remote_spectators.get(pid, ())):
            queue.put_nowait(message)

    async def _watch(self, public_id: str, node: str, sid: str | None) -> None:
        lt = self.find(public_id)
        if lt is None or lt.state == "ended":
            await self.bus.send(node, {"kind": "not_live", "pid": public_id})
            return
        lapse = time.monotonic() + self.expiry_s
        lt.remote_watchers[node] = lapse
        if sid is None:  # a renewal (or a watch of a spectator whose node was forgotten: it gets what comes)
            return
        for msg in lt.spectator_catch_up():
            await self.bus.send(node, {"kind": "msg", "pid": public_id, "msg": msg, "to": sid})

    def subscribe(self, public_id: str) -> asyncio.Queue:
        queue: asyncio.Queue = asyncio.Queue()
        self.remote_spectators.setdefault(public_id, set()).add(queue)
        return queue

    def unsubscribe(self, public_id: str, queue: asyncio.Queue) -> None:
        queues = self.remote_spectators.get(public_id)
        if queues is not None:
            queues.discard(queue)
            if not queues:
                self.remote_spectators.pop(public_id, None)

    async def close(self) -> None:
        for lt in list(self.lobby.waiting.values()):
            if lt.lobby_task is not None:
                lt.lobby_task.cancel()
        for lt in list(self.live.values()):
            if lt.pump_task is not None:
                lt.pump_task.cancel()
            if lt.grace_task is not None:
                lt.grace_task.cancel()


def _store_key_events(s, lt: LiveTrial) -> None:
    """Add the trial's buffered key events to session `s` (nothing if its trial is gone)."""
    pending, lt.key_events = lt.key_events, []
    if not pending or s.get(Trial, lt.trial_id) is None:
        return
    try:
        s.add_all(KeyEvent(**row) for row in pending)
        s.flush()
    except Exception:
        lt.key_events[:0] = pending  # kept for the next try (the trial's end)
        raise


def _store_input_device(trial: Trial | None, lt: LiveTrial) -> None:
    """The trial's input device and mapping as the page last said (nothing if it never did)."""
    if trial is not None and lt.input_device is not None:
        trial.input_device, trial.input_mapping = lt.input_device, lt.input_mapping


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
