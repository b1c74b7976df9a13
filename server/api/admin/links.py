"""Participant links: single-use links made ahead (one participant each, with a label), in batches.

A link is ``/p/{token}`` of a participant created here; each creation is logged as an event
``link_created`` whose detail is the batch id, so a batch can be listed and downloaded as CSV later.
The study-wide link (``/join/{token}``) is part of the study (`studies.py`).
"""

from __future__ import annotations

import csv
import io
import secrets

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response
from sqlalchemy import select

from server.api.admin.context import context, fail
from server.api.admin.schemas import BatchOut, LinkOut, LinksCreatedOut, LinksIn, LinksOut
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study
from server.api.guards import DbId
from server.db import queries
from server.db.models import Event, Participant

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
LINK_EVENT = "link_created"


def _link(p: Participant, base: str) -> LinkOut:
    return LinkOut(public_id=p.public_id, label=p.label, url=f"{base}/p/{p.token}", step=p.step,
                   created_at=p.created_at, last_seen_at=p.last_seen_at)


def _made_links(s, study_id: int, batch: str | None = None) -> list[tuple[Participant, str]]:
    q = (select(Participant, Event.detail).join(Event, Event.participant_id == Participant.id)
         .where(Participant.study_id == study_id, Event.kind == LINK_EVENT).order_by(Participant.id))
    if batch is not None:
        q = q.where(Event.detail == batch)
    return [(p, detail) for p, detail in s.execute(q).all()]


@router.post("/studies/{study_id}/links", response_model=LinksCreatedOut, status_code=201,
             responses={**ERRORS, 409: ERRORS[404]})
def create_links(study_id: DbId, body: LinksIn, admin: CurrentAdmin, request: Request) -> LinksCreatedOut:
    """``count`` single-use links: one with ``label`` as its label, or a batch labelled ``{label}-001``..."""
    base = context(request).base_url(request)
    label = (body.label or "").strip() or None
    batch = secrets.token_hex(4)
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        if study.status == "closed":
            raise fail(409, "study_closed", f"study {study_id} is closed: reopen it to add participants")
        width = max(3, len(str(body.count)))
        links = []
        for i in range(1, body.count + 1):
            if body.count == 1:
                name = label
            else:
                name = f"{label or 'batch-' + batch}-{i:0{width}d}"
            p = queries.create_participant(s, study, label=name)
            queries.log_event(s, p, LINK_EVENT, batch)
            links.append(_link(p, base))
    return LinksCreatedOut(batch=batch, links=links)


@router.get("/studies/{study_id}/links", response_model=LinksOut, responses=ERRORS)
def list_links(study_id: DbId, admin: CurrentAdmin, request: Request) -> LinksOut:
    """Every single-use link made for the study, and its batches (newest first)."""
    base = context(request).base_url(request)
    with request.app.state.db.session() as s:
        get_study(s, study_id)
        made = _made_links(s, study_id)
        batches: dict[str, BatchOut] = {}
        for p, batch in made:
            b = batches.get(batch)
            if b is None:
                batches[batch] = BatchOut(batch=batch, label=p.label, count=1, started=int(p.step != "consent"),
                                          created_at=p.created_at)
            else:
                b.count += 1
                b.started += int(p.step != "consent")
        return LinksOut(batches=sorted(batches.values(), key=lambda b: b.created_at, reverse=True),
                        links=[_link(p, base) for p, _ in reversed(made)])


@router.get("/studies/{study_id}/links.csv", response_class=Response, responses=ERRORS)
def links_csv(study_id: DbId, admin: CurrentAdmin, request: Request,
              batch: str | None = Query(None, max_length=16, description="one batch (default: every link)")):
    """The links as CSV (label, url, participant id, batch, step, created_at), for mail merges and lab sheets."""
    base = context(request).base_url(request)
    with request.app.state.db.session() as s:
        get_study(s, study_id)
        made = _made_links(s, study_id, batch)
    if batch is not None and not made:
        raise fail(404, "unknown_batch", f"study {study_id} has no batch {batch!r}")
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["label", "url", "participant_id", "batch", "step", "created_at"])
    for p, b in made:
        w.writerow([p.label or "", f"{base}/p/{p.token}", p.public_id, b, p.step, p.created_at.isoformat()])
    name = f"study{study_id}-links" + (f"-{batch}" if batch else "") + ".csv"
    return Response(out.getvalue(), media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{name}"', "Cache-Control": "no-store"})
