"""The pool's log says plainly why a worker process ended: stopped as idle surplus (info), or exited
unexpectedly (a warning, with how)."""

from __future__ import annotations

import asyncio
import logging
import time

from server.runtime.pool import WorkerPool


def test_a_trimmed_worker_is_reported_as_stopped_and_a_killed_one_as_a_failure(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="merge_study.pool")

    async def scenario():
        pool = WorkerPool(f"sqlite:///{tmp_path / 'pool.sqlite'}", size=1, idle_timeout_s=0.4)
        await pool.start()
        try:
            first = await pool.acquire()  # the pool starts a second one to keep 1 ahead
            pool.release(first)  # now 2 idle: one of them is surplus
            deadline = time.monotonic() + 30
            while pool.running > 1 and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            assert pool.running == 1
            (left,) = pool._all
            await asyncio.wait_for(left.ready.wait(), 30)
            left.process.kill()
            while time.monotonic() < deadline and not any(r.levelno == logging.WARNING for r in caplog.records):
                await asyncio.sleep(0.1)  # logged once the process is reaped
            assert pool.running == 0
            return left.pid
        finally:
            await pool.close()

    killed = asyncio.run(scenario())
    records = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "merge_study.pool"]
    stopped = [msg for level, msg in records if "stopped" in msg]
    assert len(stopped) == 1 and stopped[0].endswith("stopped: idle for 0.4 s beyond the 1 kept started ahead")
    assert all(level == logging.INFO for level, msg in records if "stopped" in msg)
    failures = [msg for level, msg in records if level == logging.WARNING]
    assert failures == [f"worker {killed} exited unexpectedly (killed by signal 9)"]
    assert "code None" not in " ".join(msg for _, msg in records)
