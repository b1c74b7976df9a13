"""Downloads: the study's export (zip of the tidy tables and the codebook), the analysis report and
the citable study archive (server/db/archive.py: the export with datapackage.json, Psych-DS, protocol
files, provenance, dependency versions and the report).

Both are made on request in a temporary folder, which is deleted once the response has been sent.
The report reads the export, as `merge-study report` does: storage and analysis meet only there.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, HTMLResponse
from sqlalchemy import func, select
from starlette.background import BackgroundTask

from server.api.admin.context import fail
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study
from server.api.guards import DbId, QueryBool, csp_for_html
from server.db import queries
from server.db.export import ExportError, export
from server.db.models import Participant, Trial

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
_DOWNLOAD_ERRORS = {**ERRORS, 409: ERRORS[404], 503: ERRORS[404]}


def _export_into(request: Request, study_id: int, folder: Path) -> dict[str, Path]:
    try:
        return export(request.app.state.db, folder, study_id=study_id)
    except ExportError as exc:
        raise fail(503, "export_failed", f"the export could not be made: {exc}") from None


def _zip(folder: Path, target: Path, prefix: str) -> Path:
    with zipfile.ZipFile(target, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                z.write(path, f"{prefix}/{path.relative_to(folder).as_posix()}")
    return target


def _temp_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="merge-study-admin-"))


@router.get("/studies/{study_id}/export.zip", response_class=FileResponse, responses=_DOWNLOAD_ERRORS)
def export_zip(study_id: DbId, admin: CurrentAdmin, request: Request):
    """``study<ID>-export.zip``: studies, participants, trials, responses, ticks, events (CSV), the
    protocol as stored and codebook.md, read in one snapshot. A study without trials gives the
    tables with their headers only."""
    with request.app.state.db.session() as s:
        get_study(s, study_id)
    tmp = _temp_dir()
    try:
        _export_into(request, study_id, tmp / "export")
        name = f"study{study_id}-export"
        target = _zip(tmp / "export", tmp / f"{name}.zip", name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(target, media_type="application/zip", filename=target.name,
                        headers={"Cache-Control": "no-store"},
                        background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True))


@router.get("/studies/{study_id}/report", responses={**_DOWNLOAD_ERRORS, 200: {
    "content": {"text/html": {}, "application/zip": {}}}})
def report(study_id: DbId, admin: CurrentAdmin, request: Request,
           format: Literal["html", "zip"] = Query("html", description="report.html alone (self-contained), "
                                                  "or a zip of the report folder (figures, tables, stats.json)"),
           include_simulated: Annotated[QueryBool | None, Query(
               description="default: the protocol's exclusions setting")] = None):
    """The analysis report of the study (`merge-study report` on its export). 409 while no trial has
    ended yet."""
    with request.app.state.db.session() as s:
        study = get_study(s, study_id)
        protocol = queries.get_protocol(study)
        ended = s.scalar(select(func.count()).select_from(Trial).join(Participant)
                         .where(Participant.study_id == study_id, Trial.practice.is_(False),
                                Trial.outcome.is_not(None), Trial.outcome != "aborted"))
    if not ended:
        raise fail(409, "no_data", f"study {study_id} has no ended trials yet (practice and aborted trials are "
                   "not analysed): there is nothing to report")
    # Submodules, not the package: see server/cli/analysis_cmd.py
    from analysis.exclusions import apply_exclusions
    from analysis.load import ExportError as AnalysisError
    from analysis.load import load_export
    from analysis.report import write_report

    tmp = _temp_dir()
    try:
        _export_into(request, study_id, tmp / "export")
        try:
            data = load_export(tmp / "export", study_id=str(study_id))
            data.source = f"study {study_id} ({study.name}), exported from the study database"
            analysed = apply_exclusions(data, protocol, include_simulated=include_simulated)
            if analysed.n_trials == 0:
                raise fail(409, "no_data", f"study {study_id}: every ended trial is excluded from the analysis "
                           "(see the dashboard's exclusions): there is nothing to report")
            paths = write_report(analysed, protocol, tmp / "report",
                                 protocol_source=f"the study's protocol (SHA-256 {study.protocol_hash[:12]}...)")
        except AnalysisError as exc:
            raise fail(409, "report_failed", f"the report could not be made: {exc}") from None
        if format == "html":
            text = paths["report"].read_text(encoding="utf-8")
            shutil.rmtree(tmp, ignore_errors=True)
            return HTMLResponse(text, headers={
                "Cache-Control": "no-store", "Content-Security-Policy": csp_for_html(text, img_src="data:"),
                "Content-Disposition": f'inline; filename="study{study_id}-report.html"'})
        name = f"study{study_id}-report"
        target = _zip(tmp / "report", tmp / f"{name}.zip", name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(target, media_type="application/zip", filename=target.name,
                        headers={"Cache-Control": "no-store"},
                        background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True))


@router.get("/studies/{study_id}/archive.zip", response_class=FileResponse, responses=_DOWNLOAD_ERRORS)
def archive_zip(study_id: DbId, admin: CurrentAdmin, request: Request,
                include_simulated: Annotated[QueryBool | None, Query(
                    description="the report analyses simulated participants too (default: the protocol's "
                    "exclusions)")] = None):
    """``study<ID>-archive.zip``, the study archive of `merge-study archive`: the export tables and
    codebook, a Frictionless ``datapackage.json`` and a Psych-DS ``dataset_description.json``, the
    protocol files and hash, provenance and dependency versions, and the report when the data allows it."""
    from server.db.archive import write_archive

    with request.app.state.db.session() as s:
        get_study(s, study_id)
    tmp = _temp_dir()
    try:
        target = write_archive(request.app.state.db, tmp / f"study{study_id}-archive.zip", study_id=study_id,
                               include_simulated=include_simulated).path
    except ExportError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise fail(503, "export_failed", f"the archive could not be made: {exc}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return FileResponse(target, media_type="application/zip", filename=target.name,
                        headers={"Cache-Control": "no-store"},
                        background=BackgroundTask(shutil.rmtree, tmp, ignore_errors=True))
