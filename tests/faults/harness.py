"""Fault injection against a real `merge-study serve` (real workers, SQLite or PostgreSQL).

`FaultServer` starts the server, and can SIGKILL, SIGTERM and restart it on the same database.
`Driver` is a small driving client over the public protocol (docs/protocol.md): it records every
frame with the time it arrived. `check_stored` reads the export and counts what was lost: every
acknowledged answer must be there, and every tick up to about a second before the fault.
"""

from __future__ import annotations

import asyncio
import csv
import json
import sqlite3
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import psycopg
import websockets
from sqlalchemy.engine import make_url

from server.db import Database, queries
from server.db.export import export
from server.db.models import Participant
from study_protocol.schema import Protocol
from tests.integration.live_server import join_and_reach_trial
from tests.procs import ServeProcess

# ticks of a trial are on disk at most ~1 s after they happen: 5 ticks, plus slack for a loaded machine
TICKS_SLACK = 8
FIGURES: list[dict] = []  # one row per injected fault; written out by conftest for benchmarks/faults.py


def record(fault: str, backend: str, *, survived: bool, answers_acked: int = 0, answers_lost: int = 0,
           ticks_expected: int = 0, ticks_lost: int = 0, **extra) -> None:
    FIGURES.append({"fault": fault, "backend": backend, "injected": 1, "survived": int(survived),
                    "answers_acked": answers_acked, "answers_lost": answers_lost,
                    "ticks_expected": ticks_expected, "ticks_lost": ticks_lost, **extra})


class FaultServer(ServeProcess):
    """The server on a study of `protocol` (created on `db_url`, migrated first); `start` (again after
    a kill) on a new port."""

    def __init__(self, tmp: Path, db_url: str, protocol: Protocol, *, pool_size: int = 1,
                 env: dict | None = None, seed: int = 7):
        env = dict(env or {})
        if db_url.startswith("postgresql"):  # a shared database: serve refuses to start without the key
            env.setdefault("MERGE_STUDY_SECRET_KEY", "fault-tests-" + "k" * 32)
        super().__init__(tmp, db_url, pool_size=pool_size, env=env)
        db = Database(db_url)
        db.upgrade()
        with db.session() as s:
            queries.create_study(s, protocol, seed=seed, status="open")
        db.dispose()

    @property
    def backend(self) -> str:
        return "postgresql" if self.db_url.startswith("postgresql") else "sqlite"

    def start(self, timeout_s: float = 60.0) -> FaultServer:
        self.launch(new_port=True).wait_ready(timeout_s)
        return self

    def participant(self) -> tuple[httpx.Client, str]:
        client = httpx.Client(timeout=60)
        return client, join_and_reach_trial(self, client)  # type: ignore[arg-type]

    def state(self, token: str) -> dict:
        return httpx.get(f"{self.base}/api/p/{token}/state", timeout=60).json()

    def trial_id(self, token: str, index: int) -> int | None:
        db = Database(self.db_url)
        try:
            with db.session() as s:
                p = queries.participant_by_token(s, token)
                trial = queries.trial_by_index(s, p, index)
                return None if trial is None else trial.id
        finally:
            db.dispose()

    def step_of(self, token: str) -> tuple[str, int]:
        db = Database(self.db_url)
        try:
            with db.session() as s:
                p = s.get(Participant, queries.participant_by_token(s, token).id)
                return p.step, p.current_trial_index
        finally:
            db.dispose()


@dataclass
class Driver:
    """One participant's driving socket, frames recorded as (tick, arrival time)."""

    server: FaultServer
    token: str
    frames: list[tuple[int, float]] = field(default_factory=list)
    messages: list[dict] = field(default_factory=list)
    ws: object = None
    close_code: int | None = None

    async def connect(self) -> dict:
        self.ws = await websockets.connect(f"{self.server.ws_base}/ws/p/{self.token}", open_timeout=30)
        return await self.recv(30)

    async def recv(self, timeout: float = 15.0) -> dict:
        try:
            msg = json.loads(await asyncio.wait_for(self.ws.recv(), timeout))
        except websockets.ConnectionClosed as exc:
            self.close_code = exc.rcvd.code if exc.rcvd else None
            raise
        self.messages.append(msg)
        if msg["type"] == "frame":
            self.frames.append((msg["tick"], time.monotonic()))
        return msg

    async def until_tick(self, tick: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.frames or self.frames[-1][0] < tick:
            await self.recv(max(deadline - time.monotonic(), 0.1))

    async def until(self, kind: str, timeout: float = 120.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            msg = await self.recv(max(deadline - time.monotonic(), 0.1))
            if msg["type"] == kind:
                return msg

    async def for_seconds(self, seconds: float) -> None:
        """Read whatever comes for `seconds` (the drive goes on)."""
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            try:
                await self.recv(left)
            except TimeoutError:
                return

    async def closed(self, timeout: float = 60.0) -> int | None:
        """Read until the server closes the socket; its close code."""
        deadline = time.monotonic() + timeout
        try:
            while True:
                await self.recv(max(deadline - time.monotonic(), 0.1))
        except websockets.ConnectionClosed:
            return self.close_code

    def drop(self) -> None:
        """Abrupt TCP drop: no close frame, the connection just goes."""
        self.ws.transport.abort()

    @property
    def last_tick(self) -> int:
        return self.frames[-1][0] if self.frames else -1


def frames_between(frames: list[tuple[int, float]], start: float, end: float) -> list[tuple[int, float]]:
    return [f for f in frames if start <= f[1] <= end]


def rhythm(frames: list[tuple[int, float]]) -> tuple[float, int]:
    """The longest gap between consecutive frames [s], and the most frames within any 0.5 s."""
    times = [t for _, t in frames]
    gap = max((b - a for a, b in zip(times, times[1:], strict=False)), default=0.0)
    burst, j = 0, 0
    for i, t in enumerate(times):
        while times[j] < t - 0.5:
            j += 1
        burst = max(burst, i - j + 1)
    return gap, burst


class DatabaseLock:
    """Another writer holding the database: SQLite's write lock (`BEGIN IMMEDIATE`), or on PostgreSQL
    `LOCK TABLE <table> IN ACCESS EXCLUSIVE MODE`, for `seconds`, in a thread of the test process."""

    def __init__(self, db_url: str, seconds: float, table: str = "ticks"):
        self.db_url, self.seconds, self.table = db_url, seconds, table
        self.taken = threading.Event()
        self.started = self.ended = 0.0
        self._thread = threading.Thread(target=self._hold, daemon=True)

    def _hold(self) -> None:
        url = make_url(self.db_url)
        if url.get_backend_name() == "sqlite":
            conn = sqlite3.connect(url.database, timeout=30, isolation_level=None)
            conn.execute("BEGIN IMMEDIATE")
        else:
            conn = psycopg.connect(host=url.host, port=url.port or 5432, user=url.username,
                                   password=url.password, dbname=url.database)
            conn.execute(f"LOCK TABLE {self.table} IN ACCESS EXCLUSIVE MODE")
        self.started = time.monotonic()
        self.taken.set()
        time.sleep(self.seconds)
        self.ended = time.monotonic()
        conn.rollback()
        conn.close()

    def __enter__(self) -> DatabaseLock:
        self._thread.start()
        assert self.taken.wait(30), "could not take the database lock"
        return self

    def wait(self) -> None:
        self._thread.join(self.seconds + 30)

    def __exit__(self, *exc) -> None:
        self.wait()


def check_stored(server: FaultServer, expected: dict[int, int], answers: dict[int, tuple[int, int]]
                 ) -> tuple[int, int, int, dict[int, int]]:
    """From the export: (ticks expected, ticks lost, answers lost, the last tick stored of each trial).
    `expected` maps a trial id to the tick every tick up to which must be stored; `answers` a trial
    id to its acknowledged (q1, q2)."""
    with tempfile.TemporaryDirectory() as out:
        files = export(server.db_url, out)
        with open(files["ticks"], newline="") as f:
            stored: dict[int, set[int]] = {}
            for row in csv.DictReader(f):
                stored.setdefault(int(row["trial_id"]), set()).add(int(row["tick"]))
        with open(files["responses"], newline="") as f:
            got = {int(r["trial_id"]): (int(r["q1_value"]), int(r["q2_value"])) for r in csv.DictReader(f)}
    n = sum(upto + 1 for upto in expected.values() if upto >= 0)
    lost = sum(len(set(range(upto + 1)) - stored.get(tid, set())) for tid, upto in expected.items())
    answers_lost = sum(1 for tid, qa in answers.items() if got.get(tid) != qa)
    return n, lost, answers_lost, {tid: max(stored.get(tid, {-1})) for tid in expected}


def answer(server: FaultServer, client: httpx.Client, token: str, index: int, q1: int = 2, q2: int = 1):
    return client.post(f"{server.base}/api/p/{token}/answers",
                       json={"trial_index": index, "q1": q1, "q2": q2, "response_time_s": 1.0})

