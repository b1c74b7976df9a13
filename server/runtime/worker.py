"""The session worker: one process that owns a libsumo world and a planner and runs trials at 5 Hz.

libsumo holds one simulation per process, so each running trial has a worker process of its own
(docs/architecture.md). The server process only relays keys in and frames out over a Pipe. One tick:
  1. read the keys the participant holds now -> human action
  2. robot action = planner(current state)
  3. step the world with both actions; read back positions, lanes, collisions
  4. append the tick to the trial's record; send a frame to the relay
  5. flush the record to storage at least once a second and at the trial's end
Ticks are scheduled on a fixed grid (start + k * dt) so lateness never accumulates into drift.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from multiprocessing.connection import Connection

from server.runtime import messages as m
from server.runtime.keys import KeyLatch
from server.sim.model import TaskModel
from server.sim.trial import Tick, Trial
from server.sim.world import HUMAN, ROBOT, World, make_world
from study_protocol.loader import protocol_from_json, protocol_hash

log = logging.getLogger("merge_study.worker")

FLUSH_EVERY_S = 1.0
# Of each tick, this much is kept for everything but the planner (SUMO, recording, sending), so that
# the paper's anytime planner, whose budget is one whole step, cannot make the 5 Hz loop drift.
TICK_RESERVE_S = 0.03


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


class _Aborted(Exception):
    pass


class _Stopped(Exception):
    pass


class SessionWorker:
    def __init__(self, conn: Connection, db_url: str):
        from server.db import Database

        self.conn = conn
        self.db = Database(db_url)
        self._world: World | None = None
        self._world_key: tuple[str, str] | None = None
        self.keys = KeyLatch()
        self.paused = False

    # --- commands -------------------------------------------------------------------------------
    def _handle(self, msg) -> None:
        if isinstance(msg, m.Keys):
            self.keys.update(msg.as_dict())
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
    def _world_for(self, protocol, kind: str) -> World:
        key = (protocol_hash(protocol), kind)
        if self._world is None or self._world_key != key:
            if self._world is not None:
                self._world.close()
            self._world = make_world(kind, TaskModel.from_protocol(protocol), protocol)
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

    def _wait_resumed(self) -> None:
        self.keys.release_all()
        while self.paused:
            self._handle(self.conn.recv())

    def run_trial(self, cmd: m.RunTrial) -> None:
        from server.db import queries
        from server.planning import make_robot

        protocol = protocol_from_json(cmd.protocol_json)
        model = TaskModel.from_protocol(protocol)
        spec = cmd.spec
        world = self._world_for(protocol, cmd.world)
        trial = Trial(protocol, spec, world, model)
        budget = max(min(protocol.planner.budget_s, model.dt - TICK_RESERVE_S), 0.005)
        robot = make_robot(protocol, spec.alpha, budget_s=budget)
        robot.reset(spec.seed)
        self.keys.release_all()
        self.paused = False
        pending: list[Tick] = [trial.start()]
        self.conn.send(m.Frame(cmd.trial_id, frame_data(model, pending[0], spec.robot_goal, spec.road_length_m), 0.0))
        lateness: list[float] = []
        planner_ms: list[float] = []
        last_flush = time.monotonic()

        def flush() -> None:
            nonlocal pending, last_flush
            if pending:
                with self.db.session() as s:
                    queries.add_ticks(s, cmd.trial_id, pending)
                pending = []
            last_flush = time.monotonic()

        try:
            self._countdown(cmd.trial_id, protocol.trial.countdown_s)
            dt = model.dt
            start = time.monotonic()
            k = 0
            while not trial.done:
                k += 1
                self._wait(start + k * dt - time.monotonic())
                if self.paused:
                    flush()
                    self._wait_resumed()
                    self._countdown(cmd.trial_id, protocol.trial.countdown_s)
                    start, k = time.monotonic() - dt, 1  # re-base the grid after the pause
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
                pending.append(tick)
                self.conn.send(m.Frame(cmd.trial_id, frame_data(model, tick, spec.robot_goal,
                                                                 spec.road_length_m), late_ms))
                if time.monotonic() - last_flush >= FLUSH_EVERY_S:
                    flush()
            result = trial.result()
            flush()
            with self.db.session() as s:
                queries.finish_trial(s, cmd.trial_id, result)
            self.conn.send(m.TrialEnded(cmd.trial_id, result.outcome, result.as_dict(),
                                        _stats(lateness, planner_ms)))
        except _Aborted:
            flush()
            with self.db.session() as s:
                queries.finish_trial(s, cmd.trial_id, None, outcome="aborted")
            self.conn.send(m.TrialEnded(cmd.trial_id, "aborted", None, _stats(lateness, planner_ms)))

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
                except Exception as exc:  # the trial is kept and marked aborted; the process is replaced
                    log.exception("trial %s failed", msg.trial_id)
                    self._mark_failed(msg.trial_id)
                    self.conn.send(m.Failed(msg.trial_id, f"{type(exc).__name__}: {exc}"))
                    return
            # keys/pause/resume/abort between trials are stale: ignore them

    def _mark_failed(self, trial_id: int) -> None:
        try:
            from server.db import queries

            with self.db.session() as s:
                queries.finish_trial(s, trial_id, None, outcome="aborted")
        except Exception:
            log.error("could not mark trial %s aborted:\n%s", trial_id, traceback.format_exc())

    def close(self) -> None:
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


def worker_main(conn: Connection, db_url: str) -> None:
    """Entry point of a spawned worker process."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker[%(process)d] %(levelname)s %(message)s")
    worker = SessionWorker(conn, db_url)
    try:
        worker.serve()
    except (EOFError, OSError):
        pass  # the server went away
    finally:
        worker.close()
