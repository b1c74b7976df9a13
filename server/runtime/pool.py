"""A pool of session worker processes, kept ahead of the arrivals so a trial starts without waiting.

Policy (sized to the load):
- Idle workers kept started ahead: `target_idle()`. At rest `size` of them; while workers are busy,
  `size` less the busy ones but never fewer than `min(size, MIN_SPARE)`: `size` is what a node keeps
  ready for a wave of arrivals, and the wave, once it drives, does not need another `size` spares
  (each spare is a process of about 7 MB USS, and its start is CPU work on the cores the running drives
  need: docs/benchmarks.md). More while participants arrive fast: the arrival rate of the last
  `window_s` times `lead_s` (how far ahead to be ready). A burst of 50 arrivals in 10 s thus finds the
  pool growing ahead of it instead of behind it.
- At most `max_starting` workers are starting at once (a start is CPU work on the cores the running
  drives need), unless a participant is waiting for one, which always starts at once.
- A worker whose trial ended goes back to the idle list (most recently used first: its world and
  planner are warm), so a participant's next trial normally reuses a worker; idle workers beyond the
  target are stopped once they have been idle for `idle_timeout_s`.
- `max_workers` caps the worker processes of the node (idle and busy): beyond it an arrival waits.

Workers are started by multiprocessing's fork server (`start_method="forkserver"`, the default): one
clean process, started fresh (the server process has threads, and libsumo must start clean), imports
the worker's code once (server/runtime/zygote.py) and forks each worker from it, so a start costs a
fork and the code's pages are shared; `"spawn"` starts each worker as a fresh interpreter instead.
The server process watches each worker's pipe with the event loop's reader, so frames are relayed as
soon as they arrive, without a thread per worker.
"""

from __future__ import annotations

import asyncio
import logging
import math
import multiprocessing as mp
import os
import time
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import Connection

from server.runtime import messages as m
from server.runtime.worker import worker_main

log = logging.getLogger("merge_study.pool")

START_METHODS = ("forkserver", "spawn")
MIN_SPARE = 2  # idle workers kept while the node is busy, whatever it drives (at most `size`)
ZYGOTE = "server.runtime.zygote"  # what the fork server imports once


class WorkerHandle:
    """The server's side of one worker process."""

    def __init__(self, process: mp.process.BaseProcess, conn: Connection):
        self.process = process
        self.conn = conn
        self.ready = asyncio.Event()
        self.dead = False
        self.idle_since = time.monotonic()
        self.trials_run = 0
        self.stop_reason: str | None = None  # why the pool stopped it (None: it was not asked to stop)
        self.on_message: Callable[[object], None] | None = None  # set by the session using it

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def alive(self) -> bool:
        return not self.dead and self.process.is_alive()

    def send(self, msg: object) -> bool:
        if self.dead:
            return False
        try:
            self.conn.send(msg)
            return True
        except (BrokenPipeError, EOFError, OSError):
            self.dead = True
            return False


def _log_unexpected_exit(process: mp.process.BaseProcess) -> None:
    process.join(5)
    code = process.exitcode
    how = ("still running after its connection closed" if code is None
           else f"killed by signal {-code}" if code < 0 else f"exit code {code}")
    log.warning("worker %s exited unexpectedly (%s)", process.pid, how)


class WorkerPool:
    def __init__(self, db_url: str, size: int = 2, idle_timeout_s: float = 60.0, *,
                 start_method: str | None = None, max_workers: int = 0, max_starting: int = 2,
                 lead_s: float = 10.0, window_s: float = 30.0):
        self.db_url = db_url
        self.size = size
        self.idle_timeout_s = idle_timeout_s
        self.max_workers = max_workers  # 0: no cap
        self.max_starting = max(max_starting, 1)
        self.lead_s = lead_s
        self.window_s = window_s
        self.spawned = 0  # worker processes started over the pool's life
        self.start_method = start_method or os.environ.get("MERGE_STUDY_WORKER_START", "forkserver")
        if self.start_method not in START_METHODS:
            raise ValueError(f"worker start method must be one of {', '.join(START_METHODS)}, "
                             f"not {self.start_method!r}")
        self._ctx = mp.get_context(self.start_method)
        if self.start_method == "forkserver":
            self._ctx.set_forkserver_preload([ZYGOTE])
        self._idle: list[WorkerHandle] = []
        self._all: set[WorkerHandle] = set()
        self._arrivals: deque[float] = deque()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self._trimmer: asyncio.Task | None = None

    # --- lifecycle ------------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        if self.start_method == "forkserver":
            # the fork server's start (one interpreter importing the worker's code) off the event loop
            await asyncio.to_thread(_start_fork_server)
        self._top_up()
        self._trimmer = asyncio.create_task(self._trim_idle(), name="pool-trim")

    async def _trim_idle(self) -> None:
        while not self._closing:
            await asyncio.sleep(min(self.idle_timeout_s / 2, 5.0))
            now = time.monotonic()
            target = self.target_idle()
            # oldest idle first; keep `target` of them whatever their age
            for handle in sorted(self._idle, key=lambda h: h.idle_since)[: max(len(self._idle) - target, 0)]:
                if now - handle.idle_since >= self.idle_timeout_s and handle.ready.is_set():
                    self._idle.remove(handle)
                    handle.stop_reason = (f"idle for {self.idle_timeout_s:g} s beyond the {target} kept "
                                          "started ahead")
                    handle.send(m.Stop())

    def _spawn(self) -> WorkerHandle:
        assert self._loop is not None
        parent, child = self._ctx.Pipe(duplex=True)
        process = self._ctx.Process(target=worker_main, args=(child, self.db_url), daemon=True,
                                    name="merge-study-worker")
        process.start()
        child.close()
        handle = WorkerHandle(process, parent)
        self.spawned += 1
        self._all.add(handle)
        self._loop.add_reader(parent.fileno(), self._readable, handle)
        return handle

    def _readable(self, handle: WorkerHandle) -> None:
        try:
            while handle.conn.poll():
                msg = handle.conn.recv()
                if isinstance(msg, m.Ready):
                    handle.ready.set()
                    self._top_up()  # the next start of a staged ramp
                elif handle.on_message is not None:
                    handle.on_message(msg)
        except (EOFError, OSError):
            self._lost(handle)
    def _lost(self, handle: WorkerHandle) -> None:
        if self._loop is not None:
            try:
                self._loop.remove_reader(handle.conn.fileno())
            except (ValueError, OSError):
                pass
        handle.dead = True
        self._all.discard(handle)
        if handle in self._idle:
            self._idle.remove(handle)
        if not self._closing and handle.stop_reason is not None:
            log.info("worker %s stopped: %s", handle.pid, handle.stop_reason)
        elif not self._closing:
            if self._loop is not None:  # its exit status once it is reaped, off the event loop
                self._loop.run_in_executor(None, _log_unexpected_exit, handle.process)
            else:
                _log_unexpected_exit(handle.process)
            if handle.on_message is not None:
                handle.on_message(m.Failed(None, "the session worker exited"))

    async def close(self) -> None:
        self._closing = True
        if self._trimmer is not None:
            self._trimmer.cancel()
        for handle in list(self._all):
            handle.send(m.Stop())
        for handle in list(self._all):
            await asyncio.to_thread(handle.process.join, 5)
            if handle.process.is_alive():
                handle.process.terminate()
            self._lost(handle)

    # --- sizing -------------------------------------------------------------------------------
    @property
    def starting(self) -> int:
        """Workers started but not yet ready."""
        return sum(1 for h in self._all if not h.ready.is_set() and not h.dead)

    def arrival_rate(self) -> float:
        """Trials started per second over the last `window_s`."""
        now = time.monotonic()
        while self._arrivals and now - self._arrivals[0] > self.window_s:
            self._arrivals.popleft()
        return len(self._arrivals) / self.window_s

    def target_idle(self) -> int:
        """How many idle workers to keep started ahead now: the floor (`size` less the busy workers, at
        least `min(size, MIN_SPARE)`), or what the recent arrivals need over the next `lead_s`,
        whichever is more (within `max_workers`)."""
        busy = len(self._all) - len(self._idle)
        floor = max(self.size - busy, min(self.size, MIN_SPARE))
        target = max(floor, math.ceil(self.arrival_rate() * self.lead_s))
        if self.max_workers:
            target = min(target, max(self.max_workers - busy, 0))
        return target

    def _top_up(self) -> None:
        """Start idle workers toward the target, at most `max_starting` starting at once."""
        if self._closing or self._loop is None:
            return
        want = self.target_idle() - len(self._idle)
        room = self.max_starting - self.starting
        if self.max_workers:
            room = min(room, self.max_workers - len(self._all))
        for _ in range(max(min(want, room), 0)):
            self._idle.insert(0, self._spawn())  # behind the warm ones: acquire takes those first

    # --- use --------------------------------------------------------------------------------
    @property
    def idle(self) -> int:
        return len(self._idle)

    @property
    def running(self) -> int:
        return len(self._all)

    async def acquire(self, timeout_s: float = 60.0) -> WorkerHandle:
        """A ready worker for one trial; the pool is topped up behind it. Takes the most recently
        released ready worker (warm), else the one starting longest, else starts one at once."""
        self._arrivals.append(time.monotonic())
        for h in [h for h in self._idle if not h.alive]:
            self._idle.remove(h)
        ready = [h for h in self._idle if h.ready.is_set()]
        handle = ready[-1] if ready else self._idle[-1] if self._idle else None  # [-1]: warmest / oldest start
        if handle is not None:
            self._idle.remove(handle)
        else:
            if self.max_workers and len(self._all) >= self.max_workers:
                raise PoolFull(f"all {self.max_workers} session workers of this node are busy")
            handle = self._spawn()
        self._top_up()
        await asyncio.wait_for(handle.ready.wait(), timeout_s)
        return handle

    def release(self, handle: WorkerHandle) -> None:
        """Give a worker back after its trial; broken workers are stopped, surplus ones trimmed later."""
        handle.on_message = None
        handle.trials_run += 1
        if handle.alive and not self._closing:
            handle.idle_since = time.monotonic()
            self._idle.append(handle)
        else:
            handle.stop_reason = handle.stop_reason or "released while the pool closes or after it broke"
            handle.send(m.Stop())


class PoolFull(RuntimeError):
    """Every worker the node may run is busy."""


def _start_fork_server() -> None:
    """Start the context's fork server now (it starts on the first worker otherwise, on the event loop)."""
    from multiprocessing import forkserver

    forkserver.ensure_running()
