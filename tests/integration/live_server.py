"""A real `merge-study serve` on a free loopback port, for integration tests."""

from __future__ import annotations

import subprocess
from contextlib import contextmanager
from pathlib import Path

import httpx

from server.db import Database, queries
from study_protocol import load_protocol
from study_protocol.schema import Protocol
from tests.procs import ServeProcess


def quick_protocol(*, countdown_s: int = 1, grace_period_s: float = 60.0, trials: int | None = None,
                   practice_road_m: float = 100.0, time_cap_s: float | None = None,
                   symmetric_start: bool = False, alphas: list[float] | None = None) -> Protocol:
    """The paper's protocol with a shorter countdown / grace period, to keep tests quick.
    `symmetric_start`: the robot starts at the human's speed (no random start speed).
    `alphas`: only these selfishness factors (the practice trial takes the last one)."""
    p = load_protocol()
    if alphas:
        p = p.model_copy(update={
            "conditions": p.conditions.model_copy(update={"alphas": list(alphas)}),
            "schedule": p.schedule.model_copy(update={"practice_condition": p.schedule.practice_condition.model_copy(
                update={"alpha": alphas[-1]})})})
    if symmetric_start:
        p = p.model_copy(update={"start": p.start.model_copy(update={
            "robot_speed_sd_mps": 0.0, "robot_speed_mean_mps": p.start.human_speed_mps})})
    trial = p.trial.model_copy(update={"countdown_s": countdown_s, "grace_period_s": grace_period_s,
                                       **({"time_cap_s": time_cap_s} if time_cap_s else {})})
    sched = p.schedule.model_copy(update={
        "practice_condition": p.schedule.practice_condition.model_copy(update={"road_length_m": practice_road_m}),
        **({"trials": trials} if trials else {})})
    return p.model_copy(update={"trial": trial, "schedule": sched})


class LiveServer(ServeProcess):
    """The running server: its addresses, `study_link`, `process` and `output` (tests/procs.py)."""

    @property
    def process(self) -> subprocess.Popen:
        return self.proc

    def db(self) -> Database:
        return Database(self.db_url)


@contextmanager
def live_server(tmp_path: Path, *, protocol: Protocol | None = None, pool_size: int = 1, world: str = "sumo",
                seed: int = 7, timeout_s: float = 240.0, args: tuple[str, ...] = (),
                env: dict[str, str] | None = None):
    """`args`: more `merge-study serve` options (e.g. ("--max-workers", "1")); `env`: more environment."""
    db_url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    if protocol is not None:
        db = Database(db_url)
        db.upgrade()
        with db.session() as s:
            queries.create_study(s, protocol, seed=seed, status="open")
        db.dispose()
    server = LiveServer(tmp_path, db_url, pool_size=pool_size, world=world, args=args, env=env).launch()
    try:
        yield server.wait_ready(timeout_s)
    finally:
        server.stop()


def join_and_reach_trial(server: LiveServer, client: httpx.Client, query: str = "") -> str:
    r = client.get(server.base + server.study_link + query, follow_redirects=False)
    assert r.status_code == 303
    token = r.headers["location"].rsplit("/", 1)[1]
    api = f"{server.base}/api/p/{token}"
    assert client.post(f"{api}/consent", json={"agree": True}).status_code == 200
    assert client.post(f"{api}/demographics", json={"gender": "female", "age": 30,
                                                     "driving_licence": True}).status_code == 200
    assert client.post(f"{api}/instructions", json={}).json()["step"] == "trial"
    return token
