"""Planning a study from the admin page: the power curve of its protocol with a shipped or a fitted
population (`merge-study power`), and fitting the study's own participants, e.g. a pilot's, to
themselves (`merge-study calibrate --study-id`), whose population the power curve can then use.

Each is a job: a `merge-study` subprocess at a low CPU priority (`nice -n 10`, `Jobs.nice`), so the
drives this node runs keep their tick budget (the scheduler gives them the CPU first; a job on a busy
node runs slowly, not them); one job of each kind per study at a time. Jobs and their results live
in this node's memory and a temporary folder: a restart forgets them (the figures can be made again;
`merge-study power` and `calibrate` make the same ones).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Request
from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, field_validator

import study_protocol
from server.api.admin.context import fail
from server.api.admin.security import DOCUMENTED, AdminAPIRoute, CurrentAdmin
from server.api.admin.studies import ERRORS, get_study
from server.api.guards import DbId
from server.db import queries
from study_protocol.loader import protocol_json

router = APIRouter(prefix="/api/admin", tags=["admin"], route_class=AdminAPIRoute, dependencies=DOCUMENTED)
POPULATIONS_DIR = Path(study_protocol.__file__).resolve().parent / "populations"
SHIPPED = ("paper", "example")  # study_protocol/populations/<id>.toml
KINDS = ("power", "fit")
_JOB_ERRORS = {**ERRORS, 409: ERRORS[404]}


@dataclass
class Job:
    kind: str
    study_id: int
    params: dict
    folder: Path
    started_at: float = field(default_factory=time.time)
    state: str = "running"  # running, done, failed
    ended_at: float | None = None
    message: str = ""
    result: dict | None = None
    proc: subprocess.Popen | None = None

    def out(self) -> dict:
        return {"kind": self.kind, "state": self.state, "params": self.params, "started_at": self.started_at,
                "ended_at": self.ended_at, "message": self.message, "result": self.result}


class Jobs:
    """This node's planning jobs, by (study, kind); a finished job stays until the next of its kind."""

    def __init__(self, nice: int = 10):
        self.nice = nice  # the jobs' niceness (0: as the server; 19: the lowest priority)
        self._jobs: dict[tuple[int, str], Job] = {}
        self._lock = threading.Lock()

    def get(self, study_id: int, kind: str) -> Job | None:
        with self._lock:
            return self._jobs.get((study_id, kind))

    def fitted_population(self, study_id: int) -> Path | None:
        job = self.get(study_id, "fit")
        path = None if job is None or job.state != "done" else job.folder / "fitted.toml"
        return path if path is not None and path.is_file() else None

    def start(self, job: Job, argv: list[str], env: dict[str, str], read: Callable[[Job], dict]) -> Job:
        with self._lock:
            old = self._jobs.get((job.study_id, job.kind))
            if old is not None and old.state == "running":
                raise fail(409, "job_running", f"a {job.kind} job of study {job.study_id} is running; wait for it")
            self._jobs[(job.study_id, job.kind)] = job
        if old is not None:
            shutil.rmtree(old.folder, ignore_errors=True)
        nice = ["nice", "-n", str(self.nice)] if self.nice and shutil.which("nice") else []
        log = (job.folder / "log.txt").open("wb")
        job.proc = subprocess.Popen(nice + argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    cwd=job.folder, env=env)
        log.close()
        threading.Thread(target=self._watch, args=(job, read), daemon=True, name=f"{job.kind}-{job.study_id}").start()
        return job

    def _watch(self, job: Job, read) -> None:
        code = job.proc.wait()
        text = (job.folder / "log.txt").read_text(encoding="utf-8", errors="replace")
        errors = [line for line in text.splitlines() if line.startswith("error: ")]
        try:
            if code != 0:
                last = text.strip().splitlines()[-1] if text.strip() else "no output"
                raise RuntimeError(errors[-1].removeprefix("error: ") if errors else
                                   f"the job stopped (exit code {code}): {last}")
            result = read(job)
        except Exception as exc:  # the job's own failure, shown on the page
            job.message, job.state = str(exc), "failed"
        else:
            job.result, job.state = result, "done"
        job.ended_at = time.time()

    def close(self) -> None:
        """Stop the running jobs and remove every job's folder (the node is shutting down)."""
        with self._lock:
            jobs, self._jobs = list(self._jobs.values()), {}
        for job in jobs:
            if job.proc is not None and job.proc.poll() is None:
                job.proc.terminate()
                try:
                    job.proc.wait(10)
                except subprocess.TimeoutExpired:
                    job.proc.kill()
            shutil.rmtree(job.folder, ignore_errors=True)


def jobs_of(request: Request) -> Jobs:
    return request.app.state.admin.jobs


class PowerIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    population: str = Field(default="paper", description="paper, example, or fitted (this study's fit)")
    sizes: list[Annotated[int, Field(ge=2, le=200)]] = Field(default=[10, 21, 40], min_length=1, max_length=6)
    replicates: int = Field(default=100, ge=10, le=1000)

    @field_validator("sizes")
    @classmethod
    def _sizes(cls, v):
        return sorted(set(v))


class FitIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    include_simulated: bool = False


class JobOut(BaseModel):
    kind: Literal["power", "fit"]
    state: Literal["none", "running", "done", "failed"]
    params: dict = {}
    started_at: float | None = None
    ended_at: float | None = None
    message: str = ""
    result: dict | None = None


class PopulationOut(BaseModel):
    id: str
    name: str
    description: str
    fitted: bool  # carries the record of a fit ([calibration])


def _command() -> list[str]:
    return [sys.executable, "-m", "server"]


def _env(request: Request) -> dict[str, str]:
    env = {**os.environ, "MERGE_STUDY_DB_URL": request.app.state.admin.settings.db_url}
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def _read_power(job: Job) -> dict:
    data = json.loads((job.folder / "power.json").read_text(encoding="utf-8"))
    keep = ("sizes", "replicates", "level", "target", "pool_participants", "tests", "smallest_n", "population")
    return {k: data[k] for k in keep if k in data}


def _read_fit(job: Job) -> dict:
    data = tomllib.loads((job.folder / "fitted.toml").read_text(encoding="utf-8"))
    record = data.get("calibration", {})
    return {"participants": record.get("participants", []), "population": data["model"][0].get("params", {})}


@router.get("/populations", response_model=list[PopulationOut], responses=ERRORS)
def populations(admin: CurrentAdmin):
    """The shipped populations of simulated participants a power curve can use (a study's own fit is
    `fitted`, offered on its dashboard once its fit job is done)."""
    out = []
    for pid in SHIPPED:
        path = POPULATIONS_DIR / f"{pid}.toml"
        if path.is_file():
            data = tomllib.loads(path.read_text(encoding="utf-8"))
            out.append(PopulationOut(id=pid, name=data.get("name", pid), description=data.get("description", ""),
                                     fitted="calibration" in data))
    return out


def _job_out(job: Job | None, kind: str) -> JobOut:
    return JobOut(kind=kind, state="none") if job is None else JobOut(**job.out())


@router.get("/studies/{study_id}/power", response_model=JobOut, responses=ERRORS)
def power_status(study_id: DbId, admin: CurrentAdmin, request: Request):
    """The study's power job: its state and, when done, the power per test and size
    (`merge-study power`'s power.json: tests -> size -> power with its 95 % interval; smallest_n)."""
    with request.app.state.db.session() as s:
        get_study(s, study_id)
    return _job_out(jobs_of(request).get(study_id, "power"), "power")


@router.post("/studies/{study_id}/power", response_model=JobOut, status_code=202, responses=_JOB_ERRORS)
def power_start(study_id: DbId, body: PowerIn, admin: CurrentAdmin, request: Request):
    """Start the power curve of the study's protocol: simulated participants drawn from the population
    (the kinematic world), the report's pooled tests on `replicates` studies of each size. 409 while
    one runs; 422 for an unknown population or `fitted` before the study's fit is done."""
    jobs = jobs_of(request)
    with request.app.state.db.session() as s:
        protocol = queries.get_protocol(get_study(s, study_id))
    if body.population == "fitted":
        source = jobs.fitted_population(study_id)
        if source is None:
            raise fail(422, "no_fit", f"study {study_id} has no fitted population yet: fit its participants first")
    elif body.population in SHIPPED:
        source = POPULATIONS_DIR / f"{body.population}.toml"
    else:
        raise fail(422, "unknown_population", f"population {body.population!r}: expected one of "
                   f"{', '.join((*SHIPPED, 'fitted'))}")
    folder = Path(tempfile.mkdtemp(prefix=f"merge-study-power-{study_id}-"))
    (folder / "protocol.json").write_text(protocol_json(protocol), encoding="utf-8")
    shutil.copy(source, folder / "population.toml")
    argv = _command() + ["power", "--protocol", "protocol.json", "--population", "population.toml",
                         "--sizes", ",".join(map(str, body.sizes)), "--replicates", str(body.replicates),
                         "--world", "kinematic", "--seed", "0", "--out", "."]
    job = Job("power", study_id, body.model_dump(), folder)
    return _job_out(jobs.start(job, argv, _env(request), _read_power), "power")


@router.get("/studies/{study_id}/fit", response_model=JobOut, responses=ERRORS)
def fit_status(study_id: DbId, admin: CurrentAdmin, request: Request):
    """The study's fit job: its state and, when done, each participant's alpha_H, delay and noise and
    the fitted population's parameters."""
    with request.app.state.db.session() as s:
        get_study(s, study_id)
    return _job_out(jobs_of(request).get(study_id, "fit"), "fit")


@router.post("/studies/{study_id}/fit", response_model=JobOut, status_code=202, responses=_JOB_ERRORS)
def fit_start(study_id: DbId, body: FitIn, admin: CurrentAdmin, request: Request):
    """Fit each of the study's participants to themself (`merge-study calibrate --study-id`); the job
    fails with the reason when none has a finished drive. 409 while one runs."""
    with request.app.state.db.session() as s:
        get_study(s, study_id)
    folder = Path(tempfile.mkdtemp(prefix=f"merge-study-fit-{study_id}-"))
    argv = _command() + ["calibrate", "--study-id", str(study_id), "--out", "fitted.toml"]
    if body.include_simulated:
        argv.append("--include-simulated")
    job = Job("fit", study_id, body.model_dump(), folder)
    return _job_out(jobs_of(request).start(job, argv, _env(request), _read_fit), "fit")


@router.get("/studies/{study_id}/fit/population.toml", response_class=Response, responses=ERRORS)
def fitted_file(study_id: DbId, admin: CurrentAdmin, request: Request):
    """The study's fitted population file (for `merge-study power --population` or `virtual-study`)."""
    with request.app.state.db.session() as s:
        get_study(s, study_id)
    path = jobs_of(request).fitted_population(study_id)
    if path is None:
        raise fail(404, "no_fit", f"study {study_id} has no fitted population")
    return Response(path.read_bytes(), media_type="application/toml", headers={
        "Content-Disposition": f'attachment; filename="study{study_id}-population.toml"',
        "Cache-Control": "no-store"})
