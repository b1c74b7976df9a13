"""Faults injected into a live server with real workers; after each, the participant continues at the
right step, and the export holds every acknowledged answer and every tick up to about a second
before the fault (docs/reliability.md has the table and the figures of the last run)."""

from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from tests.faults.conftest import BACKENDS
from tests.faults.harness import (
    TICKS_SLACK,
    DatabaseLock,
    Driver,
    FaultServer,
    answer,
    check_stored,
    frames_between,
    record,
    rhythm,
)
from tests.integration.live_server import quick_protocol

pytestmark = pytest.mark.integration

GRACE_S = 1.5


def _protocol(slow: bool = False):
    # low selfishness factors and an even start keep the key-less drives free of collisions
    p = quick_protocol(grace_period_s=GRACE_S, symmetric_start=True, alphas=[0.2, 0.4],
                       practice_road_m=200.0 if slow else 100.0)
    if slow:  # both cars start at 7.5 m/s: the 200 m practice drive lasts about 27 s
        p = p.model_copy(update={"start": p.start.model_copy(update={
            "human_speed_mps": 7.5, "robot_speed_mean_mps": 7.5})})
    return p


@pytest.fixture
def make_server(tmp_path, new_db):
    servers: list[FaultServer] = []

    def make(backend: str, slow: bool = False, **kw) -> FaultServer:
        srv = FaultServer(tmp_path, new_db(backend), _protocol(slow), **kw)
        servers.append(srv)
        return srv.start()

    yield make
    for srv in servers:
        srv.stop()


def _wait_step(srv: FaultServer, token: str, want: tuple[str, int], timeout_s: float = 60.0) -> tuple[str, int]:
    deadline = time.monotonic() + timeout_s
    while True:
        got = srv.step_of(token)
        if got == want or time.monotonic() > deadline:
            return got
        time.sleep(0.2)


async def _next_trial_drives(srv: FaultServer, token: str, index: int) -> None:
    """The participant's socket now drives trial `index`: hello, then frames after the countdown."""
    d = Driver(srv, token)
    hello = await d.connect()
    assert hello["type"] == "hello" and hello["trial_index"] == index, hello
    await d.until_tick(2, timeout=60)
    await d.ws.close()


def _stored(srv, fault, *, token, trial_index, upto, seen=None, answers=None, survived=True, **extra):
    """Every tick up to `upto` and every acknowledged answer in the export; `seen` is the last tick the
    client saw before the fault (the figures say how far behind it storage was)."""
    tid = srv.trial_id(token, trial_index)
    n, lost, answers_lost, last = check_stored(srv, {tid: upto}, answers or {})
    if seen is not None:
        extra["stored_behind_s"] = round(max(seen - last[tid], 0) * 0.2, 1)
    record(fault, srv.backend, survived=survived and lost == 0 and answers_lost == 0,
           answers_acked=len(answers or {}), answers_lost=answers_lost, ticks_expected=n, ticks_lost=lost, **extra)
    assert lost == 0, f"{lost} of the first {n} ticks of trial {tid} are not in the export"
    assert answers_lost == 0


@pytest.mark.parametrize("backend", ["sqlite"])
def test_worker_sigkill_mid_drive(make_server, backend):
    """The worker dies: the participant is told, the trial is stored aborted with its ticks up to about a
    second before, the participant moves to the next trial, and a new worker drives it."""
    srv = make_server(backend)
    _, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(25)
        import os
        import signal

        for pid in srv.workers():
            os.kill(pid, signal.SIGKILL)
        code = await d.closed()
        assert code == 1011 and any(m.get("code") == "internal" for m in d.messages)
        return d.last_tick

    last = asyncio.run(go())
    assert _wait_step(srv, token, ("trial", 1)) == ("trial", 1)
    asyncio.run(_next_trial_drives(srv, token, 1))
    _stored(srv, "worker SIGKILL mid-drive", token=token, trial_index=0, upto=last - TICKS_SLACK, seen=last)


@pytest.mark.parametrize("backend", BACKENDS)
def test_server_sigkill_and_restart(make_server, backend):
    """Issue 13, point 1: the server is SIGKILLed mid-drive; after a restart the participant drives on
    (the next trial), never stuck at an ended trial; the orphaned worker stores what it had and exits."""
    srv = make_server(backend)
    _, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(25)
        srv.kill()
        return d.last_tick

    last = asyncio.run(go())
    srv.start()
    assert _wait_step(srv, token, ("trial", 1)) == ("trial", 1)
    state = srv.state(token)
    assert state["step"] == "trial" and state["trial_index"] == 1
    asyncio.run(_next_trial_drives(srv, token, 1))
    deadline = time.monotonic() + 30
    while srv.alive_children() and time.monotonic() < deadline:  # orphans exit once they see the pipe gone
        time.sleep(0.2)
    assert not [p for p in srv.alive_children() if p not in srv.workers()], "an orphaned worker kept running"
    _stored(srv, "server SIGKILL mid-drive, restart", token=token, trial_index=0, upto=last - TICKS_SLACK, seen=last)


@pytest.mark.parametrize("backend", BACKENDS)
def test_server_sigterm_and_restart(make_server, backend):
    """A graceful stop mid-drive: the server and its workers exit promptly, the ticks handed over are
    stored; the restart stores the trial aborted and moves the participant on."""
    srv = make_server(backend)
    _, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(25)
        code = await asyncio.to_thread(srv.terminate, 30)
        assert code in (0, -15), "".join(srv.output)  # uvicorn re-raises SIGTERM once it has shut down
        return d.last_tick

    last = asyncio.run(go())
    deadline = time.monotonic() + 15
    while srv.alive_children() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not srv.alive_children(), "a worker outlived the server's shutdown"
    srv.start()
    assert _wait_step(srv, token, ("trial", 1)) == ("trial", 1)
    asyncio.run(_next_trial_drives(srv, token, 1))
    _stored(srv, "server SIGTERM mid-drive, restart", token=token, trial_index=0, upto=last - TICKS_SLACK, seen=last)


def test_tcp_drop_within_grace_then_past_grace(make_server):
    """An abrupt drop (no close frame): back within the grace period the drive resumes and runs to its
    end with every tick stored and the answer acknowledged; a second drop past it aborts the trial."""
    srv = make_server("sqlite")
    client, token = srv.participant()

    async def within():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(8)
        d.drop()
        await asyncio.sleep(GRACE_S / 3)
        d2 = Driver(srv, token)
        hello = await d2.connect()
        assert hello["resumed"] and hello["trial_index"] == 0
        end = await d2.until("trial_end")
        assert end["next_step"] == "questions"
        ticks = sorted({t for t, _ in d.frames} | {t for t, _ in d2.frames})
        return ticks[-1]

    last = asyncio.run(within())
    r = answer(srv, client, token, 0)
    assert r.status_code == 200 and r.json()["step"] == "trial"
    _stored(srv, "TCP drop within the grace period", token=token, trial_index=0, upto=last,
            answers={srv.trial_id(token, 0): (2, 1)})

    async def past():
        d = Driver(srv, token)
        hello = await d.connect()
        assert hello["trial_index"] == 1
        await d.until_tick(20)
        d.drop()
        return d.last_tick

    last = asyncio.run(past())
    assert _wait_step(srv, token, ("trial", 2), timeout_s=GRACE_S + 30) == ("trial", 2)
    _stored(srv, "TCP drop past the grace period", token=token, trial_index=1, upto=last - TICKS_SLACK, seen=last)


def test_silent_client(make_server):
    """A client that stops reading (and so answering pings) is taken for gone: the server's ping
    (every 5 s, 10 s to answer) closes it, the drive pauses, the grace period runs out, and the
    participant moves to the next trial. The practice drive is slowed down (200 m at 7.5 m/s,
    about 27 s) to outlast the ping timeout; a shorter drive just ends, and the page, once it
    answers again, shows the questions."""
    srv = make_server("sqlite", slow=True)
    _, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(20)
        d.ws.transport.pause_reading()  # the socket stays open, but nothing is read or answered
        silent_at = time.monotonic()
        step = await asyncio.to_thread(_wait_step, srv, token, ("trial", 1), 40)
        moved_on_s = round(time.monotonic() - silent_at, 1)
        d.drop()
        return d.last_tick, step, moved_on_s

    last, step, moved_on_s = asyncio.run(go())
    assert step == ("trial", 1)
    _stored(srv, "silent client (no pongs)", token=token, trial_index=0, upto=last - TICKS_SLACK, seen=last,
            moved_on_after_s=moved_on_s)


@pytest.mark.parametrize("backend", BACKENDS)
def test_database_lock_during_a_drive_and_an_answer(make_server, backend):
    """Issue 13, point 2: another writer holds the database for 5 s mid-drive. The drive keeps its 5 Hz
    frames (no freeze, no burst after), and every tick is stored once the lock goes. Then an answer
    sent while the database is locked for 5 s is stored, then acknowledged."""
    srv = make_server(backend)
    client, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(3)
        with DatabaseLock(srv.db_url, 5.0) as lock:
            await d.for_seconds(5.0)
        end = await d.until("trial_end")
        return d, lock, end

    d, lock, end = asyncio.run(go())
    assert end["next_step"] == "questions"
    during = frames_between(d.frames, lock.started, lock.ended)
    gap, burst = rhythm(frames_between(d.frames, lock.started - 0.5, lock.ended + 2.0))
    ticks = [t for t, _ in d.frames]
    assert ticks == list(range(ticks[0], ticks[-1] + 1))
    # 5 Hz is 25 frames in 5 s; generous bounds for a loaded machine, far from a 4 s freeze + burst
    assert len(during) >= 15, f"only {len(during)} frames during the 5 s lock"
    assert gap < 1.5, f"a {gap:.2f} s gap between frames around the lock"
    assert burst <= 8, f"{burst} frames within 0.5 s after the lock"
    _stored(srv, "database lock 5 s during a drive", token=token, trial_index=0, upto=ticks[-1],
            frames_during_lock=len(during), max_gap_s=round(gap, 2), max_frames_per_half_s=burst)

    with DatabaseLock(srv.db_url, 5.0, table="responses") as lock:
        r = answer(srv, client, token, 0)
        acked_at = time.monotonic()
    assert r.status_code == 200 and r.json()["step"] == "trial"
    assert acked_at >= lock.ended  # the answer waited for the lock, and was stored before the reply
    assert srv.step_of(token) == ("trial", 1)
    _stored(srv, "database lock 5 s during an answer", token=token, trial_index=0, upto=ticks[-1],
            answers={srv.trial_id(token, 0): (2, 1)})


@pytest.mark.parametrize("backend", BACKENDS)
def test_database_unavailable_past_the_bound(make_server, backend):
    """The database stays locked past the storage bound (here 2.5 s): the drive stops cleanly (no burst
    of frames), the participant is told, and once the lock goes the trial is stored aborted with every
    tick it ran and the participant is at the next trial."""
    srv = make_server(backend, env={"MERGE_STUDY_STORE_BOUND_S": "2.5"})
    _, token = srv.participant()

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(3)
        with DatabaseLock(srv.db_url, 6.0) as lock:
            code = await d.closed(timeout=40)
        return d, lock, code

    d, lock, code = asyncio.run(go())
    assert code == 1011 and any(m.get("code") == "internal" for m in d.messages)
    gap, burst = rhythm(d.frames)
    assert burst <= 8
    after = [t for t, at in d.frames if at > lock.ended]
    assert not after, f"frames after the drive stopped: {after}"
    assert srv.step_of(token) == ("trial", 1)
    _stored(srv, "database unavailable past the bound", token=token, trial_index=0, upto=d.last_tick)


class _Starver:
    """Starves the session workers (no fault in the database): SIGSTOP them for `stop_s`, SIGCONT for
    `run_s`, `cycles` times, in a thread; the workers always continued at the end."""

    def __init__(self, srv: FaultServer, *, stop_s: float, run_s: float, cycles: int):
        import threading

        self.srv, self.stop_s, self.run_s, self.cycles = srv, stop_s, run_s, cycles
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _signal(self, pids, sig) -> None:
        import os

        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass

    def _run(self) -> None:
        import signal

        try:
            for _ in range(self.cycles):
                pids = self.srv.workers()
                self._signal(pids, signal.SIGSTOP)
                try:
                    time.sleep(self.stop_s)
                finally:
                    self._signal(pids, signal.SIGCONT)
                time.sleep(self.run_s)
        finally:
            self.done.set()

    def __enter__(self) -> _Starver:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._thread.join(self.cycles * (self.stop_s + self.run_s) + 30)


class _Dashboard:
    """Polls the study dashboard's `nodes` (this node's load) as a logged-in experimenter, in a thread."""

    def __init__(self, srv: FaultServer):
        import threading

        from server.auth import hash_password
        from server.db import Database, queries

        db = Database(srv.db_url)
        with db.session() as s:
            queries.create_admin(s, "ops", hash_password("a long enough password"))
        db.dispose()
        self.client = httpx.Client(base_url=srv.base, timeout=60)
        r = self.client.post("/api/admin/login", json={"username": "ops", "password": "a long enough password"})
        assert r.status_code == 200, r.text
        self.seen: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def once(self) -> dict:
        r = self.client.get("/api/admin/studies/1/dashboard")
        assert r.status_code == 200, r.text
        return r.json()["nodes"][0]

    def _run(self) -> None:
        while not self._stop.wait(0.5):
            self.seen.append(self.once())

    def __enter__(self) -> _Dashboard:
        self.seen.append(self.once())
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(60)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_starved_worker_is_not_aborted_while_its_writer_progresses(make_server, backend):
    """Issue 23: under CPU starvation (here the session worker stopped for 3 s out of every 4, longer
    than the store's bound of 2.5 s each time; the database is fine) the drive is slow but not ended:
    its writer stores ticks whenever the worker runs, so the drive runs to its end with every tick
    stored. (Before, the bound was the oldest unstored tick's age in wall time: the first stop ended
    the drive with "the database stored no tick for 2.5 s".) A truly stuck writer still ends the drive:
    `test_database_unavailable_past_the_bound`."""
    srv = make_server(backend, slow=True, env={"MERGE_STUDY_STORE_BOUND_S": "2.5"})
    _, token = srv.participant()
    dashboard = _Dashboard(srv)

    async def go():
        d = Driver(srv, token)
        await d.connect()
        await d.until_tick(3)
        with dashboard, _Starver(srv, stop_s=3.0, run_s=1.0, cycles=3) as starver:
            end = await d.until("trial_end", timeout=180)
        return d, end, starver

    d, end, starver = asyncio.run(go())
    assert starver.done.is_set()
    # the dashboard said the node was overloaded while it was starved, and why; and not once it ended
    over = [n for n in dashboard.seen if n["overloaded"]]
    assert over, dashboard.seen[-3:]
    assert any("missed" in r for n in over for r in n["reasons"]) and over[0]["this_node"] and over[0]["drives"] == 1
    after = dashboard.once()
    assert after["drives"] == 0 and not after["overloaded"]
    assert end["outcome"] != "aborted" and end["next_step"] == "questions", end
    assert not [m for m in d.messages if m["type"] == "error"]
    ticks = [t for t, _ in d.frames]
    assert ticks == list(range(ticks[0], ticks[-1] + 1))
    gap, burst = rhythm(d.frames)
    assert gap >= 2.5  # the worker was starved indeed
    assert srv.step_of(token) == ("questions", 0)
    _stored(srv, "worker starved (SIGSTOP 3 s of every 4, x3)", token=token, trial_index=0, upto=ticks[-1],
            max_gap_s=round(gap, 2))
