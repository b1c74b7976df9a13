"""Participants' rights and the study's quota, in the database (issue 16): withdrawal, deletion of a
participant's data with its append-only audit row, the completed-participants quota, and the page's
own measurements of a trial.

A deleted participant keeps a tombstone row (public id, access token, step ``withdrawn`` or
``removed``, ``data_deleted_at``): their link then shows that they have left the study instead of
"not valid", and nothing of what they answered or drove is left (answers, trials, ticks, events,
client measurements, key events, demographics, label and external id are gone). The ``deletions`` row
says who deleted whose data, when and why; it never holds the data. Like the flow, every function
takes an open session and leaves committing to the caller.
"""

from __future__ import annotations

import json

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from server.db import queries
from server.db.inputlog import ClockSample, clock_offset
from server.db.models import (
    ClientMeasurement,
    Deletion,
    Event,
    KeyEvent,
    Participant,
    Response,
    Study,
    Tick,
    Trial,
    utcnow,
)

WITHDRAWN, REMOVED = "withdrawn", "removed"  # the steps a participant who left is at (runtime/flow.py)
WITHDRAWAL, EXPERIMENTER = "withdrawal", "experimenter"  # deletions.kind


def counts_as_completed():
    """The participants a quota counts: real people (not bots, not the experimenter's pilots) who
    completed the study and whose data are still in it."""
    P = Participant
    return (P.completed_at.is_not(None) & P.simulated.is_(False) & P.pilot.is_(False)
            & P.withdrawn_at.is_(None) & P.data_deleted_at.is_(None))


def completed_count(s: Session, study: Study) -> int:
    return s.scalar(select(func.count(Participant.id)).where(Participant.study_id == study.id,
                                                              counts_as_completed())) or 0


def quota_state(s: Session, study: Study, protocol=None) -> tuple[int, int | None, bool]:
    """(completed participants as the quota counts them, the protocol's quota
    `recruitment.max_completed` (None: none), whether it is reached)."""
    quota = (protocol or queries.get_protocol(study)).recruitment.max_completed
    completed = completed_count(s, study)
    return completed, quota, quota is not None and completed >= quota


def study_full(s: Session, study: Study) -> bool:
    """The protocol's quota is reached: no new participant is admitted (nothing is counted when the
    protocol has no quota: this runs on every new join)."""
    protocol = queries.get_protocol(study)
    return protocol.recruitment.max_completed is not None and quota_state(s, study, protocol)[2]


def in_data() -> object:
    """The participants whose data are exported and analysed: not withdrawn, not deleted."""
    return Participant.withdrawn_at.is_(None) & Participant.data_deleted_at.is_(None)


def _abort_open_trials(s: Session, p: Participant, reason: str) -> None:
    for trial in s.scalars(select(Trial).where(Trial.participant_id == p.id, Trial.outcome.is_(None))):
        queries.finish_trial(s, trial.id, None, outcome="aborted")
        queries.log_event(s, p, "abort", reason, trial=trial)


def withdraw(s: Session, p: Participant, *, on_withdraw: str) -> Deletion | None:
    """The participant withdraws. Their live trial must have been stopped first (the session
    manager's `stop`); a trial still open is stored as aborted here. `on_withdraw` is the protocol's
    `rights.on_withdraw`: "delete" deletes their data (returns the audit row), "flag" keeps it, flagged,
    out of every export and report. Withdrawing twice changes nothing."""
    if p.withdrawn_at is not None or p.data_deleted_at is not None:
        return None
    p.withdrawn_at = utcnow()
    if on_withdraw == "delete":
        return delete_data(s, p, kind=WITHDRAWAL, actor="participant", reason="withdrawn by the participant")
    _abort_open_trials(s, p, "the participant withdrew")
    p.step = WITHDRAWN
    queries.log_event(s, p, "withdrawn", "data kept, flagged withdrawn (rights.on_withdraw = flag)")
    s.flush()
    return None


def delete_data(s: Session, p: Participant, *, kind: str, actor: str, reason: str) -> Deletion:
    """Delete everything the participant gave or drove and log the deletion in the audit table."""
    trial_ids = list(s.scalars(select(Trial.id).where(Trial.participant_id == p.id)))
    if trial_ids:
        s.execute(delete(ClientMeasurement).where(ClientMeasurement.trial_id.in_(trial_ids)))
        s.execute(delete(KeyEvent).where(KeyEvent.trial_id.in_(trial_ids)))
        s.execute(delete(Tick).where(Tick.trial_id.in_(trial_ids)))
        s.execute(delete(Response).where(Response.trial_id.in_(trial_ids)))
    s.execute(delete(Event).where(Event.participant_id == p.id))
    if trial_ids:  # a partner's row of a pair's drive these trials held: it keeps its own record, no ticks
        s.execute(update(Trial).where(Trial.drive_trial_id.in_(trial_ids), Trial.participant_id != p.id)
                  .values(drive_trial_id=None))
    s.execute(delete(Trial).where(Trial.participant_id == p.id))
    s.expire(p, ["trials"])
    p.label = p.external_id = p.gender = p.age = p.driving_licence = None
    p.consent_at = p.completed_at = p.completion_code = p.last_seen_at = None
    p.current_trial_index = 0
    p.data_deleted_at = utcnow()
    p.step = WITHDRAWN if kind == WITHDRAWAL else REMOVED
    row = Deletion(study_id=p.study_id, participant_public_id=p.public_id, kind=kind, actor=actor[:100],
                   reason=reason, trials_deleted=len(trial_ids), at=p.data_deleted_at)
    s.add(row)
    s.flush()
    return row


def deletions(s: Session, study: Study) -> list[Deletion]:
    return list(s.scalars(select(Deletion).where(Deletion.study_id == study.id).order_by(Deletion.id)))


class AlreadyRecorded(Exception):
    """The trial's client measurements are stored already (they are never replaced)."""


def store_client(s: Session, trial: Trial, values: dict, focus_events: list[dict], *,
                 clock_pings: list[dict] = (), frame_hist: list[list[int]] = ()) -> ClientMeasurement:
    """Store the page's measurements; the clock offset is estimated here from its ping/pong samples
    (server/db/inputlog.py: the offset at the minimum round trip)."""
    if s.get(ClientMeasurement, trial.id) is not None:
        raise AlreadyRecorded(f"the measurements of trial {trial.index} are stored already")
    origin = values.get("time_origin_ms")
    est = None if origin is None else clock_offset(
        (ClockSample(p["sent_ms"], p["server_time"] * 1000.0, p["received_ms"]) for p in clock_pings), origin)
    if est is not None:
        values = {**values, "clock_offset_ms": est.offset_ms, "clock_rtt_ms": est.rtt_ms,
                  "clock_samples": est.samples}
    row = ClientMeasurement(trial_id=trial.id, received_at=utcnow(), **values,
                            focus_events=json.dumps(focus_events, separators=(",", ":")),
                            frame_hist=json.dumps(list(frame_hist), separators=(",", ":")) if frame_hist else None)
    s.add(row)
    s.flush()
    return row
