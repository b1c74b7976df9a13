"""The session worker: one process that owns a libsumo world and a planner and runs trials at 5 Hz.

libsumo holds one simulation per process, so each running trial has a worker process of its own
(docs/architecture.md). The server process only relays keys in and frames out over a Pipe. One tick:
  1. read the keys the participant holds now -> human action
  2. robot action = planner(current state)
  3. step the world with both actions; read back positions, lanes, collisions
  4. append the tick to the trial's record; send a frame to the relay
  5. hand the tick to the worker's writer thread (TickWriter), which stores it within a second
Ticks are scheduled on a fixed grid (start + k * dt) so lateness never accumulates into drift. The
loop never waits on the database: a busy database delays the writer, not the drive. The store is
bounded by the writer's progress (StoreProgress), not by wall time: the drive stops (stored as aborted
once the database answers) only when the writer has stored no tick over STORE_BOUND_S of the drive
while it had ticks to store, or when more than STORE_BACKLOG_TICKS ticks wait for it. A starved
machine (the worker and its writer scheduled rarely) makes both slow, not the drive's end. The
trial's end is stored, with the participant's next step, before it is reported.
"""

from __future__ import annotations

import logging
import os
import threading
import time
import traceback
from multiprocessing.connection import Connection

from server.runtime import messages as m
from server.runtime.keys import KeyLatch
from server.sim.model import TaskModel
from server.sim.trial import Tick, Trial
from server.sim.world import HUMAN, ROBOT, World
from server.sim.worlds import make_world
from study_protocol.loader import protocol_from_json, protocol_hash

log = logging.getLogger("merge_study.worker")

FLUSH_EVERY_S = 1.0
# A drive stops (stored as aborted) when the writer has stored no tick over this much of the drive's
# running time while it had ticks to store: the database has been unavailable far longer than a lock
# or a fail-over should take [s]. Time the worker process did not run (a starved or stopped process)
# does not count: each tick adds at most one tick's length (StoreProgress).
STORE_BOUND_S = float(os.environ.get("MERGE_STUDY_STORE_BOUND_S", "10"))
# ... or when this many ticks wait to be stored (the writer makes progress but falls ever further behind;
# 300 ticks are 60 s of drive at 5 Hz, what a fault could lose at most)
STORE_BACKLOG_TICKS = int(os.environ.get("MERGE_STUDY_STORE_BACKLOG_TICKS", "300"))
# How long a worker waits for the database to store a trial's end before it gives the trial up [s]
END_BOUND_S = float(os.environ.get("MERGE_STUDY_END_BOUND_S", "120"))
RETRY_S = 0.5
# Of each tick, this much is kept for everything but the planner (SUMO, recording, sending), so that
# the paper's anytime planner, whose budget is one whole step, cannot make the 5 Hz loop drift.
TICK_RESERVE_S = 0.03


def live_budget_s(protocol) -> float | None:
    """Paper mode's budget per planner call in the live worker (None in exact mode, which has none):
    the protocol's, less what a tick needs besides the planner."""
    if protocol.planner.mode != "paper":
        return None
    return max(min(protocol.planner.budget_s, protocol.dynamics.dt_s - TICK_RESERVE_S), 0.005)


def aligned(now: float, dt: float, phase_s: float) -> float:
    """The first instant at or after `now` that lies `phase_s` into a tick of the machine-wide
    monotonic clock (CLOCK_MONOTONIC, the same in every process): the tick grid of every drive of a
    node starts at its phase, so the drives' ticks stay spread over the tick however they began."""
    if dt <= 0:
        return now
    k = -((phase_s - now) // dt)  # ceil((now - phase) / dt)
    return phase_s + k * dt


def robot_signal(model: TaskModel, tick: Tick, robot_goal: int) -> str | None:
    """Side of the robot's blinking indicator: toward its goal lane until it is in it."""
    if tick.robot is None or tick.robot_lane == robot_goal:
        return None
    return "left" if robot_goal > (tick.robot_lane or 0) else "right"


def frame_data(model: TaskModel, tick: Tick, robot_goal: int, road_length_m: float) -> dict:
    def car(state, lane):
        if state is None:
            return None
        return {"y": round(state.y, 4), "x": round(state.x, 4), "v": round(state.v, 4), "lane": lane}

    distance = 0.0 if tick.human is None else max(road_length_m - tick.human.y, 0.0)
    return {
        "tick": tick.tick, "t": tick.t,
        "human": car(tick.human, tick.human_lane), "robot": car(tick.robot, tick.robot_lane),
        "robot_signal": robot_signal(model, tick, robot_goal),
        "distance_to_end_m": round(distance, 2),
        "sent_at": round(time.time(), 4),
    }


def estimate_data(protocol, info: dict | None) -> dict | None:
    """The spectators' `estimate` of a frame (docs/protocol.md): the robot's posterior over the
    participant's selfishness after this tick's decision. Never sent to the participant."""
    if not info or info.get("estimate") is None:
        return None
    return {"mean": round(float(info["estimate_mean"]), 4), "posterior": [round(float(p), 4) for p in info["estimate"]],
            "grid": list(protocol.estimator.grid), "robot_alpha": info.get("robot_alpha")}


class TickWriter:
    """The worker's storage, off the 5 Hz loop: `add` hands a tick over and returns at once; a
    thread stores what was handed over at least every `every_s` (one transaction per batch) and
    retries a batch the database could not take (busy, locked, unreachable), keeping it, so nothing
    handed over is dropped; an end the database refuses as wrong is refused to its waiter. `end`
    queues the trial's end after its last ticks (stored with them, in one transaction, together
    with the participant's next step) and waits until it is stored."""

    def __init__(self, db, every_s: float = FLUSH_EVERY_S):
        self.db = db
        self.every_s = every_s
        self._cv = threading.Condition()
        self._ticks: list[tuple[int, Tick, float]] = []  # (trial id, tick, monotonic time handed over)
        self._ends: list[tuple[int, object, str | None, str, threading.Event]] = []
        self._inflight: float | None = None  # handed-over time of the oldest tick being stored now
        self._refused: dict[threading.Event, str] = {}  # ends the database refused for good, and why
        self._now = False
        self._busy = False
        self._closed = False
        self._inflight_n = 0  # ticks in the batch being stored now
        self.stored = 0  # ticks stored so far (the writer's progress)
        self.failures = 0
        self._thread = threading.Thread(target=self._run, name="tick-writer", daemon=True)
        self._thread.start()

    def add(self, trial_id: int, tick: Tick) -> None:
        with self._cv:
            self._ticks.append((trial_id, tick, time.monotonic()))

    def flush_soon(self) -> None:
        with self._cv:
            self._now = True
            self._cv.notify()

    def backlog(self) -> int:
        """Ticks handed over and not stored yet (those being stored now included)."""
        with self._cv:
            return len(self._ticks) + self._inflight_n

    def backlog_s(self) -> float:
        """How long the oldest tick handed over has waited to be stored (0 when all are stored)."""
        with self._cv:
            times = [t for t in (self._inflight, self._ticks[0][2] if self._ticks else None) if t is not None]
        return time.monotonic() - min(times) if times else 0.0

    def end(self, trial_id: int, result, outcome: str | None = None, reason: str = "",
            timeout_s: float = END_BOUND_S, wait=None) -> bool:
        """Store the trial's end after its ticks; True once stored, False if not within timeout_s.
        `wait(seconds)` is called while waiting (the worker handles its pipe there)."""
        done = threading.Event()
        with self._cv:
            self._ends.append((trial_id, result, outcome, reason, done))
            self._cv.notify()
        deadline = time.monotonic() + timeout_s
        while not done.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if wait is not None:
                wait(min(left, 0.2))
            else:
                done.wait(min(left, 0.2))
        with self._cv:
            refused = self._refused.pop(done, None)
        if refused is not None:
            raise RuntimeError(f"the end of trial {trial_id} was refused: {refused}")
        return True

    def drain(self, timeout_s: float) -> bool:
        """Store what was handed over now; True if all of it was stored within timeout_s."""
        self.flush_soon()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._cv:
                if not self._ticks and not self._ends and not self._busy:
                    return True
            time.sleep(0.02)
        return False

    def close(self, timeout_s: float = 5.0) -> None:
        self.drain(timeout_s)
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(1.0)

    def _run(self) -> None:
        from sqlalchemy.exc import InterfaceError, OperationalError

        from server.db import queries
        from server.runtime import flow

        last = time.monotonic()
        while True:
            with self._cv:
                while not self._closed and not self._now and not self._ends:
                    left = last + self.every_s - time.monotonic()
                    if left <= 0 and self._ticks:
                        break
                    self._cv.wait(max(left, 0.05) if self._ticks else self.every_s)
                if self._closed:
                    return
                ticks, self._ticks = self._ticks, []
                ends, self._ends = self._ends, []
                self._now, self._busy = False, True
                self._inflight = ticks[0][2] if ticks else None
                self._inflight_n = len(ticks)
            last = time.monotonic()
            try:
                by_trial: dict[int, list[Tick]] = {}
                for trial_id, tick, _ in ticks:
                    by_trial.setdefault(trial_id, []).append(tick)
                if ends:  # an end: its ticks and the participant's next step in one ORM transaction
                    with self.db.session() as s:
                        for trial_id, rows in by_trial.items():
                            queries.add_ticks(s, trial_id, rows)
                        for trial_id, result, outcome, reason, _ in ends:
                            flow.end_trial(s, trial_id, result, outcome=outcome, reason=reason)
                else:  # ticks only (nearly every batch): one Core transaction, no ORM session
                    with self.db.engine.begin() as conn:
                        for trial_id, rows in by_trial.items():
                            queries.store_ticks(conn, trial_id, rows)
            except (OperationalError, InterfaceError) as exc:  # busy, locked, gone: kept and tried again
                self.failures += 1
                log.warning("could not store %d tick(s) yet (%s: %s); retrying", len(ticks),
                            type(exc).__name__, " ".join(str(exc).split())[:200])
                with self._cv:
                    self._ticks[:0] = ticks
                    self._ends[:0] = ends
                    self._busy, self._inflight, self._inflight_n = False, None, 0
                time.sleep(RETRY_S)
                continue
            except Exception as exc:  # not the database's state but the request: never retried as is
                log.exception("storing %d tick(s) and %d trial end(s) failed", len(ticks), len(ends))
                with self._cv:
                    if ends:  # the ticks again on their own; each end refused, its waiter told why
                        self._ticks[:0] = ticks
                        for *_, done in ends:
                            self._refused[done] = f"{type(exc).__name__}: {exc}"
                    self._busy, self._inflight, self._inflight_n = False, None, 0
                for *_, done in ends:
                    done.set()
                continue
            with self._cv:
                self._busy, self._inflight, self._inflight_n = False, None, 0
                self.stored += len(ticks)
            for *_, done in ends:
                done.set()


class StoreProgress:
    """The drive's bound on its storage, by the writer's progress: `check(now)` after every tick says
    whether the drive must stop. The stall clock runs only while ticks wait to be stored and the writer
    stores none; it is reset by every stored tick; and each check adds at most one tick's length `dt_s`,
    so time the worker process was not scheduled (a machine starved of CPU, a stopped process) is not
    counted against the writer, which could not run either. The drive stops when the stall reaches
    `bound_s`, or when more than `backlog_ticks` ticks wait (progress too slow ever to catch up)."""

    def __init__(self, writer: TickWriter, dt_s: float, bound_s: float = STORE_BOUND_S,
                 backlog_ticks: int = STORE_BACKLOG_TICKS):
        self.writer, self.dt_s, self.bound_s, self.backlog_ticks = writer, dt_s, bound_s, backlog_ticks
        self.stall_s = 0.0
        self.backlog = 0
        self._stored = writer.stored
        self._last: float | None = None

    def check(self, now: float) -> str | None:
        """None while the drive may go on; else why it must stop."""
        stored, self.backlog = self.writer.stored, self.writer.backlog()
        step = 0.0 if self._last is None else min(max(now - self._last, 0.0), self.dt_s)
        self._last = now
        if stored != self._stored or self.backlog == 0:
            self._stored, self.stall_s = stored, 0.0
        else:
            self.stall_s += step
        if self.stall_s >= self.bound_s:
            return f"the database stored no tick for {self.bound_s:g} s of the drive"
        if self.backlog > self.backlog_ticks:
            return f"{self.backlog} ticks wait to be stored (more than {self.backlog_ticks})"
        return None


class _Aborted(Exception):
    pass


class _StorageStalled(Exception):
    """The store's bound (StoreProgress) was reached; the message says which."""


class _Stopped(Exception):
    pass


class SessionWorker:
    def __init__(self, conn: Connection, db_url: str):
        from server.db import Database

        self.conn = conn
        self.db = Database(db_url)
        self.writer = TickWriter(self.db)
        self._world: World | None = None
        self._world_key: tuple[str, str] | None = None
        self.keys = KeyLatch()
        self.partner_keys = KeyLatch()  # a pair's drive: the "robot" car's participant (issue 29)
        self._takeover: set[str] = set()  # a pair's drive: the cars the robot planner is asked to take over
        self.paused = False
        self._stop_after = False

    # --- commands -------------------------------------------------------------------------------
    def _handle(self, msg) -> None:
        if isinstance(msg, m.Keys):
            (self.partner_keys if msg.partner else self.keys).update(msg.as_dict())
        elif isinstance(msg, m.TakeOver):
            self._takeover.add(msg.car)
        elif isinstance(msg, m.Pause):
            self.paused = True
        elif isinstance(msg, m.Resume):
            self.paused = False
        elif isinstance(msg, m.Abort):
            raise _Aborted(msg.reason)
        elif isinstance(msg, m.Stop):
            raise _Stopped()

    def _wait(self, seconds: float) -> None:
        """Sleep `seconds`, handling commands as they arrive."""
        deadline = time.monotonic() + seconds
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            if self.conn.poll(left):
                self._handle(self.conn.recv())

    def _drain(self) -> None:
        while self.conn.poll(0):
            self._handle(self.conn.recv())

    # --- one trial ------------------------------------------------------------------------------
    def _world_for(self, protocol, kind: str, model: TaskModel | None = None) -> World:
        key = (protocol_hash(protocol), kind)
        if self._world is None or self._world_key != key:
            if self._world is not None:
                self._world.close()
            self._world = make_world(kind, model or TaskModel.from_protocol(protocol), protocol)
            self._world_key = key
        return self._world

    def _countdown(self, trial_id: int, seconds: int) -> None:
        """3-2-1 before the trial starts or resumes; a pause during it starts it again."""
        left = seconds
        while left > 0 or self.paused:
            if self.paused:
                self._wait_resumed()
                left = seconds
                continue
            self.conn.send(m.Countdown(trial_id, left))
            self._wait(1.0)
            left -= 1
        self.keys.forget_taps()  # a key tapped during the countdown does not count; one held does
        self.partner_keys.forget_taps()

    def _wait_resumed(self) -> None:
        self.keys.release_all()
        self.partner_keys.release_all()
        while self.paused:
            self._handle(self.conn.recv())

    def run_trial(self, cmd: m.RunTrial) -> None:
        if cmd.pair:  # two participants, one car each (issue 29): its own loop, so a robot trial runs as ever
            return self._run_pair(cmd)
        from server.planning import make_robot

        protocol = protocol_from_json(cmd.protocol_json)
        model = TaskModel.from_protocol(protocol)  # the trial's one task model: world, record, robot
        spec = cmd.spec
        world = self._world_for(protocol, cmd.world, model)
        trial = Trial(protocol, spec, world, model)
        robot = make_robot(protocol, spec.alpha, budget_s=live_budget_s(protocol),
                           adaptive=spec.condition.adaptive, model=model)
        robot.reset(spec.seed)  # = trials.tiebreak_seed (server/runtime/sessions.py records it)
        self.keys.release_all()
        self.paused = False
        first = trial.start()
        self.writer.add(cmd.trial_id, first)
        self.conn.send(m.Frame(cmd.trial_id, frame_data(model, first, spec.robot_goal, spec.road_length_m), 0.0))
        lateness: list[float] = []
        planner_ms: list[float] = []
        store = StoreProgress(self.writer, model.dt)

        try:
            self._countdown(cmd.trial_id, protocol.trial.countdown_s)
            dt = model.dt
            start = aligned(time.monotonic(), dt, cmd.phase_s)
            k = 0
            while not trial.done:
                k += 1
                self._wait(start + k * dt - time.monotonic())
                if self.paused:
                    self.writer.flush_soon()
                    self._wait_resumed()
                    self._countdown(cmd.trial_id, protocol.trial.countdown_s)
                    start, k = aligned(time.monotonic(), dt, cmd.phase_s) - dt, 1  # re-base the grid
                late_ms = (time.monotonic() - (start + k * dt)) * 1000.0
                lateness.append(late_ms)
                human_action, keys = self.keys.sample() if trial.on_road(HUMAN) else (None, "")
                robot_action, info = None, None
                if trial.on_road(ROBOT):
                    decision = robot.act(trial.observation(ROBOT))
                    robot_action, info = decision.action, decision.info
                    if info and "elapsed_ms" in info:
                        planner_ms.append(float(info["elapsed_ms"]))
                tick = trial.step(human_action if trial.on_road(HUMAN) else None, robot_action,
                                  keys=keys, planner=info)
                self.writer.add(cmd.trial_id, tick)  # never waits on the database
                stalled = store.check(time.monotonic())
                self.conn.send(m.Frame(cmd.trial_id, frame_data(model, tick, spec.robot_goal,
                                                                 spec.road_length_m), late_ms,
                                       estimate_data(protocol, info), store_backlog=store.backlog))
                if stalled is not None:
                    raise _StorageStalled(stalled)
            result = trial.result()
            self._store_end(cmd.trial_id, result)
            self.conn.send(m.TrialEnded(cmd.trial_id, result.outcome, result.as_dict(),
                                        _stats(lateness, planner_ms)))
        except (_Aborted, _StorageStalled) as exc:
            reason = str(exc)
            if isinstance(exc, _StorageStalled):
                log.error("trial %s stopped: %s", cmd.trial_id, reason)
            self._store_end(cmd.trial_id, None, outcome="aborted", reason=reason)
            self.conn.send(m.TrialEnded(cmd.trial_id, "aborted", None, _stats(lateness, planner_ms)))
        except _Stopped:  # the server shuts down: what was handed over is stored; recovery ends the trial
            self.writer.drain(5.0)
            raise

    def _run_pair(self, cmd: m.RunTrial) -> None:
        """A pair's drive (issue 29): the same world, dynamics, key latch, 5 Hz grid and records as a
        robot trial, but the "robot" car is driven by the second participant's keys (`partner_keys`,
        stored per tick as ticks.partner_keys) instead of the planner. A TakeOver hands a car whose
        participant left to the robot planner (the trial's alpha, the trial's seed) from the next tick
        on, answered by TookOver with that tick."""
        from server.planning import make_robot

        protocol = protocol_from_json(cmd.protocol_json)
        model = TaskModel.from_protocol(protocol)
        spec = cmd.spec
        world = self._world_for(protocol, cmd.world, model)
        trial = Trial(protocol, spec, world, model)
        robots: dict[str, object] = {}  # car -> the robot planner driving it since its participant left
        self.keys.release_all()
        self.partner_keys.release_all()
        self._takeover = set()
        self.paused = False
        first = trial.start()
        first.partner_keys = ""
        self.writer.add(cmd.trial_id, first)
        self.conn.send(m.Frame(cmd.trial_id, frame_data(model, first, spec.robot_goal, spec.road_length_m), 0.0))
        lateness: list[float] = []
        planner_ms: list[float] = []
        store = StoreProgress(self.writer, model.dt)
        try:
            self._countdown(cmd.trial_id, protocol.trial.countdown_s)
            dt = model.dt
            start = aligned(time.monotonic(), dt, cmd.phase_s)
            k = 0
            while not trial.done:
                k += 1
                self._wait(start + k * dt - time.monotonic())
                if self.paused:
                    self.writer.flush_soon()
                    self._wait_resumed()
                    self._countdown(cmd.trial_id, protocol.trial.countdown_s)
                    start, k = aligned(time.monotonic(), dt, cmd.phase_s) - dt, 1
                late_ms = (time.monotonic() - (start + k * dt)) * 1000.0
                lateness.append(late_ms)
                taken = []
                for car in sorted(self._takeover - set(robots)):
                    robot = make_robot(protocol, spec.alpha, budget_s=live_budget_s(protocol),
                                       adaptive=spec.condition.adaptive, model=model)
                    robot.reset(spec.seed)
                    robots[car] = robot
                    taken.append(car)
                actions, info, keys, partner_keys = {}, None, "", None
                for car in (HUMAN, ROBOT):
                    if not trial.on_road(car):
                        actions[car] = None
                    elif car in robots:
                        decision = robots[car].act(trial.observation(car))
                        actions[car] = decision.action
                        if car == ROBOT or info is None:
                            info = decision.info
                        if decision.info and "elapsed_ms" in decision.info:
                            planner_ms.append(float(decision.info["elapsed_ms"]))
                    elif car == HUMAN:
                        actions[car], keys = self.keys.sample()
                    else:
                        actions[car], partner_keys = self.partner_keys.sample()
                if ROBOT not in robots and partner_keys is None:
                    partner_keys = ""  # the partner's car has left the road: nothing held for it
                tick = trial.step(actions[HUMAN], actions[ROBOT], keys=keys, planner=info)
                tick.partner_keys = None if ROBOT in robots else partner_keys
                self.writer.add(cmd.trial_id, tick)
                for car in taken:
                    self.conn.send(m.TookOver(cmd.trial_id, car, tick.tick))
                stalled = store.check(time.monotonic())
                self.conn.send(m.Frame(cmd.trial_id, frame_data(model, tick, spec.robot_goal, spec.road_length_m),
                                       late_ms, estimate_data(protocol, info), store_backlog=store.backlog,
                                       keys={"human": None if HUMAN in robots else keys,
                                             "robot": tick.partner_keys}))
                if stalled is not None:
                    raise _StorageStalled(stalled)
            result = trial.result()
            self._store_end(cmd.trial_id, result)
            self.conn.send(m.TrialEnded(cmd.trial_id, result.outcome, result.as_dict(),
                                        _stats(lateness, planner_ms)))
        except (_Aborted, _StorageStalled) as exc:
            reason = str(exc)
            self._store_end(cmd.trial_id, None, outcome="aborted", reason=reason)
            self.conn.send(m.TrialEnded(cmd.trial_id, "aborted", None, _stats(lateness, planner_ms)))
        except _Stopped:
            self.writer.drain(5.0)
            raise

    def _store_end(self, trial_id: int, result, *, outcome: str | None = None, reason: str = "") -> None:
        """The trial's end (after its ticks, with the participant's next step), stored before it is
        reported. Commands arriving meanwhile are read (so the pipe never fills) and set aside."""
        def wait(seconds: float) -> None:
            if self.conn.poll(seconds):
                msg = self.conn.recv()
                if isinstance(msg, m.Stop):
                    self._stop_after = True

        if not self.writer.end(trial_id, result, outcome, reason, wait=wait):
            raise RuntimeError(f"the database did not store the end of trial {trial_id} within {END_BOUND_S:g} s")

    # --- main loop ------------------------------------------------------------------------------
    def serve(self) -> None:
        self.conn.send(m.Ready(os.getpid()))
        while True:
            msg = self.conn.recv()
            if isinstance(msg, m.Stop):
                return
            if isinstance(msg, m.RunTrial):
                try:
                    self.run_trial(msg)
                except _Stopped:
                    return
                except (EOFError, OSError) as exc:  # the server went away: store the end, then exit
                    log.warning("trial %s: lost the server (%s); storing it as aborted", msg.trial_id,
                                type(exc).__name__)
                    self._mark_failed(msg.trial_id, "the server process went away")
                    return
                except Exception as exc:  # the trial is kept and marked aborted; the process is replaced
                    log.exception("trial %s failed", msg.trial_id)
                    self._mark_failed(msg.trial_id, f"the session worker failed: {type(exc).__name__}")
                    self.conn.send(m.Failed(msg.trial_id, f"{type(exc).__name__}: {exc}"))
                    return
                if self._stop_after:
                    return
            # keys/pause/resume/abort between trials are stale: ignore them

    def _mark_failed(self, trial_id: int, reason: str) -> None:
        """The trial's ticks handed over and its end (aborted), with the participant moved on."""
        try:
            if not self.writer.end(trial_id, None, "aborted", reason, timeout_s=min(END_BOUND_S, 30.0)):
                log.error("could not store trial %s as aborted: the database did not answer", trial_id)
        except Exception:
            log.error("could not mark trial %s aborted:\n%s", trial_id, traceback.format_exc())

    def close(self) -> None:
        self.writer.close()
        if self._world is not None:
            self._world.close()
        self.db.dispose()


def _stats(lateness: list[float], planner_ms: list[float]) -> dict:
    import numpy as np

    out: dict = {"ticks": len(lateness)}
    if lateness:
        arr = np.array(lateness)
        out.update(lateness_p50_ms=float(np.percentile(arr, 50)), lateness_p99_ms=float(np.percentile(arr, 99)),
                   lateness_max_ms=float(arr.max()))
    if planner_ms:
        arr = np.array(planner_ms)
        out.update(planner_p50_ms=float(np.percentile(arr, 50)), planner_max_ms=float(arr.max()))
    return out


# The tick loop and the writer thread share the GIL: a thread that wants it waits up to the switch
# interval for the holder to let go. Python's default (5 ms) let a writer batch (SQLAlchemy building
# and committing the ticks) hold a tick back by that much per hand-over; 1 ms keeps it small.
SWITCH_INTERVAL_S = 0.001


def worker_main(conn: Connection, db_url: str) -> None:
    """Entry point of a worker process (forked by the pool's fork server, or spawned)."""
    import sys

    sys.setswitchinterval(SWITCH_INTERVAL_S)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker[%(process)d] %(levelname)s %(message)s")
    worker = SessionWorker(conn, db_url)
    try:
        worker.serve()
    except (EOFError, OSError):
        pass  # the server went away
    finally:
        worker.close()
