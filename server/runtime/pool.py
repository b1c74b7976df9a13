"""A pool of session worker processes, kept a few ahead so a trial starts without waiting.

Policy: at least `size` idle workers are kept started ahead. A worker whose trial ended goes back to
the idle list (most recently used first: its world and planner are warm), so a participant's next
trial normally reuses a worker instead of spawning one; idle workers beyond `size` are stopped once
they have been idle for `idle_timeout_s`.

Workers are spawned (not forked: the server process has threads, and libsumo must start fresh in
each process). The server process watches each worker's pipe with the event loop's reader, so
frames are relayed as soon as they arrive, without a thread per worker.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing as mp
import time
from collections.abc import Callable
from multiprocessing.connection import Connection

from server.runtime import messages as m
from server.runtime.worker import worker_main

log = logging.getLogger("merge_study.pool")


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
    def __init__(self, db_url: str, size: int = 2, idle_timeout_s: float = 60.0):
        self.db_url = db_url
        self.size = size
        self.idle_timeout_s = idle_timeout_s
        self.spawned = 0  # worker processes started over the pool's life
        self._ctx = mp.get_context("spawn")
        self._idle: list[WorkerHandle] = []
        self._all: set[WorkerHandle] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self._trimmer: asyncio.Task | None = None

    # --- lifecycle ------------------------------------------------------------------------------
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        for _ in range(self.size):
            self._idle.append(self._spawn())
        self._trimmer = asyncio.create_task(self._trim_idle(), name="pool-trim")

    async def _trim_idle(self) -> None:
        while not self._closing:
            await asyncio.sleep(min(self.idle_timeout_s / 2, 10.0))
            now = time.monotonic()
            # oldest idle first; keep `size` of them whatever their age
            for handle in sorted(self._idle, key=lambda h: h.idle_since)[: max(len(self._idle) - self.size, 0)]:
                if now - handle.idle_since >= self.idle_timeout_s:
                    self._idle.remove(handle)
                    handle.stop_reason = (f"idle for {self.idle_timeout_s:g} s beyond the {self.size} kept "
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

    # --- use --------------------------------------------------------------------------------
    @property
    def idle(self) -> int:
        return len(self._idle)

    @property
    def running(self) -> int:
        return len(self._all)

    async def acquire(self, timeout_s: float = 60.0) -> WorkerHandle:
        """A ready worker for one trial; the pool is topped up behind it."""
        handle = None
        while self._idle:
            candidate = self._idle.pop()  # most recently released: warm
            if candidate.alive:
                handle = candidate
                break
        if handle is None:
            handle = self._spawn()
        while len(self._idle) < self.size:
            self._idle.append(self._spawn())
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
