"""Studies: made from a protocol file (shipped or uploaded), shown read-only, opened / paused / closed."""

from __future__ import annotations

import secrets

from fastapi import APIRouter, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from server.api.admin.context import context, fail
from server.api.admin.protocols import (
    LoadedProtocol,
    ProtocolProblem,
    load_shipped,
    load_uploaded,
    shipped_protocols,
    with_crowdsourcing,
)
from server.api.admin.schemas import (
    CrowdsourcingOut,
    ProtocolPreviewOut,
    ProtocolSourceIn,
    StatusIn,
    StudyCreateIn,
    StudyDetailOut,
    StudyOut,
)
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.guards import DbId
from server.api.schemas import ErrorOut
from server.db import queries
from server.db.models import Participant, Study
from study_protocol.loader import protocol_hash

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
ERRORS = {401: {"model": ErrorOut}, 403: {"model": ErrorOut}, 404: {"model": ErrorOut}, 422: {"model": ErrorOut}}


def live_participant_ids(request: Request) -> set[int]:
    return set(request.app.state.sessions.live)


def get_study(s: Session, study_id: int) -> Study:
    study = queries.study_by_id(s, study_id)
    if study is None:
        raise fail(404, "unknown_study", f"no study with id {study_id}")
    return study


def study_out(s: Session, study: Study, request: Request, live: set[int] | None = None) -> StudyOut:
    live = live_participant_ids(request) if live is None else live
    ids = s.execute(select(Participant.id, Participant.completed_at).where(Participant.study_id == study.id)).all()
    protocol = queries.get_protocol(study)
    c = protocol.crowdsourcing
    link = f"{context(request).base_url(request)}/join/{study.study_link_token}"
    return StudyOut(
        id=study.id, name=study.name, status=study.status, seed=study.seed, protocol_hash=study.protocol_hash,
        created_at=study.created_at, study_link=link, crowdsourcing_link=f"{link}?{c.external_id_param}=",
        crowdsourcing=CrowdsourcingOut(**c.model_dump()), participants=len(ids),
        completed=sum(1 for _, done in ids if done is not None), live=sum(1 for pid, _ in ids if pid in live),
    )


def study_detail(s: Session, study: Study, request: Request) -> StudyDetailOut:
    out = study_out(s, study, request)
    return StudyDetailOut(**out.model_dump(), protocol=queries.get_protocol(study).model_dump(mode="json"))


def _load(body: ProtocolSourceIn) -> LoadedProtocol:
    if (body.shipped is None) == (body.toml is None):
        raise fail(422, "invalid", "give exactly one of `shipped` (a shipped protocol) and `toml` (an upload)")
    try:
        loaded = load_shipped(body.shipped) if body.shipped is not None else \
            load_uploaded(body.toml, body.texts, body.file_name or "protocol.toml")
        if body.crowdsourcing is not None:
            loaded = with_crowdsourcing(loaded, **body.crowdsourcing.model_dump())
    except ProtocolProblem as exc:
        raise fail(422, "invalid_protocol", str(exc)) from None
    return loaded


def _preview(loaded: LoadedProtocol) -> ProtocolPreviewOut:
    return ProtocolPreviewOut(source=loaded.source, hash=loaded.hash, name=loaded.protocol.study.name,
                              toml=loaded.toml, notes=loaded.notes, protocol=loaded.protocol.model_dump(mode="json"))


@router.get("/protocols", response_model=list[ProtocolPreviewOut])
def list_protocols(admin: CurrentAdmin) -> list[ProtocolPreviewOut]:
    """The protocols shipped with the server (study_protocol/protocols/*), each with its hash."""
    out = []
    for name in shipped_protocols():
        try:
            out.append(_preview(load_shipped(name)))
        except ProtocolProblem:
            continue  # a broken shipped folder is not offered
    return out


@router.post("/protocols/check", response_model=ProtocolPreviewOut, responses=ERRORS)
def check_protocol(body: ProtocolSourceIn, admin: CurrentAdmin) -> ProtocolPreviewOut:
    """Validate a protocol (shipped or uploaded, with overrides) without storing anything."""
    return _preview(_load(body))


@router.get("/studies", response_model=list[StudyOut])
def list_studies(admin: CurrentAdmin, request: Request) -> list[StudyOut]:
    db = request.app.state.db
    live = live_participant_ids(request)
    with db.session() as s:
        return [study_out(s, st, request, live) for st in reversed(queries.list_studies(s))]


@router.post("/studies", response_model=StudyDetailOut, status_code=201, responses=ERRORS)
def create_study(body: StudyCreateIn, admin: CurrentAdmin, request: Request) -> StudyDetailOut:
    """A new study running the given protocol (stored with its hash); paused unless ``open`` is true."""
    loaded = _load(body)
    name = (body.name or "").strip() or loaded.protocol.study.name
    seed = body.seed if body.seed is not None else secrets.randbelow(2**31)
    with request.app.state.db.session() as s:
        try:
            study = queries.create_study(s, loaded.protocol, seed=seed, name=name[:200],
                                         status="open" if body.open else "paused")
        except ValueError as exc:
            raise fail(422, "invalid_protocol", str(exc)) from None
        assert study.protocol_hash == protocol_hash(loaded.protocol)
        return study_detail(s, study, request)


@router.get("/studies/{study_id}", response_model=StudyDetailOut, responses=ERRORS)
def get_study_detail(study_id: DbId, admin: CurrentAdmin, request: Request) -> StudyDetailOut:
    """The study, its links and its stored protocol (read-only) with the protocol's hash."""
    with request.app.state.db.session() as s:
        return study_detail(s, get_study(s, study_id), request)


@router.post("/studies/{study_id}/status", response_model=StudyOut, responses=ERRORS)
def set_status(study_id: DbId, body: StatusIn, admin: CurrentAdmin, request: Request) -> StudyOut:
    """Open, pause or close the study. Only an open study's study-wide link lets new participants in."""
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        queries.set_study_status(s, study, body.status)
        return study_out(s, study, request)

