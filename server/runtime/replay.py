"""Replay, checked: re-simulate a stored trial and compare it, tick by tick, with what was stored.

    load_stored(db, trial_id) -> StoredTrial      the trial as the database holds it
    replay(stored, world=None) -> ReplayReport    re-run it; `report.identical`, `report.text()`
    write_fcd(stored, path)                       its ticks as SUMO floating car data (sumo-gui, SUMO's tools)

A trial is a pure function of what is stored. Every stored column of ``trials`` and ``ticks`` is
classified below (`TRIAL_COLUMNS`, `TICK_COLUMNS`; tests/runtime/test_replay.py fails for a column
that is not): an *input* the replay uses, an *output* it recomputes and compares, a *record* of a
budget-cut planner call (an input at such a tick, compared at every other), or *neither* (ids, wall
clock, timing). The inputs: the study's protocol (checked against its SHA-256); the trial's start draw
(road, alpha, adaptive rule, lanes, speeds, colour, view and the trial's seed), checked against the
participant's schedule regenerated from the study seed and public id (``simulate``'s trials: against
the draw from its seed), with the tie-break seed it implies (the trial's seed; ``simulate``: seed + 1);
the robot's planner mode, safety layer, paper mode's budget and tie-break seed; and per tick the keys
the participant held (``ticks.keys``, mapped to the human's action by the key rule of
server/runtime/keys.py; a trial stored without keys, ``simulate``'s, is driven by its stored human
actions). A pair's drive (issue 29, ``trials.partner`` "human") has the second participant's keys for the
"robot" car (``ticks.partner_keys``) through the same key rule; where the robot planner took a car over
(``partner_left_tick``: the "robot" car; ``left_tick``: the "human" car) a planner made and seeded at that
tick with the stored tie-break seed drives it, as the live worker's did. The second participant's row
points at the drive's record (``drive_trial_id``), which is what replaying it replays.
The replay steps the same world and compares every output of every tick (state, actions,
rewards, collision flags, the planner's value, exactness, nodes and safety layer, the estimate and the
robot's alpha) and of the trial (outcome, collision and its cause, success, merge times, rewards,
duration), reporting the first difference by field: on the world the trial ran in with exact float
equality (bit for bit); on the other world (``--world kinematic`` for a SUMO trial, or the reverse)
within the absolute tolerance `CROSS_WORLD_TOLERANCE` (1e-9, in each column's unit), and says so.

One thing is not a function of the record: a budgeted `paper`-mode planner call that stopped at its
deadline found what the wall clock allowed. Such ticks are stored with ``planner_replayable = False``
and the tie-break generator's state after the call (``ticks.tiebreak_state``); the replay drives the
stored robot action there (feeding the estimate as the call did), restores the generator and reports
these ticks instead of comparing the search's outputs. Only a budgeted paper-mode trial can have them.
"""

from __future__ import annotations

import json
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
from server.sim.world import HUMAN, ROBOT
from server.sim.worlds import make_world
from study_protocol.loader import protocol_from_json, protocol_hash
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

INPUT, OUTPUT, RECORD, NEITHER = "input", "output", "record", "neither"

# Every stored column of `trials`, classified (the order of the outputs is the order a difference is reported in).
TRIAL_COLUMNS: dict[str, str] = {
    "id": NEITHER, "participant_id": NEITHER,
    # the start draw, checked against the schedule (or simulate's draw) and driven
    "index": INPUT, "practice": INPUT, "road_length_m": INPUT, "alpha": INPUT, "adaptive_rule": INPUT,
    "seed": INPUT, "robot_colour": INPUT, "human_lane": INPUT, "robot_lane": INPUT, "human_speed_mps": INPUT,
    "robot_speed_mps": INPUT, "view": INPUT,
    # the robot's settings
    "planner_mode": INPUT, "safety": INPUT, "tiebreak_seed": INPUT, "planner_budget_s": INPUT, "world": INPUT,
    # the trial's result
    "outcome": OUTPUT, "collision": OUTPUT, "collision_cause": OUTPUT, "human_success": OUTPUT,
    "robot_success": OUTPUT, "human_merge_time_s": OUTPUT, "robot_merge_time_s": OUTPUT, "human_reward": OUTPUT,
    "robot_reward": OUTPUT, "duration_s": OUTPUT,
    # its criticality measures (server/sim/criticality.py)
    "min_ttc_s": OUTPUT, "min_time_headway_s": OUTPUT, "pet_s": OUTPUT, "min_lateral_gap_m": OUTPUT,
    "min_longitudinal_gap_m": OUTPUT, "max_drac_mps2": OUTPUT,
    "started_at": NEITHER, "ended_at": NEITHER, "node_id": NEITHER,
    # what the participant drove with (issue 28): a record of the page; the keys it made are the input
    "input_device": NEITHER, "input_mapping": NEITHER,
    # who drove the other car (issue 29): a robot trial ("robot", or "fallback": the robot after the lobby's
    # timeout) is replayed as any; a pair's drive ("human") drives its "robot" car by ticks.partner_keys,
    # and by the planner from the tick the robot took a car over (partner_left_tick: the "robot" car;
    # left_tick: the "human" car). The second participant's row points at the drive (drive_trial_id).
    "partner": INPUT, "partner_left_tick": INPUT, "left_tick": INPUT, "drive_trial_id": INPUT,
    "partner_participant_id": NEITHER, "lobby_wait_s": NEITHER,
}

# Every stored column of `ticks`, classified.
TICK_COLUMNS: dict[str, str] = {
    "trial_id": NEITHER, "tick": NEITHER,  # the row's key (the ticks must run 0, 1, 2, ... without a gap)
    "keys": INPUT,  # the human's action (a trial stored without keys: human_action is its input)
    # a pair's drive (issue 29): the second participant's keys, the "robot" car's action (NULL: the robot drove)
    "partner_keys": INPUT,
    "t": OUTPUT, "human_y": OUTPUT, "human_x": OUTPUT, "human_v": OUTPUT, "human_lane": OUTPUT,
    "robot_y": OUTPUT, "robot_x": OUTPUT, "robot_v": OUTPUT, "robot_lane": OUTPUT,
    "human_action": OUTPUT, "robot_action": OUTPUT, "human_reward": OUTPUT, "robot_reward": OUTPUT,
    "collision": OUTPUT, "world_collision": OUTPUT,
    "planner_value": OUTPUT, "planner_exact": OUTPUT, "planner_nodes": OUTPUT,
    "safety_override": OUTPUT, "safety_rejected": OUTPUT, "safety_response": OUTPUT,
    "estimate_mean": OUTPUT, "estimate": OUTPUT, "estimate_updated": OUTPUT, "robot_alpha": OUTPUT,
    "planner_replayable": RECORD, "tiebreak_state": RECORD,
    "planner_elapsed_ms": NEITHER, "estimator_ms": NEITHER,  # wall-clock timing
}

TICK_OUTPUTS: tuple[str, ...] = tuple(c for c, kind in TICK_COLUMNS.items() if kind == OUTPUT)
TICK_RECORD: tuple[str, ...] = tuple(c for c, kind in TICK_COLUMNS.items() if kind == RECORD)
TRIAL_OUTPUTS: tuple[str, ...] = tuple(c for c, kind in TRIAL_COLUMNS.items() if kind == OUTPUT)
# What a budget-cut paper-mode call found (wall-clock dependent): not compared at such a tick.
SEARCH_OUTPUTS: tuple[str, ...] = ("planner_value", "planner_exact", "planner_nodes", "safety_override",
                                   "safety_rejected", "safety_response")
# The start draw's columns and the TrialSpec fields they store.
SPEC_COLUMNS: dict[str, str] = {
    "index": "index", "practice": "practice", "road_length_m": "road_length_m", "alpha": "alpha",
    "adaptive_rule": "adaptive", "seed": "seed", "robot_colour": "robot_colour", "human_lane": "human_lane",
    "robot_lane": "robot_lane", "human_speed_mps": "human_speed_mps", "robot_speed_mps": "robot_speed_mps",
    "view": "view",
}
# Replaying on the other world (SUMO <-> kinematic) compares every float within this absolute tolerance,
# in each column's own unit (m, m/s, reward, planner value, probability): the worlds agree to rounding
# (SUMO's positions differ from the pure model's by ~1e-15 m), far below anything a driver could change.
CROSS_WORLD_TOLERANCE = 1e-9
# kept for callers of the previous name: the state columns compared
STATE_FIELDS: tuple[str, ...] = TICK_OUTPUTS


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
    row: dict = field(default_factory=dict)  # the stored `trials` row, column -> value
    # (source, spec, tie-break seed it implies) the start draw is derived from: the schedule, simulate's draw
    derived: tuple[tuple[str, TrialSpec, int], ...] = ()


@dataclass
class Difference:
    tick: int | None  # None: the trial's own record (its start draw, settings or result)
    fields: list[tuple[str, object, object]]  # (field, stored, replayed)
    source: str = "replayed"

    def text(self) -> str:
        parts = []
        for name, stored, replayed in self.fields:
            by = ""
            if isinstance(stored, float) and isinstance(replayed, float):
                by = f" (by {abs(replayed - stored):.6g})"
            parts.append(f"{name}: stored {stored!r}, {self.source} {replayed!r}{by}")
        where = "in the trial's record" if self.tick is None else f"at tick {self.tick}"
        return f"differs {where}: " + "; ".join(parts)


@dataclass
class ReplayReport:
    trial_id: int
    world: str
    ticks_compared: int
    difference: Difference | None = None
    not_replayable: list[int] = field(default_factory=list)  # ticks whose paper-mode call hit its deadline
    notes: list[str] = field(default_factory=list)
    tolerance: float = 0.0  # 0: bit for bit; else the absolute tolerance of a replay on the other world
    largest_deviation: float = 0.0  # the largest float difference seen within the tolerance

    @property
    def identical(self) -> bool:
        return self.difference is None

    def text(self) -> str:
        if self.difference is not None:
            first = self.difference.text()
        elif self.tolerance > 0:
            first = (f"identical within {self.tolerance:g} (another world than the trial's; the largest "
                     f"difference {self.largest_deviation:.3g})")
        else:
            first = "identical"
        lines = [first, f"trial {self.trial_id}, {self.ticks_compared} ticks compared, {self.world} world"]
        if self.not_replayable:
            shown = ", ".join(str(k) for k in self.not_replayable[:10])
            more = f" and {len(self.not_replayable) - 10} more" if len(self.not_replayable) > 10 else ""
            lines.append(f"{len(self.not_replayable)} tick(s) not replayable: their paper-mode planner call "
                         f"stopped at its time budget, so the stored robot action was driven (ticks {shown}{more})")
        lines.extend(self.notes)
        return "\n".join(lines)


def _derivations(s, trial: Trial, study: Study, protocol: Protocol) -> list[tuple[str, TrialSpec, int]]:
    """Where the trial's start draw comes from: the participant's schedule (live and virtual trials:
    the robot's tie-break seed is the trial's seed) and `simulate`'s draw from the study seed (one
    trial, index 0, a road and alpha of the protocol; tie-break seed = seed + 1)."""
    import dataclasses

    import numpy as np

    from server.db import queries
    from server.runtime.headless import ROBOT_SEED_OFFSET
    from study_protocol.schedule import draw_trial
    from study_protocol.schema import Condition

    out: list[tuple[str, TrialSpec, int]] = []
    schedule = queries.schedule_of(trial.participant)
    if trial.index < len(schedule):
        spec = schedule[trial.index]
        out.append(("from the schedule", spec, spec.seed))
    c = protocol.conditions
    if trial.index == 0 and trial.adaptive_rule is None and trial.road_length_m in c.road_lengths_m \
            and trial.alpha in c.alphas:  # simulate's --road and --alpha are the protocol's
        try:
            spec = draw_trial(protocol, np.random.default_rng(int(study.seed)), 0, False,
                              Condition(road_length_m=trial.road_length_m, alpha=trial.alpha))
        except ValueError:
            pass
        else:
            spec = dataclasses.replace(spec, seed=int(study.seed))
            out.append(("from simulate's draw", spec, spec.seed + ROBOT_SEED_OFFSET))
    return out


def load_stored(db: Database, trial_id: int) -> StoredTrial:
    """The trial `trial_id` with its study's protocol and its ticks, as stored."""
    from sqlalchemy import select

    with db.session() as s:
        trial = s.get(Trial, trial_id)
        if trial is None:
            raise ReplayError(f"no trial with id {trial_id}")
        notes = []
        if trial.partner == "human" and trial.drive_trial_id is not None:
            # the second participant of a pair's drive (issue 29): the drive's one record is the first's row
            guest, trial = trial, s.get(Trial, trial.drive_trial_id)
            if trial is None or trial.drive_trial_id is not None:
                raise ReplayError(f"trial {trial_id} is the second participant's row of a pair's drive whose "
                                  f"record (trial {guest.drive_trial_id}) is not a pair's first row")
            notes.append(f"note: trial {trial_id} is the second participant's row of a pair's drive (they drove "
                         f"the \"robot\" car); the drive's record, trial {trial.id}, was replayed")
        study: Study = trial.participant.study
        protocol = protocol_from_json(study.protocol_json)
        if protocol_hash(protocol) != study.protocol_hash:
            raise ReplayError(f"study {study.id}'s stored protocol does not match its hash {study.protocol_hash}")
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
        row = {c.name: getattr(trial, Trial.__mapper__.get_property_by_column(c).key)
               for c in Trial.__table__.columns}
        cols = [c.name for c in TickRow.__table__.columns]
        rows = [dict(zip(cols, r, strict=True)) for r in s.execute(
            select(*TickRow.__table__.columns).where(TickRow.trial_id == trial.id).order_by(TickRow.tick))]
        if trial.partner == "human" and not rows:
            raise ReplayError(f"trial {trial_id} was driven with a human partner and its drive has no stored ticks "
                              f"(the second participant's row of a drive whose record was deleted with the first "
                              f"participant's data, or a drive that stored none)")
        return StoredTrial(trial_id=trial.id, protocol=protocol, spec=spec, world=trial.world,
                           planner_mode=trial.planner_mode, safety=trial.safety or "none", tiebreak_seed=int(seed),
                           planner_budget_s=budget, outcome=trial.outcome, ticks=rows, notes=tuple(notes),
                           row=row, derived=tuple(_derivations(s, trial, study, protocol)))


class _Compare:
    """Value comparison: exact (tolerance 0, NaN equal to NaN), or floats within an absolute tolerance;
    remembers the largest float difference it let through."""

    def __init__(self, tolerance: float):
        self.tolerance = tolerance
        self.largest = 0.0

    def same(self, a, b) -> bool:
        if a is None or b is None:
            return a is None and b is None
        if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float) \
                or not isinstance(b, int | float):
            return a == b
        if not (isinstance(a, float) or isinstance(b, float)):
            return a == b
        x, y = float(a), float(b)
        if math.isnan(x) or math.isnan(y):
            return math.isnan(x) and math.isnan(y)
        if x == y:
            return True
        d = abs(x - y)
        if d <= self.tolerance:
            self.largest = max(self.largest, d)
            return True
        return False

    def same_field(self, name: str, a, b) -> bool:
        if name == "estimate" and a is not None and b is not None:  # a JSON list of probabilities
            try:
                xs, ys = json.loads(a), json.loads(b)
            except (TypeError, ValueError):
                return a == b
            return (isinstance(xs, list) and isinstance(ys, list) and len(xs) == len(ys)
                    and all(self.same(x, y) for x, y in zip(xs, ys, strict=True)))
        return self.same(a, b)


def _replayed_row(trial_id: int, tick: Tick) -> dict:
    from server.db.queries import tick_row

    return tick_row(trial_id, tick)


def _diff(cmp: _Compare, stored: dict, replayed: dict, names) -> list[tuple[str, object, object]]:
    return [(f, stored.get(f), replayed.get(f)) for f in names if not cmp.same_field(f, stored.get(f), replayed.get(f))]


def _trial_outputs(result) -> dict:
    """The `trials` columns of a result, as queries.finish_trial stores them."""
    return dict(outcome=result.outcome, collision=bool(result.collision), collision_cause=result.collision_cause,
                human_success=bool(result.human.success), robot_success=bool(result.robot.success),
                human_merge_time_s=None if result.human.merge_time_s is None else float(result.human.merge_time_s),
                robot_merge_time_s=None if result.robot.merge_time_s is None else float(result.robot.merge_time_s),
                human_reward=float(result.human.reward), robot_reward=float(result.robot.reward),
                duration_s=float(result.duration_s),
                **(result.criticality.as_dict() if result.criticality is not None else {}))


def _check_start(stored: StoredTrial) -> Difference | None:
    """The stored start draw (and the tie-break seed) against what its seeds derive; None when one
    derivation gives every field, else the difference from the closest one."""
    if not stored.derived:
        return None
    exact = _Compare(0.0)
    best: Difference | None = None
    for source, spec, tiebreak in stored.derived:
        fields = [(col, stored.row.get(col), getattr(spec, attr)) for col, attr in SPEC_COLUMNS.items()
                  if not exact.same(stored.row.get(col), getattr(spec, attr))]
        if stored.row.get("tiebreak_seed") is not None and stored.row["tiebreak_seed"] != tiebreak:
            fields.append(("tiebreak_seed", stored.row["tiebreak_seed"], tiebreak))
        if not fields:
            return None
        if best is None or len(fields) < len(best.fields):
            best = Difference(None, fields, source=source)
    return best


_KEY_NAMES = ("up", "down", "left", "right")


def _from_keys(label: str | None) -> Action | None:
    """The human's action from a stored keys label (server/runtime/keys.py); None: not a keys label."""
    from server.runtime.keys import action_from_keys

    held = [k for k in (label or "").split("+") if k]
    if any(k not in _KEY_NAMES for k in held) or len(set(held)) != len(held):
        return None
    return action_from_keys(**{k: k in held for k in _KEY_NAMES})


def _action(label: str | None) -> Action | None:
    return None if label is None else Action.parse(label)


class _Drivers:
    """Who drives each car of the replayed trial, tick by tick, as the run that stored it did.

    A robot trial: the human car by the stored keys (a trial stored without keys, `simulate`'s: by its
    stored human actions), the robot car by the planner (made and seeded before the trial starts, as
    the worker and the headless run do). A pair's drive (issue 29; trials.partner "human"): the "human"
    car by ``ticks.keys``, the "robot" car by ``ticks.partner_keys``, through the same key rule; a car the
    robot took over (the "robot" car from trials.partner_left_tick, the "human" car from left_tick) by a
    planner made and seeded with the stored tie-break seed at that tick, as the live worker's `_run_pair`
    makes it, its call's record (the tick's planner columns) the "robot" car's when both are planned."""

    def __init__(self, stored: StoredTrial, planner, report: ReplayReport):
        self.planner = planner
        self.report = report
        self.lost_state = False
        self.pair = stored.row.get("partner") == "human"
        self.robots: dict[str, object] = {}
        self.takeover: dict[str, int] = {}  # car -> the first tick the planner drove it
        rows = stored.ticks
        if not self.pair:
            self.by_keys = any(r["keys"] for r in rows)
            self.takeover[ROBOT] = 1
            self.robots[ROBOT] = planner()
            return
        self.by_keys = True
        if stored.row.get("left_tick") is not None:
            self.takeover[HUMAN] = int(stored.row["left_tick"])
        robot_from = stored.row.get("partner_left_tick")
        if robot_from is None:  # the takeover's tick not stored (its message lost): the first tick without keys
            robot_from = next((r["tick"] for r in rows[1:] if r["partner_keys"] is None), None)
            if robot_from is not None:
                report.notes.append(f"note: the pair's drive has no partner_left_tick, but no partner keys from "
                                    f"tick {robot_from}: the robot was taken to drive the \"robot\" car from there")
        if robot_from is not None:
            self.takeover[ROBOT] = int(robot_from)
        report.notes.append("a pair's drive (two participants' keys: ticks.keys and ticks.partner_keys)"
                            + "".join(f"; the robot drove the {car!r} car from tick {k}"
                                      for car, k in sorted(self.takeover.items())))

    def planned(self, car: str, k: int) -> bool:
        return car in self.takeover and k >= self.takeover[car]

    def act(self, trial: SimTrial, row: dict, k: int):
        """(actions by car, the stored planner call's info, whether that call was cut, a wrong input or None)."""
        actions: dict[str, Action | None] = {HUMAN: None, ROBOT: None}
        # whose planner call the tick's columns hold (the worker's: the "robot" car's, else the "human" car's)
        recorder = ROBOT if self.planned(ROBOT, k) and trial.on_road(ROBOT) else HUMAN
        info, cut = None, False
        if self.pair:
            expected = None if self.planned(ROBOT, k) else (row["partner_keys"] if trial.on_road(ROBOT) else "")
            if row["partner_keys"] != expected:
                why = (f"none: the robot drove the car from tick {self.takeover[ROBOT]}" if expected is None
                       else "'' (the car had left the road)" if expected == "" else "a keys label")
                return actions, None, False, ("partner_keys", row["partner_keys"], why)
        for car in (HUMAN, ROBOT):
            if not trial.on_road(car):
                continue
            if self.planned(car, k):
                robot = self.robots.get(car)
                if robot is None:
                    robot = self.robots[car] = self.planner()
                if car == recorder and row["planner_replayable"] is False:
                    # the call found what its deadline allowed: the estimate fed as the call fed it, the
                    # stored action driven, the generator's state after the call restored
                    cut = True
                    info = {**robot._estimate(trial.observation(car)), "replayable": False,
                            "tiebreak_state": row["tiebreak_state"]}
                    actions[car] = _action(row[f"{car}_action"])
                    if row["tiebreak_state"]:
                        robot.set_tiebreak_state(row["tiebreak_state"])
                    elif not self.lost_state:
                        self.lost_state = True
                        self.report.notes.append(f"note: tick {k} has no stored tie-break state; later ties may differ")
                    self.report.not_replayable.append(k)
                else:
                    decision = robot.act(trial.observation(car))
                    actions[car] = decision.action
                    if car == recorder:
                        info = decision.info
                continue
            label = row["keys"] if car == HUMAN else row["partner_keys"]
            if car == HUMAN and not self.by_keys:
                actions[car] = _action(row["human_action"])
                continue
            actions[car] = _from_keys(label)
            if actions[car] is None:
                return actions, None, False, ("keys" if car == HUMAN else "partner_keys", label,
                                              "not a label of held keys")
        return actions, info, cut, None


def replay(stored: StoredTrial, world: str | None = None) -> ReplayReport:
    """Re-run the stored trial in `world` (default: the world it ran in) and compare it tick by tick:
    bit for bit on its own world, within `CROSS_WORLD_TOLERANCE` on the other."""
    from server.planning.robot import PlannerRobot

    kind = world or stored.world
    tolerance = 0.0 if kind == stored.world else CROSS_WORLD_TOLERANCE
    cmp = _Compare(tolerance)
    report = ReplayReport(stored.trial_id, kind, 0, notes=list(stored.notes), tolerance=tolerance)
    report.difference = _check_start(stored)
    if report.difference is not None:
        return report
    if not stored.ticks:
        report.notes.append("note: the trial has no stored tick; nothing to compare")
        return report
    protocol = stored.protocol
    rows = stored.ticks
    cut_ticks = [r["tick"] for r in rows if r["planner_replayable"] is False]
    if cut_ticks and not (stored.planner_mode == "paper" and stored.planner_budget_s is not None):
        report.difference = Difference(cut_ticks[0], [("planner_replayable", False, "True: only a budgeted "
                                                       "paper-mode call can stop at its deadline")])
        return report
    model = TaskModel.from_protocol(protocol)
    # No deadline in the replay: a paper-mode call that finished within its budget is the same search as
    # one without a deadline, so the replay does not depend on this machine's speed; the calls that did
    # stop at their deadline are driven from the record below.
    def planner() -> PlannerRobot:
        robot = PlannerRobot(protocol, stored.spec.alpha, mode=stored.planner_mode, budget_s=math.inf,
                             safety_mode=stored.safety, adaptive=stored.spec.condition.adaptive)
        robot.reset(stored.tiebreak_seed)
        return robot

    if stored.planner_mode == "paper" and all(r["planner_replayable"] is None for r in rows[1:]):
        report.notes.append("note: a paper-mode trial stored before calls cut by their budget were recorded: "
                            "a difference may be the time budget's, not the record's")
    drivers = _Drivers(stored, planner, report)
    with make_world(kind, model, protocol) as w:
        trial = SimTrial(protocol, stored.spec, w, model)
        if rows[0]["tick"] != 0 or any(r["tick"] != i for i, r in enumerate(rows)):
            missing = next(i for i, r in enumerate(rows) if r["tick"] != i)
            report.difference = Difference(missing, [("tick", rows[missing]["tick"], missing)])
            return report
        first = trial.start()
        diffs = _diff(cmp, rows[0], _replayed_row(stored.trial_id, first), TICK_OUTPUTS + TICK_RECORD)
        report.difference = Difference(0, diffs) if diffs else None
        report.ticks_compared = 1
        for row in rows[1:]:
            if report.difference is not None:
                return report
            k = row["tick"]
            if trial.done:
                report.difference = Difference(k, [("tick", k, f"none: the replayed trial ended at tick {k - 1}")])
                return report
            actions, info, cut, wrong = drivers.act(trial, row, k)
            if wrong is not None:
                report.difference = Difference(k, [wrong])
                return report
            human, robot_action = actions[HUMAN], actions[ROBOT]
            tick = trial.step(human, robot_action, keys=row["keys"] or "", planner=info)
            names = [f for f in TICK_OUTPUTS if not (cut and f in SEARCH_OUTPUTS)] + ([] if cut else list(TICK_RECORD))
            diffs = _diff(cmp, row, _replayed_row(stored.trial_id, tick), names)
            report.difference = Difference(k, diffs) if diffs else None
            report.ticks_compared += 1
        if report.difference is None and not trial.done and stored.outcome != "aborted":
            report.difference = Difference(len(rows), [("tick", f"none: the stored trial ended ({stored.outcome})",
                                                         "the replayed trial goes on")])
        elif report.difference is None and trial.done and stored.outcome not in (None, "aborted"):
            replayed = _trial_outputs(trial.result())
            diffs = _diff(cmp, stored.row, replayed, TRIAL_OUTPUTS)
            if diffs:
                report.difference = Difference(None, diffs)
        if stored.outcome == "aborted":
            report.notes.append("note: the trial was aborted; its stored ticks were compared")
    report.largest_deviation = cmp.largest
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
