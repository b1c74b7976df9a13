"""Keys that reach the server after a trial has ended are dropped: the trial's worker is back in the
pool then and may already drive another participant's trial (server/runtime/sessions.py, `keys`)."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from server.runtime import messages as m
from server.runtime.sessions import SessionManager


class _Worker:
    """Records what is sent to it, as a WorkerHandle's pipe would carry it."""

    def __init__(self):
        self.sent: list = []

    def send(self, msg) -> None:
        self.sent.append(msg)


def test_keys_reach_the_worker_only_while_the_trial_is_live():
    manager = SessionManager.__new__(SessionManager)
    worker = _Worker()
    lt = SimpleNamespace(worker=worker, state="running")
    keys = m.Keys(up=True, down=False, left=False, right=False)
    asyncio.run(manager.keys(lt, keys))
    assert worker.sent == [keys]
    for state in ("countdown", "paused"):
        lt.state = state
        asyncio.run(manager.keys(lt, keys))
    assert len(worker.sent) == 3
    lt.state = "ended"  # _finish has released the worker to the pool
    asyncio.run(manager.keys(lt, keys))
    assert len(worker.sent) == 3
