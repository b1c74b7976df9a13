"""The virtual study's Ray engine: on a real local Ray of 2 CPUs it stores the same study as the local
engine, trial for trial, for one seed, with the same progress; without Ray, `--engine ray` ends in a
one-line error saying how to install it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import ray
from sqlalchemy import inspect, select

from server.bots.response import ResponseModel
from server.bots.virtual import RAY_MISSING, HumanSpec, VirtualStudyError, participant_public_id, run_virtual_study
from server.db import Database
from server.db.models import Event, Participant, Response, Tick, Trial

pytestmark = pytest.mark.integration

# columns whose values come from the clock or from a random token, not from the seed
WALL_TIME = {"created_at", "consent_at", "completed_at", "last_seen_at", "started_at", "ended_at", "at",
             "planner_elapsed_ms", "estimator_ms", "completion_code", "token"}
KEYS = {"id", "study_id", "participant_id", "trial_id"}


def _columns(model) -> list[str]:
    return [c.key for c in inspect(model).column_attrs if c.key not in WALL_TIME | KEYS]


def stored_study(db_url: str) -> dict[str, dict]:
    """Every stored field of every participant that does not depend on wall time, by public id:
    the participant's row, each trial's row, ticks and answers, and the events."""
    db = Database(db_url)
    out: dict[str, dict] = {}
    with db.session() as s:
        for p in s.scalars(select(Participant)):
            trials = []
            for t in s.scalars(select(Trial).where(Trial.participant_id == p.id).order_by(Trial.index)):
                ticks = [tuple(getattr(k, c) for c in _columns(Tick))
                         for k in s.scalars(select(Tick).where(Tick.trial_id == t.id).order_by(Tick.tick))]
                r = s.scalar(select(Response).where(Response.trial_id == t.id))
                answer = None if r is None else tuple(getattr(r, c) for c in _columns(Response))
                trials.append({"trial": tuple(getattr(t, c) for c in _columns(Trial)), "ticks": ticks,
                               "answer": answer})
            events = [(e.kind, e.detail, e.trial_id is not None)
                      for e in s.scalars(select(Event).where(Event.participant_id == p.id).order_by(Event.id))]
            out[p.public_id] = {"participant": tuple(getattr(p, c) for c in _columns(Participant)),
                                "has_completion_code": p.completion_code is not None, "trials": trials,
                                "events": events}
    db.dispose()
    return out


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray of 2 CPUs for the module (the engine uses the Ray it finds connected)."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


MODELS = [HumanSpec("gap"), HumanSpec("keep")]


@pytest.fixture(scope="module")
def both(local_ray, protocol, tmp_path_factory):
    """The same small study (2 participants, humans `gap,keep`: one each, kinematic world, seed 31) by each
    engine."""
    tmp = tmp_path_factory.mktemp("ray")
    runs = {}
    for engine in ("local", "ray"):
        url = f"sqlite:///{tmp / f'{engine}.sqlite'}"
        calls: list[tuple[int, int]] = []
        result = run_virtual_study(url, protocol, participants=2, human=MODELS, world="kinematic",
                                   seed=31, jobs=2, engine=engine, on_progress=lambda d, t, c=calls: c.append((d, t)))
        runs[engine] = (url, result, calls)
    return runs


def test_ray_stores_the_same_study_as_the_local_engine_trial_for_trial(both):
    (local_url, local, _), (ray_url, on_ray, _) = both["local"], both["ray"]
    assert (on_ray.engine, on_ray.jobs, on_ray.trials) == ("ray", 2, 2 * 19)
    assert on_ray.outcomes == local.outcomes and sum(on_ray.outcomes.values()) == 38
    assert on_ray.store_seconds > 0 and on_ray.cpu_seconds > 0
    a, b = stored_study(local_url), stored_study(ray_url)
    # participant k drives model k mod 2 on either engine, recorded on its row (label, in "participant")
    ids = [participant_public_id(31, h, "kinematic", n) for n, h in enumerate(MODELS)]
    assert set(a) == set(b) == set(ids)
    assert on_ray.participant_models == local.participant_models == ["gap", "keep"]
    assert [b[i]["participant"] for i in ids] == [a[i]["participant"] for i in ids]
    assert [
        b[i]["participant"][_columns(Participant).index("label")] for i in ids] == ["virtual:gap", "virtual:keep"]
    for public_id in a:
        assert len(b[public_id]["trials"]) == 19
        assert all(t["answer"] is not None and len(t["ticks"]) >= 2 for t in b[public_id]["trials"])
        for i, (x, y) in enumerate(zip(a[public_id]["trials"], b[public_id]["trials"], strict=True)):
            assert x == y, f"participant {public_id}, trial {i} differs"
        assert a[public_id] == b[public_id]
    # the Ray this process connected stays up: the engine only shuts down a Ray it started itself
    assert ray.is_initialized()


def test_ray_reports_every_trial_to_the_progress_bar_as_the_local_engine_does(both):
    for engine in ("local", "ray"):
        calls = both[engine][2]
        assert [d for d, _ in calls] == list(range(1, 39)), engine
        assert {t for _, t in calls} == {38}, engine


def test_ray_adds_participants_to_an_existing_study_like_the_local_engine(both):
    """The third participant of seed 31, added to each engine's study, is the same participant."""
    urls = {}
    for engine in ("local", "ray"):
        url = both[engine][0]
        run_virtual_study(url, None, participants=1, human=HumanSpec("gap"), world="kinematic", seed=31, jobs=1,
                          study_id=1, engine=engine)
        urls[engine] = url
    third = participant_public_id(31, HumanSpec("gap"), "kinematic", 2)
    a, b = stored_study(urls["local"]), stored_study(urls["ray"])
    assert len(b) == 3 and b[third] == a[third] and len(b[third]["trials"]) == 19


def test_a_failing_task_is_one_error_and_stores_nothing_of_its_participant(local_ray, protocol, tmp_path):
    """A task that raises (here: a world no task can build) ends the run with the task's own error;
    its participant stays created at consent, with no trial."""
    from server.bots.virtual import prepare
    from server.bots.virtual_ray import RayRun

    url = f"sqlite:///{tmp_path / 'fail.sqlite'}"
    db = Database(url)
    db.upgrade()
    _, ids = prepare(db, protocol, participants=1, human=HumanSpec("gap"), world="kinematic", seed=5)
    run = RayRun(None, 2)
    with pytest.raises(VirtualStudyError, match=r"failed on Ray: ValueError: unknown world 'flat'"):
        run.run(url, ids, "flat", [HumanSpec("gap")], ResponseModel(), 19, None)
    run.close()
    assert ray.is_initialized()  # not ours to shut down
    with db.session() as s:
        p = s.get(Participant, ids[0])
        assert p.step == "consent" and s.scalars(select(Trial).where(Trial.participant_id == p.id)).all() == []
    db.dispose()


def test_an_address_without_the_ray_engine_is_refused_before_the_database(tmp_path, protocol):
    url = f"sqlite:///{tmp_path / 'none.sqlite'}"
    with pytest.raises(VirtualStudyError, match="needs --engine ray"):
        run_virtual_study(url, protocol, participants=1, human=HumanSpec("gap"), world="kinematic",
                          address="127.0.0.1:6379")
    with pytest.raises(VirtualStudyError, match="--engine must be one of local, ray"):
        run_virtual_study(url, protocol, participants=1, human=HumanSpec("gap"), world="kinematic", engine="dask")
    assert not (tmp_path / "none.sqlite").exists()


# Python with `import ray` failing as it does where Ray is not installed, then the command
WITHOUT_RAY = "import sys, runpy; sys.modules['ray'] = None; sys.argv[0] = 'merge-study'; " \
              "runpy.run_module('server', run_name='__main__')"


@pytest.mark.parametrize("args", [("--engine", "ray"), ("--engine", "ray", "--address", "10.0.0.5:6379")])
def test_without_ray_the_ray_engine_is_a_one_line_error_naming_the_extra(tmp_path, args):
    env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}
    proc = subprocess.run([sys.executable, "-c", WITHOUT_RAY, "virtual-study", "--participants", "1", "--human", "gap",
                           "--world", "kinematic", "--db", f"sqlite:///{tmp_path / 'v.sqlite'}", "--no-progress",
                           *args], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == [f"error: {RAY_MISSING}"]
    assert "pip install -e .[ray]" in RAY_MISSING and proc.stdout == ""
    assert not (tmp_path / "v.sqlite").exists()  # nothing was created


@pytest.mark.parametrize(("args", "message"), [
    (("--address", "10.0.0.5:6379"), "--address is the address of a Ray cluster: it needs --engine ray"),
    (("--engine", "ray", "--address", "127.0.0.1:1"),
     "cannot reach the Ray cluster at 127.0.0.1:1: Connection refused"),
    (("--engine", "ray", "--address", "head-without-port"), "cannot reach the Ray cluster at head-without-port: "
                                                             "not HOST:PORT"),
], ids=["address-without-ray", "nothing-listening", "no-port"])
def test_a_wrong_address_is_a_one_line_error_and_creates_nothing(tmp_path, args, message):
    """(Ray itself retries an address where nothing listens for ever: the command tries the port first.)"""
    env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}
    proc = subprocess.run([sys.executable, "-m", "server", "virtual-study", "--participants", "1", "--human", "gap",
                           "--world", "kinematic", "--db", f"sqlite:///{tmp_path / 'v.sqlite'}", "--no-progress",
                           *args], capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert proc.stderr.strip().splitlines() == [f"error: {message}"]
    assert not (tmp_path / "v.sqlite").exists()
