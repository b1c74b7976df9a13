"""The queries the runtime, the API and the admin page need. Each takes a SQLAlchemy ``Session``.

None of them commits: the caller's ``with db.session()`` block does, so a caller acknowledges a
write (to a participant, to the worker) only after the block has ended. Writes that may be retried
are idempotent, and conflicts between processes are settled by the database's unique constraints
(``INSERT ... ON CONFLICT DO NOTHING``, then read back), so there is never a second row.

Studies and participants
- `create_study(s, protocol, *, seed, name=None, status="open") -> Study`
- `get_protocol(study) -> Protocol`; `study_by_id`, `study_by_link_token`, `list_studies`,
  `set_study_status(s, study, status)`
- `create_participant(s, study, *, label=None, external_id=None, simulated=False) -> Participant`
  (an external id joins a study once: `DuplicateParticipant`; look it up first with
  `participant_by_external_id`)
- `participant_by_token`, `participant_by_public_id`, `participant_by_external_id`
- `record_consent`, `record_demographics`, `set_step`, `complete_participant`, `touch`
- `schedule_of(participant) -> list[TrialSpec]`: ``schedule_for(protocol, study.seed, public_id)`` (with the
  participant's stored ``view`` in a design with the view between participants)

Trials
- `start_trial(s, participant, spec, *, planner_mode, world) -> Trial`: idempotent on
  (participant, index): the existing row is returned as it is.
- `add_ticks(s, trial_id, ticks)`: bulk insert of ``server.sim.trial.Tick``; ticks already stored
  (same trial and tick number) are skipped, so a flush can be retried.
- `finish_trial(s, trial_id, result, *, outcome=None) -> Trial`: the first ending wins, atomically
  (two processes racing to end a trial cannot both write). On a trial that ended already: the same
  outcome again is a no-op; an abort is a no-op too (a late abort never overwrites a result: look at
  the returned ``trial.outcome``); any other outcome raises `TrialAlreadyEnded`. ``result=None`` with
  ``outcome="aborted"`` ends a trial whose runner is gone: rewards and duration from its stored ticks.
  The criticality measures (server/sim/criticality.py) are the result's, else computed from the stored ticks.
- `stored_criticality(s, trial_id)`: the measures from the stored ticks; `backfill_criticality(s, study=None)`
  fills them in for ended trials stored before them.
- `record_response(s, trial, *, q1, q2, response_time_s) -> Response`: validates against the
  protocol's questionnaire (`InvalidAnswer`); the same answer again returns the stored row, a
  different one raises `DuplicateAnswer`.
- `log_event(s, participant, kind, detail="", trial=None) -> Event`
- `trials_of`, `trial_by_index`, `ticks_of`, `events_of`, `unfinished_trials`

Admin page
- `participant_progress(s, study) -> list[ParticipantProgress]`
- `condition_counts(s, study, *, include_practice=False, include_simulated=False) -> list[ConditionCount]`
- `condition_criticality(s, study, ...) -> {(road, alpha, rule): CriticalitySummary}`: the same trials'
  criticality measures (median min TTC, share below 1.5 s, median PET, DRAC and longitudinal gap)
- `create_admin(s, username, password_hash) -> Admin`, `admin_by_username(s, username)`
"""

from __future__ import annotations

import functools
import json
import math
import secrets
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime

from sqlalchemy import Connection, Select, and_, case, func, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from server.db.models import (
    STUDY_STATUSES,
    WORLDS,
    Admin,
    Event,
    Participant,
    Response,
    Study,
    Tick,
    Trial,
    utcnow,
)
from server.sim.criticality import MEASURES, TTC_CRITICAL_S, Criticality, criticality
from server.sim.model import CarState, TaskModel
from server.sim.trial import OUTCOMES, TrialResult
from server.sim.trial import Tick as SimTick
from study_protocol.loader import protocol_from_json, protocol_hash, protocol_json
from study_protocol.schedule import TrialSpec, between_partner, between_view, schedule_for, start_alpha
from study_protocol.schema import Protocol, Question

ANSWER_COLUMNS: tuple[str, ...] = ("q1", "q2")  # the protocol's first and second question, in order


class InvalidAnswer(ValueError):
    """An answer that is not one of the question's option values."""


class DuplicateAnswer(ValueError):
    """A different answer for a trial that was already answered."""


class TrialAlreadyEnded(ValueError):
    """A trial that ended already, asked to end with another outcome."""


class DuplicateParticipant(ValueError):
    """An external id (e.g. a Prolific PID) that already joined this study."""


# --- helpers -----------------------------------------------------------------------------------
def _insert(s: Session, model):
    """INSERT that knows ON CONFLICT, for the session's backend."""
    dialect = s.get_bind().dialect.name
    if dialect == "postgresql":
        return postgresql.insert(model)
    if dialect == "sqlite":
        return sqlite.insert(model)
    raise NotImplementedError(f"backend {dialect!r}")


@functools.lru_cache(maxsize=32)
def _protocol(text: str) -> Protocol:
    return protocol_from_json(text)


@functools.lru_cache(maxsize=1024)
def _schedule(text: str, seed: int, key: str, view: str | None = None,
              partner: str | None = None) -> tuple[TrialSpec, ...]:
    return tuple(schedule_for(_protocol(text), seed, key, participant_view=view, participant_partner=partner))


def questions(protocol: Protocol) -> dict[str, Question]:
    """The stored answer columns and their questions: q1 -> first question, q2 -> second."""
    return dict(zip(ANSWER_COLUMNS, protocol.questionnaire, strict=False))


# --- studies -----------------------------------------------------------------------------------
def create_study(s: Session, protocol: Protocol, *, seed: int, name: str | None = None,
                 status: str = "open") -> Study:
    """A new study running ``protocol`` (stored as canonical JSON with its SHA-256)."""
    if status not in STUDY_STATUSES:
        raise ValueError(f"study status {status!r} is not one of {', '.join(STUDY_STATUSES)}")
    if len(protocol.questionnaire) != len(ANSWER_COLUMNS):
        raise ValueError(f"the protocol has {len(protocol.questionnaire)} question(s); storage keeps "
                         f"exactly {len(ANSWER_COLUMNS)} answers per trial ({', '.join(ANSWER_COLUMNS)})")
    study = Study(name=name or protocol.study.name, protocol_json=protocol_json(protocol),
                  protocol_hash=protocol_hash(protocol), seed=int(seed), status=status)
    s.add(study)
    s.flush()
    return study


def get_protocol(study: Study) -> Protocol:
    """The study's protocol, as stored."""
    return _protocol(study.protocol_json)


def study_by_id(s: Session, study_id: int) -> Study | None:
    return s.get(Study, study_id)


def study_by_link_token(s: Session, token: str) -> Study | None:
    if not token:
        return None
    return s.scalar(select(Study).where(Study.study_link_token == token))


def list_studies(s: Session) -> list[Study]:
    return list(s.scalars(select(Study).order_by(Study.id)))


def set_study_status(s: Session, study: Study, status: str) -> Study:
    if status not in STUDY_STATUSES:
        raise ValueError(f"study status {status!r} is not one of {', '.join(STUDY_STATUSES)}")
    study.status = status
    s.flush()
    return study


# --- participants ------------------------------------------------------------------------------
def create_participant(s: Session, study: Study, *, label: str | None = None, external_id: str | None = None,
                       simulated: bool = False, pilot: bool = False,
                       human_alpha: float | None = None, human_params: dict | None = None) -> Participant:
    """A new participant with a fresh public id and access token (`pilot`: the experimenter's preview;
    `human_alpha`: a simulated participant's own selfishness, its driver model's, recorded for the
    estimate's analysis; `human_params`: a simulated participant's driver model parameters, stored as
    JSON; in a design with the view between participants, their view)."""
    if human_alpha is not None and not (simulated and 0.0 <= human_alpha <= 1.0):
        raise ValueError("human_alpha is a simulated participant's selfishness, in [0, 1]")
    if human_params is not None and not simulated:
        raise ValueError("human_params are a simulated participant's driver model parameters")
    if external_id is not None:
        if not external_id:
            raise ValueError("external id is empty")
        if participant_by_external_id(s, study, external_id) is not None:
            raise DuplicateParticipant(f"external id {external_id!r} already joined study {study.id}")
    protocol = get_protocol(study)
    view = partner = None
    between_partners = protocol.human_partners and protocol.pairing_settings.design == "between"
    if protocol.view.design == "between" or between_partners:
        # join order within the study: permuted blocks keep the views (partners) balanced over participants
        ordinal = s.scalar(select(func.count()).select_from(Participant).where(Participant.study_id == study.id))
        if protocol.view.design == "between":
            view = between_view(protocol, int(study.seed), int(ordinal or 0))
        if between_partners:
            partner = between_partner(protocol, int(study.seed), int(ordinal or 0))
    p = Participant(study=study, label=label, external_id=external_id, simulated=bool(simulated), pilot=bool(pilot),
                    human_alpha=None if human_alpha is None else float(human_alpha), view=view, partner=partner,
                    human_params=None if human_params is None else json.dumps(human_params, sort_keys=True,
                                                                              allow_nan=False))
    s.add(p)
    s.flush()
    return p


def participant_by_token(s: Session, token: str) -> Participant | None:
    if not token:
        return None
    return s.scalar(select(Participant).where(Participant.token == token))


def participant_by_public_id(s: Session, public_id: str) -> Participant | None:
    return s.scalar(select(Participant).where(Participant.public_id == public_id))


def participant_by_external_id(s: Session, study: Study, external_id: str) -> Participant | None:
    return s.scalar(select(Participant).where(Participant.study_id == study.id,
                                              Participant.external_id == external_id))


def record_consent(s: Session, participant: Participant, at: datetime | None = None) -> Participant:
    """Consent time (first consent kept)."""
    if participant.consent_at is None:
        participant.consent_at = at or utcnow()
        s.flush()
    return participant


def record_demographics(s: Session, participant: Participant, *, gender: str | None, age: int | None,
                        driving_licence: bool | None) -> Participant:
    if age is not None and (isinstance(age, bool) or not isinstance(age, int) or not 0 <= age <= 150):
        raise ValueError(f"age {age!r} is not a whole number of years in [0, 150]")
    participant.gender, participant.age, participant.driving_licence = gender, age, driving_licence
    s.flush()
    return participant


def set_step(s: Session, participant: Participant, step: str, *,
             current_trial_index: int | None = None) -> Participant:
    """Where the participant is in the flow; the API's state machine decides which moves are legal.

    Moving to "done" stamps ``completed_at`` (`complete_participant` also sets the completion code)."""
    participant.step = step
    if current_trial_index is not None:
        participant.current_trial_index = current_trial_index
    participant.last_seen_at = utcnow()
    if step == "done" and participant.completed_at is None:
        participant.completed_at = participant.last_seen_at
    s.flush()
    return participant


def complete_participant(s: Session, participant: Participant) -> str:
    """Mark the participant done and return their completion code (kept if already set).

    The code is the protocol's fixed one when it has one (crowdsourcing.completion_code), else new.
    """
    if participant.completion_code is None:
        fixed = get_protocol(participant.study).crowdsourcing.completion_code
        participant.completion_code = fixed or secrets.token_hex(4).upper()
    if participant.completed_at is None:
        participant.completed_at = utcnow()
    participant.step = "done"
    s.flush()
    return participant.completion_code


def touch(s: Session, participant: Participant) -> None:
    participant.last_seen_at = utcnow()
    s.flush()


def schedule_of(participant: Participant) -> list[TrialSpec]:
    """The participant's trials in order (practice first), regenerated from the stored seed and key."""
    study = participant.study
    return list(_schedule(study.protocol_json, int(study.seed), participant.public_id, participant.view,
                          participant.partner))


# --- trials ------------------------------------------------------------------------------------
def start_trial(s: Session, participant: Participant, spec: TrialSpec, *, planner_mode: str,
                world: str, safety: str | None = None, tiebreak_seed: int | None = None,
                planner_budget_s: float | None = None, node_id: str | None = None) -> Trial:
    """The trial row of ``spec`` for this participant, created on the first call (by ``node_id``,
    the server node that runs it). ``tiebreak_seed`` and ``planner_budget_s`` are what the runner
    gives the robot (its tie-break generator's seed, paper mode's budget per call), recorded for
    `merge-study replay`."""
    if world not in WORLDS:
        raise ValueError(f"world {world!r} is not one of {', '.join(WORLDS)}")
    s.flush()  # the participant needs its id
    where = and_(Trial.participant_id == participant.id, Trial.index == spec.index)
    existing = s.scalar(select(Trial).where(where))
    if existing is not None:
        return existing
    s.execute(
        _insert(s, Trial).values(
            participant_id=participant.id, index=spec.index, practice=spec.practice,
            road_length_m=float(spec.road_length_m), alpha=float(spec.alpha), adaptive_rule=spec.adaptive,
            seed=int(spec.seed),
            robot_colour=spec.robot_colour, human_lane=int(spec.human_lane), robot_lane=int(spec.robot_lane),
            human_speed_mps=float(spec.human_speed_mps), robot_speed_mps=float(spec.robot_speed_mps),
            planner_mode=planner_mode, safety=safety, world=world, view=spec.view, started_at=utcnow(),
            node_id=node_id, partner=spec.partner,
            tiebreak_seed=None if tiebreak_seed is None else int(tiebreak_seed),
            planner_budget_s=None if planner_budget_s is None else float(planner_budget_s),
        ).on_conflict_do_nothing(index_elements=["participant_id", "index"])
    )
    return s.scalars(select(Trial).where(where)).one()


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


def _opt_int(v) -> int | None:
    return None if v is None else int(v)


def _opt_bool(v) -> bool | None:
    return None if v is None else bool(v)


def tick_row(trial_id: int, tick: SimTick) -> dict:
    """The ``ticks`` row of one simulation tick."""
    row = {"trial_id": int(trial_id), "tick": int(tick.tick), "t": float(tick.t)}
    for agent in ("human", "robot"):
        car = getattr(tick, agent)
        row[f"{agent}_y"] = None if car is None else float(car.y)
        row[f"{agent}_x"] = None if car is None else float(car.x)
        row[f"{agent}_v"] = None if car is None else float(car.v)
        row[f"{agent}_lane"] = _opt_int(getattr(tick, f"{agent}_lane"))
        row[f"{agent}_action"] = getattr(tick, f"{agent}_action")
        row[f"{agent}_reward"] = float(getattr(tick, f"{agent}_reward"))
    planner = tick.planner or {}
    row.update(keys=tick.keys or "", partner_keys=tick.partner_keys, collision=bool(tick.collision),
               world_collision=bool(tick.world_collision),
               planner_value=_opt_float(planner.get("value")),
               planner_elapsed_ms=_opt_float(planner.get("elapsed_ms")),
               planner_exact=_opt_bool(planner.get("exact")), planner_nodes=_opt_int(planner.get("nodes")),
               safety_override=_opt_bool(planner.get("safety_override")),
               safety_rejected=planner.get("safety_rejected"),
               safety_response=planner.get("safety_response"),
               planner_replayable=_opt_bool(planner.get("replayable")),
               tiebreak_state=planner.get("tiebreak_state"),
               estimate_mean=_opt_float(planner.get("estimate_mean")),
               estimate=None if planner.get("estimate") is None else json.dumps(planner["estimate"]),
               estimate_updated=_opt_bool(planner.get("estimate_updated")),
               estimator_ms=_opt_float(planner.get("estimator_ms")),
               robot_alpha=_opt_float(planner.get("robot_alpha")))
    return row


@functools.lru_cache(maxsize=4)
def _tick_insert(dialect: str):
    """The ticks' INSERT ... ON CONFLICT DO NOTHING on the table itself (Core: no ORM bulk layer, about
    half the CPU of an ORM insert per batch; benchmarks/tick_path.py), built once per backend."""
    table = Tick.__table__
    if dialect == "postgresql":
        stmt = postgresql.insert(table)
    elif dialect == "sqlite":
        stmt = sqlite.insert(table)
    else:
        raise NotImplementedError(f"backend {dialect!r}")
    return stmt.on_conflict_do_nothing(index_elements=["trial_id", "tick"])


def store_ticks(conn: Connection, trial_id: int, ticks: Sequence[SimTick]) -> None:
    """Store ticks of a trial in one statement on a connection (in its transaction); ticks already
    stored are left as they are. The session worker's writer stores its batches this way."""
    rows = [tick_row(trial_id, t) for t in ticks]
    if rows:
        conn.execute(_tick_insert(conn.dialect.name), rows)


def add_ticks(s: Session, trial_id: int, ticks: Sequence[SimTick]) -> None:
    """Store ticks of a trial in one statement, in the session's transaction; ticks already stored are
    left as they are. Pending ORM changes are flushed first (a Core statement does not autoflush)."""
    s.flush()
    store_ticks(s.connection(), trial_id, ticks)


def finish_trial(s: Session, trial_id: int, result: TrialResult | None, *, outcome: str | None = None) -> Trial:
    """End a trial with its result (``outcome`` overrides the result's); see the module docstring."""
    final = outcome if outcome is not None else (result.outcome if result is not None else None)
    if final is None:
        raise ValueError("finish_trial needs a result or an outcome")
    if final not in OUTCOMES:
        raise ValueError(f"outcome {final!r} is not one of {', '.join(OUTCOMES)}")
    if result is None and final != "aborted":
        raise ValueError(f"outcome {final!r} needs the trial's result; only 'aborted' can be stored without one")
    if result is not None:
        values = dict(
            collision=bool(result.collision), duration_s=float(result.duration_s),
            collision_cause=result.collision_cause,
            human_success=bool(result.human.success), robot_success=bool(result.robot.success),
            human_merge_time_s=_opt_float(result.human.merge_time_s),
            robot_merge_time_s=_opt_float(result.robot.merge_time_s),
            human_reward=float(result.human.reward), robot_reward=float(result.robot.reward),
        )
    else:  # the runner is gone: what its flushed ticks say; success and merge times stay unknown
        sums = s.execute(select(func.sum(Tick.human_reward), func.sum(Tick.robot_reward), func.max(Tick.t),
                                func.count(), func.sum(case((Tick.collision, 1), else_=0)))
                         .where(Tick.trial_id == trial_id)).one()
        values = dict(human_reward=float(sums[0] or 0.0), robot_reward=float(sums[1] or 0.0),
                      duration_s=float(sums[2] or 0.0), collision=bool(sums[4] or 0))
    crit = result.criticality if result is not None and result.criticality is not None else None
    if crit is None:  # no result (or one made without the measures): from the stored ticks
        crit = stored_criticality(s, trial_id)
    if crit is not None:
        values.update(crit.as_dict())
    s.flush()
    done = s.execute(
        update(Trial).where(Trial.id == trial_id, Trial.outcome.is_(None))
        .values(outcome=final, ended_at=utcnow(), **values)
        .execution_options(synchronize_session=False)
    )
    trial = s.get(Trial, trial_id, populate_existing=True)
    if trial is None:
        raise LookupError(f"no trial with id {trial_id}")
    if done.rowcount == 0 and trial.outcome != final and final != "aborted":
        raise TrialAlreadyEnded(f"trial {trial_id} (index {trial.index}) already ended as {trial.outcome!r}; "
                                f"not changed to {final!r}")
    return trial


# a pair's drive (issue 29), seen from the second participant's side: the two cars swapped
_SWAPPED = (("human_success", "robot_success"), ("human_merge_time_s", "robot_merge_time_s"),
            ("human_reward", "robot_reward"))
_SHARED = ("collision", "duration_s", "min_ttc_s", "min_time_headway_s", "pet_s", "min_lateral_gap_m",
           "min_longitudinal_gap_m", "max_drac_mps2")
_CAUSE_SWAPPED = {"robot": "human", "human": "robot", "both": "both", None: None}


def end_linked_trials(s: Session, drive: Trial) -> list[Trial]:
    """End the rows that share `drive`'s record of ticks (the second participant of a pair's drive:
    `drive_trial_id`), with its outcome and measures seen from their side (human and robot swapped),
    in the caller's transaction. Returns the rows ended now."""
    rows = s.scalars(select(Trial).where(Trial.drive_trial_id == drive.id, Trial.outcome.is_(None))).all()
    for row in rows:
        values = {c: getattr(drive, c) for c in _SHARED}
        for a, b in _SWAPPED:
            values[a], values[b] = getattr(drive, b), getattr(drive, a)
        values["collision_cause"] = _CAUSE_SWAPPED.get(drive.collision_cause, drive.collision_cause)
        s.execute(update(Trial).where(Trial.id == row.id, Trial.outcome.is_(None))
                  .values(outcome=drive.outcome, ended_at=utcnow(), **values)
                  .execution_options(synchronize_session=False))
        s.refresh(row)
    return list(rows)


def pair_trials(s: Session, host_trial_id: int, guest_trial_id: int, *, host_wait_s: float,
                guest_wait_s: float) -> None:
    """Two participants paired in the lobby (issue 29): the first's row (`host`) holds the drive; the
    second's points at it and takes its start state seen from the second's side (its car is the drive's
    "robot" car: lanes and speeds swapped; the other car's colour is the drive's robot colour)."""
    host, guest = s.get(Trial, host_trial_id), s.get(Trial, guest_trial_id)
    host.partner, host.partner_participant_id, host.lobby_wait_s = "human", guest.participant_id, float(host_wait_s)
    guest.partner, guest.partner_participant_id, guest.lobby_wait_s = "human", host.participant_id, float(guest_wait_s)
    guest.drive_trial_id = host.id
    for column in ("road_length_m", "alpha", "adaptive_rule", "seed", "robot_colour", "planner_mode", "safety",
                   "tiebreak_seed", "planner_budget_s", "world", "node_id"):
        setattr(guest, column, getattr(host, column))
    guest.human_lane, guest.robot_lane = host.robot_lane, host.human_lane
    guest.human_speed_mps, guest.robot_speed_mps = host.robot_speed_mps, host.human_speed_mps


def fall_back(s: Session, trial_id: int, wait_s: float) -> None:
    """A human-partner trial that found no partner within the lobby's timeout: driven with the robot."""
    trial = s.get(Trial, trial_id)
    trial.partner, trial.lobby_wait_s = "fallback", float(wait_s)


@dataclass(frozen=True)
class _StoredTick:
    t: float
    human: CarState | None
    robot: CarState | None


def stored_criticality(s: Session, trial_id: int) -> Criticality | None:
    """The trial's criticality measures (server/sim/criticality.py) from its stored ticks and its
    study's protocol; None for a trial without ticks (or no such trial)."""
    trial = s.get(Trial, trial_id)
    if trial is None:
        return None
    rows = s.execute(select(Tick.t, Tick.human_y, Tick.human_x, Tick.human_v, Tick.robot_y, Tick.robot_x,
                            Tick.robot_v).where(Tick.trial_id == trial_id).order_by(Tick.tick)).all()
    if not rows:
        return None

    def car(y, x, v) -> CarState | None:
        return None if y is None or x is None or v is None else CarState(float(y), float(x), float(v))

    ticks = [_StoredTick(float(r[0]), car(*r[1:4]), car(*r[4:7])) for r in rows]
    return criticality(TaskModel.from_protocol(get_protocol(trial.participant.study)), ticks)


def backfill_criticality(s: Session, study: Study | None = None) -> int:
    """Compute and store the measures of every ended trial (of `study`, else of all) stored before them
    (``min_lateral_gap_m`` NULL, which every computed trial with ticks has); returns how many were
    filled. Idempotent: a filled trial is never written again."""
    q = select(Trial.id).where(Trial.outcome.is_not(None), Trial.min_lateral_gap_m.is_(None)).order_by(Trial.id)
    if study is not None:
        q = q.join(Participant).where(Participant.study_id == study.id)
    filled = 0
    for trial_id in list(s.scalars(q)):
        crit = stored_criticality(s, trial_id)
        if crit is None or crit.min_lateral_gap_m is None:
            continue
        s.execute(update(Trial).where(Trial.id == trial_id, Trial.min_lateral_gap_m.is_(None))
                  .values(**crit.as_dict()).execution_options(synchronize_session=False))
        filled += 1
    s.flush()
    return filled


def _check_answer(column: str, question: Question, value) -> None:
    allowed = [o.value for o in question.options]
    described = ", ".join(f"{o.value} ({o.label})" for o in question.options)
    if isinstance(value, bool) or not isinstance(value, int) or value not in allowed:
        raise InvalidAnswer(f"answer {value!r} to {column} ({question.text!r}) is not one of the options: {described}")


def record_response(s: Session, trial: Trial, *, q1: int, q2: int, response_time_s: float | None) -> Response:
    """Store the answers to a trial's questions; see the module docstring for repeats."""
    qs = questions(get_protocol(trial.participant.study))
    for column, value in (("q1", q1), ("q2", q2)):
        if column not in qs:
            raise InvalidAnswer(f"the protocol has no question for {column}")
        _check_answer(column, qs[column], value)
    if response_time_s is not None:
        if isinstance(response_time_s, bool) or not isinstance(response_time_s, int | float) \
                or not math.isfinite(response_time_s) or response_time_s < 0:
            raise InvalidAnswer(f"response time {response_time_s!r} s is not a non-negative number of seconds")
        response_time_s = float(response_time_s)
    s.flush()
    s.execute(
        _insert(s, Response).values(trial_id=trial.id, q1=q1, q2=q2, response_time_s=response_time_s,
                                    created_at=utcnow())
        .on_conflict_do_nothing(index_elements=["trial_id"])
    )
    row = s.scalars(select(Response).where(Response.trial_id == trial.id)
                    .execution_options(populate_existing=True)).one()
    if (row.q1, row.q2) != (q1, q2):
        raise DuplicateAnswer(f"trial {trial.index} of participant {trial.participant.public_id} was already "
                              f"answered (q1={row.q1}, q2={row.q2}); the different answer (q1={q1}, q2={q2}) "
                              "is refused")
    return row


def log_event(s: Session, participant: Participant, kind: str, detail: str = "",
              trial: Trial | None = None) -> Event:
    if not kind:
        raise ValueError("event kind is empty")
    s.flush()
    event = Event(participant_id=participant.id, trial_id=None if trial is None else trial.id, kind=kind,
                  detail=detail or "", at=utcnow())
    s.add(event)
    s.flush()
    return event


def trials_of(s: Session, participant: Participant) -> list[Trial]:
    return list(s.scalars(select(Trial).where(Trial.participant_id == participant.id).order_by(Trial.index)))


def trial_by_index(s: Session, participant: Participant, index: int) -> Trial | None:
    return s.scalar(select(Trial).where(Trial.participant_id == participant.id, Trial.index == index))


def ticks_of(s: Session, trial_id: int) -> list[Tick]:
    return list(s.scalars(select(Tick).where(Tick.trial_id == trial_id).order_by(Tick.tick)))


def events_of(s: Session, participant: Participant) -> list[Event]:
    return list(s.scalars(select(Event).where(Event.participant_id == participant.id)
                          .order_by(Event.at, Event.id)))


def unfinished_trials(s: Session, study: Study | None = None) -> list[Trial]:
    """Trials started and not ended (running now, or left behind by a crash)."""
    q: Select = select(Trial).where(Trial.outcome.is_(None)).order_by(Trial.id)
    if study is not None:
        q = q.join(Participant).where(Participant.study_id == study.id)
    return list(s.scalars(q))


# --- admin page --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParticipantProgress:
    participant_id: int
    public_id: str
    label: str | None
    external_id: str | None
    simulated: bool
    step: str
    current_trial_index: int
    trials_total: int  # practice included
    trials_started: int
    trials_ended: int
    responses: int
    completed: bool
    created_at: datetime
    last_seen_at: datetime | None


def participant_progress(s: Session, study: Study) -> list[ParticipantProgress]:
    """Every participant of the study with how far they got, oldest first."""
    protocol = get_protocol(study)
    total = protocol.schedule.trials + protocol.schedule.practice_trials
    trials = (select(Trial.participant_id.label("pid"), func.count().label("started"),
                     func.count(Trial.outcome).label("ended"), func.count(Response.id).label("answered"))
              .outerjoin(Response, Response.trial_id == Trial.id).group_by(Trial.participant_id).subquery())
    rows = s.execute(
        select(Participant, trials.c.started, trials.c.ended, trials.c.answered)
        .outerjoin(trials, trials.c.pid == Participant.id)
        .where(Participant.study_id == study.id).order_by(Participant.id)
    ).all()
    return [ParticipantProgress(
        participant_id=p.id, public_id=p.public_id, label=p.label, external_id=p.external_id,
        simulated=p.simulated, step=p.step, current_trial_index=p.current_trial_index, trials_total=total,
        trials_started=started or 0, trials_ended=ended or 0, responses=answered or 0,
        completed=p.completed_at is not None, created_at=p.created_at, last_seen_at=p.last_seen_at,
    ) for p, started, ended, answered in rows]


@dataclass(frozen=True)
class ConditionCount:
    road_length_m: float
    alpha: float
    started: int
    ended: int
    completed: int
    collision: int
    timeout: int
    aborted: int
    collision_robot: int = 0  # collisions the robot caused, alone or with the human (server/sim/attribution.py)
    collision_human: int = 0  # collisions the human alone caused
    adaptive_rule: str | None = None  # an adaptive condition's rule; alpha is then the robot's start alpha


def condition_counts(s: Session, study: Study, *, include_practice: bool = False,
                     include_simulated: bool = False) -> list[ConditionCount]:
    """Trials per condition of the study's design (zero rows included), road length major."""
    q = (select(Trial.road_length_m, Trial.alpha, Trial.adaptive_rule, func.count(), func.count(Trial.outcome),
                *(func.sum(case((Trial.outcome == o, 1), else_=0)) for o in ("completed", "collision", "timeout",
                                                                             "aborted")),
                func.sum(case((Trial.collision_cause.in_(("robot", "both")), 1), else_=0)),
                func.sum(case((Trial.collision_cause == "human", 1), else_=0)))
         .join(Participant).where(Participant.study_id == study.id, Participant.withdrawn_at.is_(None))
         .group_by(Trial.road_length_m, Trial.alpha, Trial.adaptive_rule))
    if not include_practice:
        q = q.where(Trial.practice.is_(False))
    if not include_simulated:  # the experimenter's pilots are counted with the bots
        q = q.where(Participant.simulated.is_(False), Participant.pilot.is_(False))
    found = {(r[0], r[1], r[2]): r[3:] for r in s.execute(q)}
    out = []
    protocol = get_protocol(study)
    for cond in protocol.conditions.all():
        alpha = start_alpha(protocol, cond)
        c = found.pop((cond.road_length_m, alpha, cond.rule), (0,) * 8)
        out.append(ConditionCount(cond.road_length_m, alpha, *(int(v or 0) for v in c), adaptive_rule=cond.rule))
    for (road, alpha, rule), c in sorted(found.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2] or "")):
        # e.g. the practice condition, if outside the design
        out.append(ConditionCount(road, alpha, *(int(v or 0) for v in c), adaptive_rule=rule))
    return out


@dataclass(frozen=True)
class CriticalitySummary:
    """The criticality measures of one condition's ended trials (server/sim/criticality.py)."""

    trials: int  # ended trials with the measures computed
    ttc_trials: int  # of them, trials with a min TTC (the cars closed in one band)
    min_ttc_median_s: float | None  # median min TTC over the ttc_trials
    ttc_critical: int  # trials whose min TTC was below TTC_CRITICAL_S
    ttc_critical_share: float | None  # ttc_critical / trials
    pet_median_s: float | None  # median PET at the merge over the trials that have one
    max_drac_median_mps2: float | None  # median max DRAC over the trials that have one
    min_longitudinal_gap_median_m: float | None  # median over the trials that have one


def _median(values: list[float]) -> float | None:
    return float(statistics.median(values)) if values else None


def condition_criticality(s: Session, study: Study, *, include_practice: bool = False,
                          include_simulated: bool = False) -> dict[tuple[float, float, str | None], CriticalitySummary]:
    """Per condition (road length, alpha, adaptive rule), the same trials as `condition_counts`: the
    summary of the criticality measures of those that ended with them computed."""
    q = (select(Trial.road_length_m, Trial.alpha, Trial.adaptive_rule, Trial.min_ttc_s, Trial.pet_s,
                Trial.max_drac_mps2, Trial.min_longitudinal_gap_m)
         .join(Participant).where(Participant.study_id == study.id, Participant.withdrawn_at.is_(None),
                                  Trial.outcome.is_not(None), Trial.min_lateral_gap_m.is_not(None)))
    if not include_practice:
        q = q.where(Trial.practice.is_(False))
    if not include_simulated:
        q = q.where(Participant.simulated.is_(False), Participant.pilot.is_(False))
    groups: dict[tuple, list] = {}
    for road, alpha, rule, *measures in s.execute(q):
        groups.setdefault((road, alpha, rule), []).append(measures)
    out = {}
    for key, rows in groups.items():
        ttc, pet, drac, lon = ([r[i] for r in rows if r[i] is not None] for i in range(4))
        critical = sum(t < TTC_CRITICAL_S for t in ttc)
        out[key] = CriticalitySummary(trials=len(rows), ttc_trials=len(ttc), min_ttc_median_s=_median(ttc),
                                      ttc_critical=critical, ttc_critical_share=critical / len(rows),
                                      pet_median_s=_median(pet), max_drac_median_mps2=_median(drac),
                                      min_longitudinal_gap_median_m=_median(lon))
    return out


def create_admin(s: Session, username: str, password_hash: str) -> Admin:
    if not username or not password_hash:
        raise ValueError("an admin needs a username and a password hash")
    admin = Admin(username=username, password_hash=password_hash)
    s.add(admin)
    s.flush()
    return admin


def admin_by_username(s: Session, username: str) -> Admin | None:
    return s.scalar(select(Admin).where(Admin.username == username))


def count_admins(s: Session) -> int:
    return int(s.scalar(select(func.count()).select_from(Admin)) or 0)


__all__ = [
    "ANSWER_COLUMNS", "MEASURES", "ConditionCount", "CriticalitySummary", "DuplicateAnswer", "DuplicateParticipant",
    "InvalidAnswer",
    "ParticipantProgress", "TrialAlreadyEnded", "add_ticks", "admin_by_username", "backfill_criticality",
    "complete_participant",
    "condition_counts", "condition_criticality", "count_admins", "create_admin", "create_participant",
    "create_study", "events_of",
    "finish_trial", "get_protocol", "list_studies", "log_event", "participant_by_external_id",
    "participant_by_public_id", "participant_by_token", "participant_progress", "questions", "record_consent",
    "record_demographics", "record_response", "schedule_of", "set_step", "set_study_status", "start_trial",
    "stored_criticality",
    "study_by_id", "study_by_link_token", "tick_row", "ticks_of", "touch", "trial_by_index", "trials_of",
    "unfinished_trials",
]
