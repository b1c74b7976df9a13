"""Participants' rights on the experimenter's side: deleting a participant's data (with a reason,
logged in the append-only `deletions` table), the audit list, and the experimenter's own pilot run
(the participant's pages in preview mode, stored flagged `pilot`, never analysed)."""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Path, Request

from server.api.admin.context import context, fail
from server.api.admin.schemas import DeleteIn, DeletionOut, PilotOut
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study
from server.api.guards import DbId
from server.api.schemas import ErrorOut
from server.db import queries, rights

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
PublicId = Annotated[str, Path(pattern=r"^[0-9a-f]{32}$", description="a participant's public id")]


def _out(row) -> DeletionOut:
    return DeletionOut(id=row.id, at=row.at, study_id=row.study_id, participant_public_id=row.participant_public_id,
                       kind=row.kind, actor=row.actor, reason=row.reason, trials_deleted=row.trials_deleted)


@router.post("/participants/{public_id}/delete", response_model=DeletionOut,
             responses={**ERRORS, 409: {"model": ErrorOut}})
async def delete_participant(public_id: PublicId, body: DeleteIn, admin: CurrentAdmin, request: Request
                             ) -> DeletionOut:
    """Delete a participant's data (answers, trials, ticks, events, measurements, demographics). A drive
    running now is stopped first (the socket closes with 4411). One audit row per deletion."""
    db = request.app.state.db

    def lookup() -> int:
        with db.session() as s:
            p = queries.participant_by_public_id(s, public_id)
            if p is None:
                raise fail(404, "unknown_participant", f"no participant with public id {public_id}")
            if p.data_deleted_at is not None:
                raise fail(409, "already_deleted", "this participant's data are deleted already")
            return p.id

    pid = await asyncio.to_thread(lookup)
    sessions = request.app.state.sessions

    def commit() -> DeletionOut:
        with db.session() as s:
            p = queries.participant_by_public_id(s, public_id)
            if p.data_deleted_at is not None:
                raise fail(409, "already_deleted", "this participant's data are deleted already")
            row = rights.delete_data(s, p, kind=rights.EXPERIMENTER, actor=admin.username, reason=body.reason)
            queries.log_event(s, p, "data_deleted", "by the experimenter")  # the participant's own log restarts
            return _out(row)

    async with sessions.leaving(pid):  # no next drive begins between the stop and the deletion
        await sessions.stop(pid, "the experimenter deleted the participant's data")
        return await asyncio.to_thread(commit)


@router.get("/studies/{study_id}/deletions", response_model=list[DeletionOut], responses=ERRORS)
def list_deletions(study_id: DbId, admin: CurrentAdmin, request: Request) -> list[DeletionOut]:
    """The audit of the study's deletions, oldest first (read-only: no route changes it)."""
    with request.app.state.db.session() as s:
        return [_out(r) for r in rights.deletions(s, get_study(s, study_id))]


@router.post("/studies/{study_id}/pilot", response_model=PilotOut, status_code=201, responses=ERRORS)
def start_pilot(study_id: DbId, admin: CurrentAdmin, request: Request) -> PilotOut:
    """A participant link for the experimenter's own run through the study (open, paused or closed):
    the participant's pages, stored flagged pilot, left out of the analysis like simulated data."""
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        p = queries.create_participant(s, study, label=f"pilot by {admin.username}"[:200], pilot=True)
        queries.log_event(s, p, "pilot", f"started by {admin.username}")
        url = f"{context(request).base_url(request)}/p/{p.token}"
        return PilotOut(public_id=p.public_id, url=url)
