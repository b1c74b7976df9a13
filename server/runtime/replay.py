"""Replay, checked: re-simulate a stored trial and compare it, tick by tick, with what was stored.

    load_stored(db, trial_id) -> StoredTrial      the trial as the database holds it
    replay(stored, world=None) -> ReplayReport    re-run it; `report.identical`, `report.text()`
    write_fcd(stored, path)                       its ticks as SUMO floating car data (sumo-gui, SUMO's tools)

A trial is a pure function of what is stored: the study's protocol (checked against its SHA-256),
the trial's start draw (lanes, speeds, road, alpha), the robot's planner mode, safety layer, paper
mode's budget and the seed of its tie-break generator (``trials.tiebreak_seed``), and per tick the
human's applied action (the participant's keys, as the key latch mapped them). The replay drives the
stored human actions, lets the planner choose the robot's, steps the same world and compares every
state, action, reward and collision flag with exact float equality (bit for bit).

One thing is not a function of the record: a budgeted `paper`-mode planner call that stopped at its
deadline found what the wall clock allowed. Such ticks are stored with ``planner_replayable = False``
and the tie-break generator's state after the call (``ticks.tiebreak_state``); the replay drives the
stored robot action there, restores the generator and reports these ticks instead of a difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

from server.db.database import Database
from server.db.models import Study, Trial
from server.db.models import Tick as TickRow
from server.sim.model import Action, TaskModel
from server.sim.trial import Tick
from server.sim.trial import Trial as SimTrial
from server.sim.world import HUMAN, ROBOT, make_world
from study_protocol.loader import protocol_from_json, protocol_hash
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

# The stored tick's fields the replay compares, in the order a difference is reported.
STATE_FIELDS: tuple[str, ...] = (
    "t", "human_y", "human_x", "human_v", "human_lane", "robot_y", "robot_x", "robot_v", "robot_lane",
    "human_action", "robot_action", "human_reward", "robot_reward", "collision", "world_collision",
)


class ReplayError(ValueError):
    """The trial cannot be replayed (no such trial, a protocol that does not match its hash, ...)."""


@dataclass(frozen=True)
class StoredTrial:
    trial_id: int
    protocol: Protocol
    spec: TrialSpec
    world: str
    planner_mode: str
    safety: str
    tiebreak_seed: int
    planner_budget_s: float | None
    outcome: str | None
    ticks: list[dict]  # the stored rows, tick order, as column -> value
    notes: tuple[str, ...] = ()  # what had to be assumed (a trial stored before the replay record)


@dataclass
class Difference:
    tick: int
    fields: list[tuple[str, object, object]]  # (field, stored, replayed)

    def text(self) -> str:
        parts = []
        for name, stored, replayed in self.fields:
            by = ""
            if isinstance(stored, float) and isinstance(replayed, float):
                by = f" (by {abs(replayed - stored):.6g})"
            parts.append(f"{name}: stored {stored!r}, replayed {replayed!r}{by}")
        return f"differs at tick {self.tick}: " + "; ".join(parts)


@dataclass
class ReplayReport:
    trial_id: int
    world: str
    ticks_compared: int
    difference: Difference | None = None
    not_replayable: list[int] = field(default_factory=list)  # ticks whose paper-mode call hit its deadline
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return self.difference is None

    def text(self) -> str:
        lines = [self.difference.text() if self.difference is not None else "identical"]
        lines.append(f"trial {self.trial_id}, {self.ticks_compared} ticks compared, {self.world} world")
        if self.not_replayable:
            shown = ", ".join(str(k) for k in self.not_replayable[:10])
            more = f" and {len(self.not_replayable) - 10} more" if len(self.not_replayable) > 10 else ""
            lines.append(f"{len(self.not_replayable)} tick(s) not replayable: their paper-mode planner call "
                         f"stopped at its time budget, so the stored robot action was driven (ticks {shown}{more})")
        lines.extend(self.notes)
        return "\n".join(lines)


def load_stored(db: Database, trial_id: int) -> StoredTrial:
    """The trial `trial_id` with its study's protocol and its ticks, as stored."""
    from sqlalchemy import select

    with db.session() as s:
        trial = s.get(Trial, trial_id)
        if trial is None:
            raise ReplayError(f"no trial with id {trial_id}")
        study: Study = trial.participant.study
        protocol = protocol_from_json(study.protocol_json)
        if protocol_hash(protocol) != study.protocol_hash:
            raise ReplayError(f"study {study.id}'s stored protocol does not match its hash {study.protocol_hash}")
        notes = []
        seed = trial.tiebreak_seed
        if seed is None:
            seed = trial.seed
            notes.append("note: the trial was stored before its tie-break seed was recorded; the trial's seed "
                         "was assumed (the live server's and the virtual study's choice)")
        budget = trial.planner_budget_s
        if budget is None and trial.planner_mode == "paper":
            budget = protocol.planner.budget_s
        spec = TrialSpec(index=trial.index, practice=trial.practice, road_length_m=trial.road_length_m,
                         alpha=trial.alpha, seed=trial.seed, human_lane=trial.human_lane,
                         robot_lane=trial.robot_lane, human_speed_mps=trial.human_speed_mps,
                         robot_speed_mps=trial.robot_speed_mps, robot_colour=trial.robot_colour,
                         adaptive=trial.adaptive_rule, view=trial.view)
        cols = [c.name for c in TickRow.__table__.columns]
        rows = [dict(zip(cols, r, strict=True)) for r in s.execute(
            select(*TickRow.__table__.columns).where(TickRow.trial_id == trial_id).order_by(TickRow.tick))]
        return StoredTrial(trial_id=trial.id, protocol=protocol, spec=spec, world=trial.world,
                           planner_mode=trial.planner_mode, safety=trial.safety or "none", tiebreak_seed=int(seed),
                           planner_budget_s=budget, outcome=trial.outcome, ticks=rows, notes=tuple(notes))


def _replayed(tick: Tick) -> dict:
    row: dict = {"t": tick.t}
    for agent in (HUMAN, ROBOT):
        car = getattr(tick, agent)
        row[f"{agent}_y"], row[f"{agent}_x"], row[f"{agent}_v"] = (None, None, None) if car is None else car
        row[f"{agent}_lane"] = getattr(tick, f"{agent}_lane")
        row[f"{agent}_action"] = getattr(tick, f"{agent}_action")
        row[f"{agent}_reward"] = getattr(tick, f"{agent}_reward")
    row["collision"], row["world_collision"] = tick.collision, tick.world_collision
    return row


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if isinstance(a, float) or isinstance(b, float):
        return float(a) == float(b) or (math.isnan(float(a)) and math.isnan(float(b)))
    return a == b


def _compare(k: int, stored: dict, tick: Tick) -> Difference | None:
    replayed = _replayed(tick)
    diffs = [(f, stored[f], replayed[f]) for f in STATE_FIELDS if not _same(stored[f], replayed[f])]
    return Difference(k, diffs) if diffs else None


def _action(label: str | None) -> Action | None:
    return None if label is None else Action.parse(label)


def replay(stored: StoredTrial, world: str | None = None) -> ReplayReport:
    """Re-run the stored trial in `world` (default: the world it ran in) and compare it tick by tick."""
    from server.planning.robot import PlannerRobot

    kind = world or stored.world
    report = ReplayReport(stored.trial_id, kind, 0, notes=list(stored.notes))
    if not stored.ticks:
        report.notes.append("note: the trial has no stored tick; nothing to compare")
        return report
    protocol = stored.protocol
    model = TaskModel.from_protocol(protocol)
    # No deadline in the replay: a paper-mode call that finished within its budget is the same search as
    # one without a deadline, so the replay does not depend on this machine's speed; the calls that did
    # stop at their deadline are driven from the record below.
    robot = PlannerRobot(protocol, stored.spec.alpha, mode=stored.planner_mode, budget_s=math.inf,
                         safety_mode=stored.safety, adaptive=stored.spec.condition.adaptive)
    if stored.planner_mode == "paper" and all(r["planner_replayable"] is None for r in stored.ticks[1:]):
        report.notes.append("note: a paper-mode trial stored before calls cut by their budget were recorded: "
                            "a difference may be the time budget's, not the record's")
    robot.reset(stored.tiebreak_seed)
    with make_world(kind, model, protocol) as w:
        trial = SimTrial(protocol, stored.spec, w, model)
        rows = stored.ticks
        if rows[0]["tick"] != 0 or any(r["tick"] != i for i, r in enumerate(rows)):
            missing = next(i for i, r in enumerate(rows) if r["tick"] != i)
            report.difference = Difference(missing, [("tick", rows[missing]["tick"], missing)])
            return report
        report.difference = _compare(0, rows[0], trial.start())
        report.ticks_compared = 1
        lost_state = False
        for row in rows[1:]:
            if report.difference is not None:
                return report
            k = row["tick"]
            if trial.done:
                report.difference = Difference(k, [("tick", k, f"none: the replayed trial ended at tick {k - 1}")])
                return report
            human = _action(row["human_action"]) if trial.on_road(HUMAN) else None
            robot_action = None
            if trial.on_road(ROBOT):
                if row["planner_replayable"] is False:
                    # the call found what its deadline allowed: drive what it chose, go on from its generator
                    robot_action = _action(row["robot_action"])
                    if row["tiebreak_state"]:
                        robot.set_tiebreak_state(row["tiebreak_state"])
                    elif not lost_state:
                        lost_state = True
                        report.notes.append(f"note: tick {k} has no stored tie-break state; later ties may differ")
                    report.not_replayable.append(k)
                else:
                    robot_action = robot.act(trial.observation(ROBOT)).action
            report.difference = _compare(k, row, trial.step(human, robot_action))
            report.ticks_compared += 1
        if report.difference is None and not trial.done and stored.outcome != "aborted":
            report.difference = Difference(len(rows), [("tick", f"none: the stored trial ended ({stored.outcome})",
                                                         "the replayed trial goes on")])
        elif report.difference is None and trial.done and stored.outcome not in (None, "aborted"):
            outcome = trial.result().outcome
            if outcome != stored.outcome:
                report.difference = Difference(len(rows) - 1, [("outcome", stored.outcome, outcome)])
        if stored.outcome == "aborted":
            report.notes.append("note: the trial was aborted; its stored ticks were compared")
    return report


# --- SUMO floating car data --------------------------------------------------------------------
def write_fcd(stored: StoredTrial, path: str | Path) -> Path:
    """The stored ticks as SUMO's floating car data (the `--fcd-output` format): one `timestep` per
    tick, one `vehicle` per car on the road, in the coordinates of the trial's SUMO network
    (server/sim/network.py: x along the road, front bumper; y across it), so the file plays in
    sumo-gui over that network and reads with sumolib."""
    p, road = stored.protocol, stored.protocol.road
    length, lanes, width = p.car.length_m, road.lanes, road.lane_width_m
    out = Path(path)
    with out.open("w", encoding="utf-8") as f:
        f.write('<?xml version="1.0" encoding="UTF-8"?>\n')
        f.write(f"<!-- merge-study replay: trial {stored.trial_id}, road {stored.spec.road_length_m:g} m, "
                f"alpha {stored.spec.alpha:g}, {stored.world} world -->\n")
        f.write('<fcd-export xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
                'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/fcd_file.xsd">\n')
        for row in stored.ticks:
            f.write(f'    <timestep time="{row["t"]:.2f}">\n')
            for agent in (HUMAN, ROBOT):
                y, x, v, lane = (row[f"{agent}_{c}"] for c in ("y", "x", "v", "lane"))
                if y is None:
                    continue
                sx, sy = y + length / 2, x - lanes * width
                f.write(f'        <vehicle id={quoteattr(agent)} x="{sx:.6f}" y="{sy:.6f}" angle="90.00" '
                        f'type="study_car" speed="{v:.6f}" pos="{sx + road.run_in_m:.6f}" '
                        f'lane="road_{int(lane)}" slope="0.00"/>\n')
            f.write("    </timestep>\n")
        f.write("</fcd-export>\n")
    return out
