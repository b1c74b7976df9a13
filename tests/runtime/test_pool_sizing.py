"""The worker pool sizes itself to the load, with real worker processes.

- Arrivals faster than `size` raise the number of idle workers kept ahead; at most `max_starting`
  start at once unless a participant waits for one; once arrivals stop, the surplus is trimmed.
- `max_workers` caps the node; an arrival beyond it is refused (PoolFull), never queued forever.
- Workers come from the fork server by default (children of it, not of the server process), and
  `spawn` still works.
"""

from __future__ import annotations

import asyncio
import os
import time

import psutil
import pytest

from server.runtime.pool import MIN_SPARE, PoolFull, WorkerPool


def _url(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'pool.sqlite'}"


async def _until(cond, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.05)


def test_arrivals_raise_the_idle_target_the_starts_are_staged_and_the_surplus_is_trimmed(tmp_path):
    async def scenario():
        pool = WorkerPool(_url(tmp_path), size=1, idle_timeout_s=0.5, max_starting=2, lead_s=2.5, window_s=20.0)
        await pool.start()
        try:
            await _until(lambda: pool.idle == 1 and pool.starting == 0)
            assert pool.target_idle() == 1  # no arrivals yet: the floor
            starting_seen: list[int] = []
            taken = []
            for _ in range(4):  # four arrivals within a moment: 0.2 per second over the 20 s window
                taken.append(await pool.acquire())
                starting_seen.append(pool.starting)
            assert pool.arrival_rate() == pytest.approx(4 / 20.0)
            assert pool.target_idle() == 1  # 0.2 arrivals/s x 2.5 s lead: the floor still
            pool.lead_s = 25.0  # planning further ahead: 0.2/s x 25 s = 5 idle
            assert pool.target_idle() == 5
            for _ in range(2):
                pool.release(await pool.acquire())  # an arrival tops the pool up toward the new target
            # the pool grows toward the target, never more than 2 starting at once (the waited-for
            # worker of an arrival that found none ready is the only exception, and each arrival here
            # waits for one at most)
            peak = 0
            deadline = time.monotonic() + 30
            while pool.idle < 5 and time.monotonic() < deadline:
                peak = max(peak, pool.starting)
                await asyncio.sleep(0.01)
            assert pool.idle >= 5
            assert peak <= 2 and max(starting_seen) <= 3
            assert all(h.alive for h in taken)
            for h in taken:
                pool.release(h)
            # the arrivals stop: the window empties, the target falls back to the floor, and the idle
            # surplus is stopped once idle for idle_timeout_s
            pool.window_s = 0.5
            await _until(lambda: pool.target_idle() == 1, 10)
            await _until(lambda: pool.running == 1, 30)
            assert pool.idle == 1
        finally:
            await pool.close()

    asyncio.run(scenario())


def test_a_wave_that_drives_does_not_keep_a_second_wave_of_spares(tmp_path):
    """`size` workers are ready for a wave of arrivals; once they drive, the pool keeps
    max(size - busy, min(size, MIN_SPARE)) idle (plus what the arrival rate asks for), not `size`
    more; when the wave is over the floor is `size` again."""
    async def scenario():
        size = 5
        # a long window with a short lead: the five arrivals ask for ceil(5 / 600 s x 0.1 s) = 1
        pool = WorkerPool(_url(tmp_path), size=size, lead_s=0.1, window_s=600.0, idle_timeout_s=0.3)
        await pool.start()
        try:
            await _until(lambda: pool.idle == size and pool.starting == 0)
            assert pool.target_idle() == size  # at rest: a wave's worth
            taken = []
            floors = []
            for _ in range(size):
                taken.append(await pool.acquire())
                floors.append(pool.target_idle())
            assert floors == [max(size - (i + 1), MIN_SPARE) for i in range(size)], floors
            # the idle surplus goes once idle long enough; the pool settles at the floor, not at `size` more
            await _until(lambda: pool.idle == MIN_SPARE and pool.starting == 0, 30)
            assert pool.running == size + MIN_SPARE
            assert all(h.alive for h in taken)
            for h in taken:
                pool.release(h)
            assert pool.target_idle() == size  # the wave is over: ready for the next one
        finally:
            await pool.close()

    asyncio.run(scenario())


def test_max_workers_caps_the_node_and_refuses_the_next_arrival(tmp_path):
    async def scenario():
        pool = WorkerPool(_url(tmp_path), size=1, max_workers=2, window_s=60.0)
        await pool.start()
        try:
            a = await pool.acquire()
            b = await pool.acquire()
            assert pool.running == 2
            assert pool.target_idle() == 0  # the cap leaves no room for idle workers
            with pytest.raises(PoolFull, match="all 2 session workers"):
                await pool.acquire()
            pool.release(a)
            c = await pool.acquire()  # a released worker is taken again
            assert c is a
            assert pool.running == 2
            pool.release(b)
            pool.release(c)
        finally:
            await pool.close()

    asyncio.run(scenario())


@pytest.mark.parametrize("method", ["forkserver", "spawn"])
def test_workers_start_by_the_configured_method(tmp_path, method):
    async def scenario():
        pool = WorkerPool(_url(tmp_path), size=2, start_method=method)
        await pool.start()
        try:
            handles = [await pool.acquire(), await pool.acquire()]
            parents = {psutil.Process(h.pid).ppid() for h in handles}
            for h in handles:
                pool.release(h)
            return parents
        finally:
            await pool.close()

    parents = asyncio.run(scenario())
    if method == "forkserver":  # forked by one fork server, itself a child of this process
        assert len(parents) == 1
        (server,) = parents
        assert server != os.getpid()
        assert psutil.Process(server).ppid() == os.getpid()
    else:
        assert parents == {os.getpid()}


def test_an_unknown_start_method_is_refused(tmp_path):
    with pytest.raises(ValueError, match="forkserver, spawn"):
        WorkerPool(_url(tmp_path), start_method="fork")
