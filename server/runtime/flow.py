"""The participant's path through a study, as one state machine.

consent -> demographics -> instructions -> trial -> questions -> (trial -> questions)... -> debrief
(`declined` ends it for a participant who does not consent; `screened_out` right after the
demographics for one whose answers do not meet the protocol's [eligibility]; `withdrawn` at any step
for one who withdraws, `removed` for one whose data the experimenter deleted: server/db/rights.py).
The transitions below are the only way the flow moves; the HTTP routes and the driving socket call
them and nothing else changes `step`.
Every function takes an open SQLAlchemy session and leaves committing to the caller, so each request
is one transaction.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import func, or_, select
from sqlalchemy.orm import Session, object_session

from server.db import queries
from server.db.models import Node, Participant, Response, Trial, heartbeat_fresh, utcnow
from server.i18n import N_, choose_language, translate
from study_protocol import texts as protocol_texts
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

CONSENT, DEMOGRAPHICS, INSTRUCTIONS, TRIAL, QUESTIONS, DEBRIEF, DECLINED, SCREENED_OUT = (
    "consent", "demographics", "instructions", "trial", "questions", "debrief", "declined", "screened_out")
WITHDRAWN, REMOVED = "withdrawn", "removed"  # left the study: withdrew, or their data were deleted (db/rights.py)
FINISHED = (DEBRIEF, DECLINED, SCREENED_OUT, WITHDRAWN, REMOVED)

GENDERS: tuple[tuple[str, str], ...] = (
    ("female", N_("Female")), ("male", N_("Male")), ("non_binary", N_("Non-binary")),
    ("self_described", N_("Another gender")), ("prefer_not_to_say", N_("Prefer not to say")),
)
AGE_MIN, AGE_MAX = 18, 100


@dataclass
class FlowError(Exception):
    """A request that does not fit the participant's state; `status` is the HTTP status."""

    status: int
    code: str
    message: str
    step: str | None = None

    def __str__(self) -> str:
        return self.message


def protocol_of(p: Participant) -> Protocol:
    return queries.get_protocol(p.study)


def schedule(p: Participant) -> list[TrialSpec]:
    return queries.schedule_of(p)


def _expect(p: Participant, step: str) -> None:
    if p.step in FINISHED:
        raise FlowError(410, "finished", "this participant has finished the study", p.step)
    if p.step != step:
        raise FlowError(409, "wrong_step", f"the participant is at step {p.step!r}, not {step!r}", p.step)


def _touch(p: Participant) -> None:
    p.last_seen_at = utcnow()


# --- transitions --------------------------------------------------------------------------------

def consent(s: Session, p: Participant, agree: bool) -> None:
    _expect(p, CONSENT)
    _touch(p)
    if agree:
        p.consent_at = utcnow()
        p.step = DEMOGRAPHICS
    else:
        p.step = DECLINED
    queries.log_event(s, p, "consent" if agree else "declined")


def demographics(s: Session, p: Participant, *, gender: str, age: int, driving_licence: bool) -> None:
    _expect(p, DEMOGRAPHICS)
    if gender not in dict(GENDERS):
        raise FlowError(422, "invalid", f"gender must be one of {', '.join(dict(GENDERS))}")
    if not AGE_MIN <= age <= AGE_MAX:
        raise FlowError(422, "invalid", f"age must be between {AGE_MIN} and {AGE_MAX}")
    _touch(p)
    p.gender, p.age, p.driving_licence = gender, age, driving_licence
    proto = protocol_of(p)
    unmet = proto.eligibility.unmet(age=age, driving_licence=driving_licence)
    if unmet is None:
        p.step = INSTRUCTIONS
        return
    # thanked and ends here: no trial is created, and the code tells a crowdsourcing site apart
    p.step = SCREENED_OUT
    p.completion_code = proto.eligibility.completion_code or _completion_code(SCREENED_OUT_PREFIX)
    queries.log_event(s, p, "screened_out", unmet)


def instructions_read(s: Session, p: Participant) -> None:
    _expect(p, INSTRUCTIONS)
    _touch(p)
    p.current_trial_index = 0
    p.step = TRIAL


def current_spec(p: Participant) -> TrialSpec:
    return schedule(p)[p.current_trial_index]


def begin_trial(s: Session, p: Participant, *, planner_mode: str, world: str, safety: str | None = None,
                tiebreak_seed: int | None = None, planner_budget_s: float | None = None,
                node_id: str | None = None) -> Trial:
    """The row of the participant's current trial, created on its first start (by ``node_id``; with
    what the runner gives the robot: its tie-break seed and paper mode's budget, for `merge-study replay`)."""
    if p.step in FINISHED:
        raise FlowError(410, "finished", "this participant has finished the study", p.step)
    if p.step != TRIAL:
        raise FlowError(409, "wrong_step", f"not driving now: step is {p.step}", p.step)
    _touch(p)
    return queries.start_trial(s, p, current_spec(p), planner_mode=planner_mode, world=world, safety=safety,
                               tiebreak_seed=tiebreak_seed, planner_budget_s=planner_budget_s,
                               node_id=node_id)


def end_trial(s: Session, trial_id: int, result=None, *, outcome: str | None = None,
              reason: str = "") -> Trial:
    """Store a trial's end and move its participant on, in the caller's one transaction: whoever
    stores an outcome (the worker, the relay, start-up recovery) moves the step with it, so a crash
    can never leave a participant at a trial that has ended."""
    trial = queries.finish_trial(s, trial_id, result, outcome=outcome)
    rows = [trial, *queries.end_linked_trials(s, trial)]  # a pair's drive: the second participant's row too
    for row in rows:
        p = row.participant
        if row.outcome == "aborted" and p.step == TRIAL and p.current_trial_index == row.index:
            queries.log_event(s, p, "abort", reason, trial=row)
        trial_over(s, p, row.index, row.outcome, left=row.left_tick is not None)
    return trial


def trial_over(s: Session, p: Participant, trial_index: int, outcome: str, *, left: bool = False) -> None:
    """The worker stored the trial's end: ask the questions, or skip them for an aborted trial (and for
    a participant who left a pair's drive that went on without them: `left`)."""
    if p.step != TRIAL or p.current_trial_index != trial_index:
        return  # already moved on (a late message after a restart)
    _touch(p)
    if outcome == "aborted" or left:
        _advance(s, p)
    else:
        p.step = QUESTIONS


def left_drive(s: Session, p: Participant, trial: Trial) -> None:
    """A participant who left a pair's drive (its `left_tick` was stored after the drive's end moved
    them to the questions): skip the questions of a drive they did not finish."""
    if p.step == QUESTIONS and p.current_trial_index == trial.index and trial.response is None:
        _touch(p)
        _advance(s, p)


def answer(s: Session, p: Participant, *, trial_index: int, q1: int, q2: int, response_time_s: float | None) -> None:
    trial = s.scalar(select(Trial).where(Trial.participant_id == p.id, Trial.index == trial_index))
    if p.step != QUESTIONS or p.current_trial_index != trial_index:
        # the same answer again (a retry after a lost reply) is accepted once; anything else is refused
        existing = trial.response if trial is not None else None
        if existing is not None and (existing.q1, existing.q2) == (q1, q2):
            return
        if p.step in FINISHED:
            raise FlowError(410, "finished", "this participant has finished the study", p.step)
        if existing is not None:
            raise FlowError(409, "already_answered", f"trial {trial_index} is already answered", p.step)
        if p.step == QUESTIONS:
            raise FlowError(409, "not_current_trial",
                            f"answers are for trial {p.current_trial_index}, not {trial_index}", p.step)
        raise FlowError(409, "wrong_step", f"the participant is at step {p.step!r}, not 'questions'", p.step)
    if trial is None:
        raise FlowError(409, "not_current_trial", f"trial {trial_index} was not driven", p.step)
    try:
        queries.record_response(s, trial, q1=q1, q2=q2, response_time_s=response_time_s)
    except queries.InvalidAnswer as exc:
        raise FlowError(422, "invalid", str(exc), p.step) from None
    except queries.DuplicateAnswer as exc:
        raise FlowError(409, "already_answered", str(exc), p.step) from None
    _touch(p)
    _advance(s, p)


def _advance(s: Session, p: Participant) -> None:
    if p.current_trial_index + 1 < len(schedule(p)):
        p.current_trial_index += 1
        p.step = TRIAL
    else:
        p.step = DEBRIEF
        p.completed_at = utcnow()
        proto = protocol_of(p)
        p.completion_code = proto.crowdsourcing.completion_code or _completion_code()
        queries.log_event(s, p, "completed")


COMPLETED_PREFIX, SCREENED_OUT_PREFIX = "MS-", "MS-SO-"


def _completion_code(prefix: str = COMPLETED_PREFIX) -> str:
    alphabet = "ABCDEFGHJKLMNPQRSTUVWXYZ23456789"  # no 0/O, 1/I: read aloud and typed by people
    return prefix + "".join(secrets.choice(alphabet) for _ in range(8))


def abandon_open_trials(s: Session, *, node_id: str | None = None, expiry_s: float | None = None) -> int:
    """After a server restart: trials that never ended are kept and marked aborted, and their
    participants moved on, as a dropped connection past the grace period would be; a participant
    whose current trial already has an outcome (stored by a run that died before moving the step)
    is moved on too. Returns how many participants were repaired.

    With ``node_id`` (several nodes on one PostgreSQL) only the open trials that no live node runs are
    aborted: this node's own (from its previous run), those without a node, and those of nodes whose
    heartbeat is older than ``expiry_s``; the other nodes' live drives are left alone. Without it
    (one SQLite node) every open trial is."""
    where = Trial.outcome.is_(None)
    if node_id is not None:
        where = where & or_(Trial.node_id.is_(None), Trial.node_id == node_id,
                            Trial.node_id.not_in(live_node_ids(node_id, expiry_s or 0.0)))
    # SKIP LOCKED (PostgreSQL): a trial another node's sweep is storing right now is left to it
    open_trials = s.scalars(select(Trial).where(where).order_by(Trial.id).with_for_update(skip_locked=True)).all()
    for trial in open_trials:
        end_trial(s, trial.id, None, outcome="aborted", reason="server restarted during the trial")
    stuck = s.scalars(select(Trial).join(Participant, Participant.id == Trial.participant_id)
                      .where(Participant.step == TRIAL, Trial.index == Participant.current_trial_index,
                             Trial.outcome.is_not(None))).all()
    for trial in stuck:
        trial_over(s, trial.participant, trial.index, trial.outcome)
    return len(open_trials) + len(stuck)


def live_node_ids(exclude: str, expiry_s: float):
    """The ids of the nodes (other than ``exclude``) whose heartbeat is younger than ``expiry_s`` by
    the database's clock, as a subquery."""
    return select(Node.id).where(heartbeat_fresh(expiry_s), Node.id != exclude).scalar_subquery()


def abandon_dead_nodes_trials(s: Session, *, node_id: str, expiry_s: float) -> int:
    """The periodic sweep of every node: open trials of nodes whose heartbeat has expired (killed, or
    cut off from the database) are stored aborted and their participants moved on, so that they
    continue on a live node from their next trial. Returns how many trials were stored."""
    where = (Trial.outcome.is_(None) & Trial.node_id.is_not(None) & (Trial.node_id != node_id)
             & Trial.node_id.not_in(live_node_ids(node_id, expiry_s)))
    trials = s.scalars(select(Trial).where(where).order_by(Trial.id).with_for_update(skip_locked=True)).all()
    for trial in trials:
        end_trial(s, trial.id, None, outcome="aborted", reason=f"server node {trial.node_id} stopped")
    return len(trials)


# --- the state the page renders -----------------------------------------------------------------

def language_of(p: Participant, proto: Protocol | None = None) -> str:
    """The participant's language: the one recorded at join, else (a participant created before
    languages, or whose page has not said yet) the protocol's default."""
    settings = (proto or protocol_of(p)).language_settings
    return p.language if p.language in settings.offered else settings.default_language


def choose_for(p: Participant, *, lang_param: str | None = None, accept_language: str | None = None) -> str:
    """Record the participant's language on their first visit (server/i18n, `choose_language`); an
    already recorded one stays."""
    settings = protocol_of(p).language_settings
    if p.language not in settings.offered:
        p.language = choose_language(settings.offered, settings.default_language, lang_param=lang_param,
                                     accept_language=accept_language)
    return p.language


def pair_route(study_link_token: str) -> str:
    """The route of a study's human-partner drives: every participant of the study waiting for a partner
    connects with it (`?pair=`), so a proxy in front of several nodes sends them all to one node, whose
    lobby pairs them (deploy/nginx/merge-study.conf). A hash of the study link's token: the same for the
    study's participants, different between studies, and not the token itself."""
    return hashlib.sha256(b"merge-study pair route:" + study_link_token.encode()).hexdigest()[:24]


def state(p: Participant, render_markdown) -> dict:
    proto = protocol_of(p)
    lang = language_of(p, proto)
    sched = schedule(p)
    practice_n = proto.schedule.practice_trials
    idx = p.current_trial_index
    analysed_done = object_session(p).scalar(  # one query, not one per trial and its response
        select(func.count(Trial.id)).outerjoin(Response, Response.trial_id == Trial.id)
        .where(Trial.participant_id == p.id, Trial.practice.is_(False), Trial.outcome.is_not(None),
               or_(Response.id.is_not(None), Trial.outcome == "aborted")))
    out: dict = {
        "step": p.step,
        "trial_index": idx,
        "trials_total": len(sched),
        "practice": bool(sched[idx].practice) if idx < len(sched) else False,
        "analysed_done": analysed_done,
        "analysed_total": len(sched) - practice_n,
        # the views this participant drives in (the page checks WebGL before consent when one is
        # first-person) and the current trial's
        "views": list(dict.fromkeys(spec.view for spec in sched)),
        "view": sched[idx].view if idx < len(sched) else None,
        "text_html": None, "questions": None, "demographics": None, "completion": None, "preview": None,
        "on_withdraw": proto.rights.on_withdraw,
        "language": lang,
        # a human-partner trial's socket route (the page adds ?pair=...; a proxy sends a route to one node)
        "pair_route": (pair_route(p.study.study_link_token)
                       if idx < len(sched) and sched[idx].partner == "human" else None),
    }
    texts = {CONSENT: "consent", INSTRUCTIONS: "instructions", DEBRIEF: "debrief", SCREENED_OUT: "screened_out"}
    if p.step in texts:
        # placeholders ({drives}, ...: study_protocol/texts.py) from this participant's schedule
        counts = protocol_texts.values(len(sched), sum(1 for spec in sched if spec.practice))
        out["text_html"] = render_markdown(protocol_texts.fill(proto.text_in(texts[p.step], lang), counts))
    if p.step == QUESTIONS:
        out["questions"] = proto.questions_in(lang)
    if p.step == DEMOGRAPHICS:
        out["demographics"] = {"genders": [{"value": v, "label": translate(lang, lab)} for v, lab in GENDERS],
                               "age_min": AGE_MIN, "age_max": AGE_MAX}
    if p.step == INSTRUCTIONS:
        out["preview"] = preview(proto)
    if p.step == DEBRIEF:
        out["completion"] = {"code": p.completion_code,
                             "url": _completion_url(proto.crowdsourcing.completion_url, p) or None}
    if p.step == SCREENED_OUT:
        out["completion"] = {"code": p.completion_code,
                             "url": _completion_url(proto.eligibility.completion_url, p) or None}
    return out


def preview(proto: Protocol) -> dict:
    """What the instructions' pictures show, drawn by the driving view's renderer: the road of the
    practice drive and both cars at the start (the other car in the palette's first colour), the
    other car signalling towards its goal lane, the participant's lane."""
    w = proto.road.lane_width_m
    human_lane, robot_lane = 0, 1

    def car(lane: int) -> dict:
        return {"y": 0.0, "x": (lane + 0.5) * w, "v": proto.start.human_speed_mps, "lane": lane}

    return {
        "road": {"length_m": proto.schedule.practice_condition.road_length_m, "lanes": proto.road.lanes,
                 "lane_width_m": w},
        "car": {"length_m": proto.car.length_m, "width_m": proto.car.width_m},
        "human": {"colour": proto.start.human_colour, "goal_lane": robot_lane},
        "robot": {"colour": proto.start.robot_palette[0], "goal_lane": human_lane},
        "view_options": {**proto.view.first_person.model_dump(), "sound": proto.view.sound},  # as in hello
        "frame": {"type": "frame", "tick": 0, "t": 0.0, "human": car(human_lane), "robot": car(robot_lane),
                  "robot_signal": "right",
                  "distance_to_end_m": proto.schedule.practice_condition.road_length_m},
    }


def _completion_url(url: str, p: Participant) -> str:
    if not url:
        return ""
    return url.replace("{code}", p.completion_code or "")
