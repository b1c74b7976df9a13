"""The study's dashboard: participants and their progress, trials per condition, exclusions, and the
server nodes' load (an overloaded node said so: server/runtime/nodes.py, node_loads), and the lobby of
human partners (issue 29) for a protocol that has them."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from sqlalchemy import func, select

from server.api.admin.schemas import (
    BalanceOut,
    ClientFlagRow,
    ConditionRow,
    CriticalityOut,
    DashboardOut,
    ExclusionRow,
    LobbyOut,
    LobbyPairRow,
    LobbyWaitingRow,
    NodeLoadOut,
    ParticipantRow,
    QuotaOut,
)
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study, live_participant_ids, study_out
from server.api.guards import DbId, QueryBool
from server.db import queries, rights
from server.db.models import ClientMeasurement, Event, Participant, Trial
from server.runtime import flow, nodes
from server.sim.criticality import TTC_CRITICAL_S
from study_protocol.schedule import start_alpha

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)

_STEP_STATUS = {
    "consent": "reading consent", "demographics": "demographics", "instructions": "reading instructions",
    "trial": "ready to drive", "questions": "answering questions", flow.DEBRIEF: "completed", "done": "completed",
    flow.DECLINED: "declined consent", flow.SCREENED_OUT: "screened out",
    flow.WITHDRAWN: "withdrawn", flow.REMOVED: "data deleted",
}
# The dashboard flags a trial whose page drew fewer frames per second (median) than the protocol's
# exclusions.min_fps, else this; or that lost focus / was hidden longer than max_blur_s, else this.
FLAG_MIN_FPS, FLAG_MAX_BLUR_S = 30.0, 0.0


def client_flags(s, study, protocol) -> list[ClientFlagRow]:
    """Trials whose page drew slowly or lost focus (the client's measurements), and whether the
    protocol's rules exclude them from the analysis."""
    rules = protocol.exclusions
    min_fps = rules.min_fps if rules.min_fps is not None else FLAG_MIN_FPS
    max_blur = rules.max_blur_s if rules.max_blur_s is not None else FLAG_MAX_BLUR_S
    rows = s.execute(select(ClientMeasurement, Trial.index, Participant.public_id, Participant.label)
                     .join(Trial, Trial.id == ClientMeasurement.trial_id)
                     .join(Participant, Participant.id == Trial.participant_id)
                     .where(Participant.study_id == study.id).order_by(Trial.id)).all()
    out = []
    for c, index, public_id, label in rows:
        reasons, excluded = [], False
        if c.fps_median is not None and c.fps_median < min_fps:
            reasons.append(f"frame rate {c.fps_median:.0f}/s (median) below {min_fps:g}")
            excluded |= rules.min_fps is not None
        lost = max(c.blur_s, c.hidden_s)
        if lost > max_blur:
            reasons.append(f"out of focus or hidden for {lost:.1f} s")
            excluded |= rules.max_blur_s is not None
        if reasons:
            out.append(ClientFlagRow(public_id=public_id, label=label, trial_id=c.trial_id, trial_index=index,
                                     fps_median=c.fps_median, fps_p5=c.fps_p5, blur_s=c.blur_s,
                                     hidden_s=c.hidden_s, reasons=reasons, excluded=excluded))
    return out


def _status(step: str, opened: bool, live_state: str | None) -> str:
    if live_state == "lobby":
        return "waiting for a partner"
    if live_state is not None:
        return "connection lost (paused)" if live_state == "paused" else "driving"
    if step == "consent" and not opened:
        return "link not opened"
    return _STEP_STATUS.get(step, step)


def abort_reasons(s, trial_ids: list[int]) -> dict[int, str]:
    """Why each aborted trial was stopped, from its events."""
    reasons: dict[int, str] = {}
    if not trial_ids:
        return reasons
    events = s.execute(select(Event.trial_id, Event.kind, Event.detail).where(Event.trial_id.in_(trial_ids))
                       .order_by(Event.at, Event.id)).all()
    seen: dict[int, list[tuple[str, str]]] = {}
    for tid, kind, detail in events:
        seen.setdefault(tid, []).append((kind, detail or ""))
    for tid in trial_ids:
        evs = seen.get(tid, [])
        details = [d for k, d in evs if k == "abort" and d]
        if details:
            reasons[tid] = details[-1]
        elif any(k == "disconnect" for k, _ in evs):
            reasons[tid] = "connection lost and not back within the grace period"
        else:
            reasons[tid] = "stopped by the server (the session worker failed)"
    return reasons


def _criticality(summary: queries.CriticalitySummary | None) -> CriticalityOut | None:
    return None if summary is None else CriticalityOut(**asdict(summary), ttc_critical_s=TTC_CRITICAL_S)


def _balance(rows: list[ConditionRow]) -> BalanceOut:
    counts = [r.completed + r.collision + r.timeout for r in rows if r.in_design]
    k, n = len(counts), sum(counts)
    expected = n / k if k else 0.0
    chi = sum((c - expected) ** 2 / expected for c in counts) if n else None
    return BalanceOut(conditions=k, analysed_trials=n, min_per_condition=min(counts, default=0),
                      max_per_condition=max(counts, default=0), expected_per_condition=expected,
                      chi_square=chi, df=max(k - 1, 0))


@router.get("/studies/{study_id}/dashboard", response_model=DashboardOut, responses=ERRORS)
def dashboard(study_id: DbId, admin: CurrentAdmin, request: Request,
              include_simulated: Annotated[QueryBool, Query(
                  description="count simulated participants' trials too")] = False,
              ) -> DashboardOut:
    """Participants (status, progress, last activity), trials per condition (non-practice) and exclusions."""
    live = {lt.participant_id: lt.state for lt in request.app.state.sessions.live.values()}
    waiting = set(request.app.state.sessions.lobby.waiting)  # human partners: who waits in the lobby
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        protocol = queries.get_protocol(study)
        people = {p.id: p for p in s.scalars(select(Participant).where(Participant.study_id == study.id))}
        participants = [
            ParticipantRow(
                public_id=pp.public_id, label=pp.label, external_id=pp.external_id, simulated=pp.simulated,
                pilot=people[pp.participant_id].pilot, withdrawn=people[pp.participant_id].withdrawn_at is not None,
                data_deleted=people[pp.participant_id].data_deleted_at is not None,
                status=_status(pp.step, pp.last_seen_at is not None,
                               "lobby" if pp.participant_id in waiting else live.get(pp.participant_id)),
                step=pp.step,
                trial_index=pp.current_trial_index, trials_total=pp.trials_total, trials_ended=pp.trials_ended,
                responses=pp.responses, live=pp.participant_id in live,
                completion_code=people[pp.participant_id].completion_code,
                created_at=pp.created_at, last_seen_at=pp.last_seen_at,
            ) for pp in queries.participant_progress(s, study)]
        design = {(c.road_length_m, start_alpha(protocol, c), c.rule) for c in protocol.conditions.all()}
        crit = queries.condition_criticality(s, study, include_simulated=include_simulated)
        conditions = [ConditionRow(**asdict(c), in_design=(c.road_length_m, c.alpha, c.adaptive_rule) in design,
                                   criticality=_criticality(crit.get((c.road_length_m, c.alpha, c.adaptive_rule))))
                      for c in queries.condition_counts(s, study, include_simulated=include_simulated)]
        exclusions: list[ExclusionRow] = []
        rules = protocol.exclusions
        screened = {e.participant_id: e.detail for e in s.scalars(
            select(Event).join(Participant).where(Participant.study_id == study.id, Event.kind == "screened_out"))}
        for p in people.values():
            reason = None
            if p.data_deleted_at is not None:
                reason = "data deleted (see the deletions audit)"
            elif p.withdrawn_at is not None:
                reason = "withdrew (data kept, flagged; never exported)"
            elif p.pilot:
                reason = "the experimenter's pilot"
            elif p.step == flow.DECLINED:
                reason = "declined consent"
            elif p.step == flow.SCREENED_OUT:
                reason = f"screened out after the demographics: {screened.get(p.id) or 'not eligible'}"
            elif rules.require_driving_licence and p.driving_licence is False:
                reason = "no driving licence"
            elif p.simulated and not rules.include_simulated:
                reason = "simulated participant (bot)"
            if reason:
                exclusions.append(ExclusionRow(kind="participant", public_id=p.public_id, label=p.label,
                                               reason=reason))
        aborted = s.execute(select(Trial.id, Trial.index, Trial.participant_id)
                            .join(Participant).where(Participant.study_id == study.id,
                                                     Trial.outcome == "aborted").order_by(Trial.id)).all()
        reasons = abort_reasons(s, [t[0] for t in aborted])
        for tid, index, pid in aborted:
            p = people[pid]
            exclusions.append(ExclusionRow(kind="trial", public_id=p.public_id, label=p.label, trial_id=tid,
                                           trial_index=index, reason=f"aborted: {reasons[tid]}"))
        completed, quota, full = rights.quota_state(s, study, protocol)
        return DashboardOut(study=study_out(s, study, request, live_participant_ids(request)),
                            participants=participants, conditions=conditions, balance=_balance(conditions),
                            exclusions=exclusions,
                            screened_out=sum(p.step == flow.SCREENED_OUT for p in people.values()),
                            quota=QuotaOut(completed=completed, max_completed=quota, full=full),
                            client_flags=client_flags(s, study, protocol), nodes=_node_loads(request),
                            lobby=lobby_out(s, study, protocol, request, only_active=True))


def lobby_out(s, study, protocol, request: Request, only_active: bool = False) -> LobbyOut | None:
    """The study's lobby of human partners (issue 29): who waits on this node now (and for how long), the
    pairs driving now, and from the stored rows the pairs formed, fallbacks, partners who left and the waits.
    `only_active`: None for a study without human partners and without any lobby activity (the dashboard)."""
    sessions = request.app.state.sessions
    now = time.monotonic()
    mine = [lt for lt in sessions.lobby.waiting.values() if lt.study_id == study.id]
    pairs_now = [lt for lt in sessions.live.values()
                 if lt.pair is not None and lt.role == "human" and lt.study_id == study.id and lt.state != "ended"]
    of_study = (select(Trial).join(Participant, Participant.id == Trial.participant_id)
                .where(Participant.study_id == study.id).subquery())
    pairs, fallbacks, left = s.execute(select(
        func.count().filter(of_study.c.partner == "human", of_study.c.drive_trial_id.is_(None),
                            of_study.c.partner_participant_id.is_not(None)),
        func.count().filter(of_study.c.partner == "fallback"),
        func.count().filter(of_study.c.left_tick.is_not(None)))).one()
    waits = [w for (w,) in s.execute(select(of_study.c.lobby_wait_s).where(of_study.c.lobby_wait_s.is_not(None)))]
    if only_active and not protocol.human_partners and not (mine or pairs_now or pairs or fallbacks or waits):
        return None
    labels = {pid: label for pid, label in s.execute(select(Participant.id, Participant.label).where(
        Participant.id.in_([lt.participant_id for lt in mine])))} if mine else {}
    settings = protocol.pairing_settings if protocol.human_partners else None
    out = LobbyOut(
        study_id=study.id, human_partners=protocol.human_partners,
        on_partner_lost=None if settings is None else settings.on_partner_lost,
        timeout_s=None if settings is None else settings.timeout_s,
        waiting=sorted((LobbyWaitingRow(
            public_id=lt.participant_public_id, label=labels.get(lt.participant_id), trial_id=lt.trial_id,
            trial_index=lt.spec.index, waiting_s=round(max(now - lt.lobby_since, 0.0), 1),
            timeout_s=lt.protocol.pairing_settings.timeout_s, connected=lt.ws is not None) for lt in mine),
            key=lambda r: -r.waiting_s),
        pairs_now=[LobbyPairRow(human_public_id=lt.participant_public_id, robot_public_id=lt.pair.participant_public_id,
                                trial_id=lt.trial_id, state=lt.state, tick=(lt.last_frame or {}).get("tick"),
                                human_left=lt.left, robot_left=lt.pair.left) for lt in pairs_now],
        pairs=pairs or 0, fallbacks=fallbacks or 0, partners_left=left or 0, node=sessions.lobby.summary())
    if waits:
        arr = np.asarray(waits, dtype=float)
        out.wait_p50_s, out.wait_p95_s = float(np.percentile(arr, 50)), float(np.percentile(arr, 95))
        out.wait_max_s = float(arr.max())
    return out


@router.get("/studies/{study_id}/lobby", response_model=LobbyOut, responses=ERRORS)
def lobby(study_id: DbId, admin: CurrentAdmin, request: Request) -> LobbyOut:
    """The study's lobby of human partners (issue 29): who waits now on this node and for how long, the
    pairs driving now, the pairs formed, fallbacks to the robot, partners who left, and the lobby waits."""
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        return lobby_out(s, study, queries.get_protocol(study), request)


def _node_loads(request: Request) -> list[NodeLoadOut]:
    """The nodes' load (server/runtime/nodes.py, node_loads): whether a node is overloaded, and why."""
    sessions = request.app.state.sessions
    loads = nodes.node_loads(request.app.state.db, sessions.node_id, list(sessions.live.values()),
                             shared=sessions.shared, expiry_s=sessions.expiry_s)
    return [NodeLoadOut(**n) for n in loads]

