"""Stored trials: a filterable table, and one trial with its answers and its ticks for the replay."""

from __future__ import annotations

import json
from typing import Literal

from fastapi import APIRouter, Query, Request
from sqlalchemy import func, or_, select

from server.api.admin.context import fail
from server.api.admin.dashboard import abort_reasons
from server.api.admin.schemas import (
    AnswerOut,
    DriveCar,
    DriveOut,
    ReplayConfig,
    TrialDetailOut,
    TrialRow,
    TrialsOut,
)
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study
from server.api.guards import INT32_MAX, DbId, QueryBool
from server.db import queries
from server.db.models import Event, Participant, Response, Study, Tick, Trial
from server.sim.criticality import MEASURES
from study_protocol.schema import Protocol

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)

TICK_COLUMNS = ("tick", "t", "human_y", "human_x", "human_v", "human_lane", "robot_y", "robot_x", "robot_v",
                "robot_lane", "human_action", "robot_action", "keys", "human_reward", "robot_reward", "collision",
                "planner_elapsed_ms", "safety_override", "safety_rejected", "safety_response",
                "estimate_mean", "robot_alpha", "partner_keys")


def _answers(protocol: Protocol, response: Response | None) -> list[AnswerOut]:
    if response is None:
        return []
    out = []
    for column, q in queries.questions(protocol).items():
        value = getattr(response, column)
        label = next((o.label for o in q.options if o.value == value), str(value))
        out.append(AnswerOut(column=column, question=q.text, value=value, label=label))
    return out


def _row(t: Trial, p: Participant, r: Response | None, protocol: Protocol,
         partners: dict[int, str] | None = None) -> TrialRow:
    return TrialRow(
        trial_id=t.id, study_id=p.study_id, public_id=p.public_id, label=p.label, simulated=p.simulated,
        index=t.index, practice=t.practice, road_length_m=t.road_length_m, alpha=t.alpha,
        adaptive_rule=t.adaptive_rule,
        robot_colour=t.robot_colour, planner_mode=t.planner_mode, world=t.world, view=t.view, safety=t.safety,
        input_device=t.input_device, input_mapping=t.input_mapping,
        outcome=t.outcome, collision=t.collision, collision_cause=t.collision_cause,
        human_success=t.human_success, robot_success=t.robot_success,
        human_merge_time_s=t.human_merge_time_s, robot_merge_time_s=t.robot_merge_time_s,
        human_reward=t.human_reward, robot_reward=t.robot_reward, duration_s=t.duration_s,
        **{m: getattr(t, m) for m in MEASURES},
        answers=_answers(protocol, r), response_time_s=None if r is None else r.response_time_s,
        started_at=t.started_at, ended_at=t.ended_at,
        partner=t.partner, partner_public_id=(partners or {}).get(t.partner_participant_id),
        drive_trial_id=t.drive_trial_id, partner_left_tick=t.partner_left_tick, left_tick=t.left_tick,
        lobby_wait_s=t.lobby_wait_s)


def _partner_ids(s, trials) -> dict[int, str]:
    """The public ids of the trials' partners (issue 29), by participant id."""
    ids = {t.partner_participant_id for t in trials if t.partner_participant_id is not None}
    if not ids:
        return {}
    return dict(s.execute(select(Participant.id, Participant.public_id).where(Participant.id.in_(ids))).all())


@router.get("/studies/{study_id}/trials", response_model=TrialsOut, responses=ERRORS)
def list_trials(
    study_id: DbId, admin: CurrentAdmin, request: Request,
    participant: str | None = Query(None, max_length=200, description="public id (or its start) or label contains"),
    outcome: Literal["completed", "collision", "timeout", "aborted", "running"] | None = None,
    practice: Literal["all", "exclude", "only"] = "all",
    road_length_m: float | None = Query(None, ge=0, le=1e6),
    alpha: float | None = Query(None, ge=0, le=1, description="the robot's alpha: fixed-alpha trials only, unless "
                                "adaptive_rule is given too (then the adaptive trials that started at it)"),
    adaptive_rule: Literal["complement", "match", "fixed"] | None = Query(
        None, description="adaptive trials of this rule only (their alpha is the robot's at the start)"),
    answered: QueryBool | None = None,
    simulated: QueryBool | None = None,
    limit: int = Query(200, ge=1, le=2000),
    offset: int = Query(0, ge=0, le=INT32_MAX),
) -> TrialsOut:
    """The study's trials, newest participant first, each with its outcome, measures and answers."""
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        protocol = queries.get_protocol(study)
        where = [Participant.study_id == study.id]
        if participant:
            text = participant.strip()
            where.append(or_(Participant.public_id.startswith(text.lower(), autoescape=True),
                             Participant.label.contains(text, autoescape=True),
                             Participant.external_id == text))
        if outcome == "running":
            where.append(Trial.outcome.is_(None))
        elif outcome is not None:
            where.append(Trial.outcome == outcome)
        if practice != "all":
            where.append(Trial.practice.is_(practice == "only"))
        if road_length_m is not None:
            where.append(Trial.road_length_m == road_length_m)
        if adaptive_rule is not None:
            where.append(Trial.adaptive_rule == adaptive_rule)
        elif alpha is not None:  # a fixed alpha: an adaptive robot that started at it is another condition
            where.append(Trial.adaptive_rule.is_(None))
        if alpha is not None:
            where.append(func.abs(Trial.alpha - alpha) < 1e-9)
        if answered is not None:
            where.append(Response.id.is_not(None) if answered else Response.id.is_(None))
        if simulated is not None:
            where.append(Participant.simulated.is_(simulated))
        base = (select(Trial, Participant, Response).join(Participant, Participant.id == Trial.participant_id)
                .outerjoin(Response, Response.trial_id == Trial.id).where(*where))
        total = s.scalar(select(func.count()).select_from(base.subquery()))
        rows = s.execute(base.order_by(Participant.id.desc(), Trial.index).limit(limit).offset(offset)).all()
        partners = _partner_ids(s, [t for t, _, _ in rows])
        return TrialsOut(total=total or 0, offset=offset, limit=limit,
                         rows=[_row(t, p, r, protocol, partners) for t, p, r in rows])


@router.get("/trials/{trial_id}", response_model=TrialDetailOut, responses=ERRORS)
def trial_detail(trial_id: DbId, admin: CurrentAdmin, request: Request) -> TrialDetailOut:
    """One stored trial for the replay: its row and answers, the renderer's configuration, its events,
    and its ticks as arrays (``ticks["human_y"][i]`` is the human car's y at tick ``ticks["tick"][i]``)."""
    with request.app.state.db.session() as s:
        found = s.execute(select(Trial, Participant, Response, Study)
                          .join(Participant, Participant.id == Trial.participant_id)
                          .join(Study, Study.id == Participant.study_id)
                          .outerjoin(Response, Response.trial_id == Trial.id).where(Trial.id == trial_id)).first()
        if found is None:
            raise fail(404, "unknown_trial", f"no trial with id {trial_id}")
        t, p, r, study = found
        protocol = queries.get_protocol(study)
        partners = _partner_ids(s, [t])
        # a pair's second participant: the drive's record is the first's row (its ticks, its side)
        record = s.get(Trial, t.drive_trial_id) if t.drive_trial_id is not None else t
        record = record or t  # the first's data deleted meanwhile: no ticks to show
        drive = _drive(s, t, p, record) if t.partner == "human" and t.partner_participant_id is not None else None
        ticks = s.scalars(select(Tick).where(Tick.trial_id == record.id).order_by(Tick.tick)).all()
        events = s.execute(select(Event.kind, Event.detail, Event.at).where(Event.trial_id == t.id)
                           .order_by(Event.at, Event.id)).all()
        reason = abort_reasons(s, [t.id])[t.id] if t.outcome == "aborted" else None
    config = ReplayConfig(
        road={"length_m": record.road_length_m, "lanes": protocol.road.lanes,
              "lane_width_m": protocol.road.lane_width_m},
        car={"length_m": protocol.car.length_m, "width_m": protocol.car.width_m},
        # goals are the other car's start lane (the cars swap lanes)
        human={"colour": protocol.start.human_colour, "goal_lane": record.robot_lane},
        robot={"colour": record.robot_colour, "goal_lane": record.human_lane},
        tick_s=protocol.dynamics.dt_s, view=t.view)
    columns: dict[str, list] = {c: [getattr(k, c) for k in ticks] for c in TICK_COLUMNS}
    # the robot's posterior over alpha_H per tick, on the protocol's grid (docs/task_model.md)
    columns["estimate"] = [None if k.estimate is None else json.loads(k.estimate) for k in ticks]
    config.estimator_grid = list(protocol.estimator.grid)
    event_rows = [{"kind": k, "detail": d, "at": at.isoformat()} for k, d, at in events]
    if reason is not None:
        event_rows.append({"kind": "abort_reason", "detail": reason, "at": (t.ended_at or t.started_at).isoformat()})
    return TrialDetailOut(trial=_row(t, p, r, protocol, partners), config=config, events=event_rows, ticks=columns,
                          drive=drive)


def _drive(s, t: Trial, p: Participant, record: Trial) -> DriveOut:
    """Whose car is whose in a pair's drive (issue 29): the record's participant drove the "human" car,
    the other the "robot" car (their keys: ticks.partner_keys)."""
    other = s.get(Participant, t.partner_participant_id)
    mine = DriveCar(public_id=p.public_id, label=p.label, trial_id=t.id, left_tick=t.left_tick)
    if t.drive_trial_id is None:  # this row is the record: this participant drove the "human" car
        guest_trial = s.scalar(select(Trial.id).where(Trial.drive_trial_id == t.id))
        theirs = DriveCar(public_id=None if other is None else other.public_id,
                          label=None if other is None else other.label, trial_id=guest_trial,
                          left_tick=t.partner_left_tick)
        return DriveOut(trial_id=t.id, human=mine, robot=theirs)
    theirs = DriveCar(public_id=None if other is None else other.public_id,
                      label=None if other is None else other.label,
                      trial_id=record.id if record is not t else None, left_tick=t.partner_left_tick)
    return DriveOut(trial_id=record.id, human=theirs, robot=mine)
