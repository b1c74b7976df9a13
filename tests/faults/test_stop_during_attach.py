"""A withdrawal (or deletion) that arrives while the participant's socket is being attached (its trial
begun, a worker being acquired from the pool) stops that drive, instead of finding no live trial and
letting a withdrawn participant's drive run and be stored (server/runtime/sessions.py, `stop` takes the
participant's lock that `attach` holds)."""

from __future__ import annotations

import asyncio

from starlette.websockets import WebSocketState

from server.db import queries as q
from server.runtime import flow
from server.runtime import messages as m
from server.runtime.sessions import CLOSE_WITHDRAWN, SessionManager


class _Worker:
    def __init__(self):
        self.sent: list = []
        self.on_message = None

    def send(self, msg) -> None:
        self.sent.append(msg)


class _HeldPool:
    """A pool whose acquire waits until the test lets it go (a burst: every worker busy, one starting)."""

    def __init__(self, worker):
        self.worker = worker
        self.asked = asyncio.Event()
        self.go = asyncio.Event()

    async def acquire(self):
        self.asked.set()
        await self.go.wait()
        return self.worker


class _Socket:
    application_state = WebSocketState.CONNECTED
    client_state = WebSocketState.CONNECTED

    def __init__(self):
        self.sent: list[dict] = []

    async def send_json(self, msg: dict) -> None:
        self.sent.append(msg)

    async def close(self, code: int = 1000, reason: str = "") -> None:
        self.client_state = WebSocketState.DISCONNECTED


def test_a_stop_while_the_worker_is_being_acquired_reaches_the_drive(db, protocol):
    with db.session() as s:
        study = q.create_study(s, protocol, seed=5, status="open")
        p = q.create_participant(s, study)
        p.step, p.current_trial_index = flow.TRIAL, 0
        pid, token = p.id, p.token
    worker = _Worker()

    async def scenario():
        pool = _HeldPool(worker)
        manager = SessionManager(db, pool, world="kinematic")
        attach = asyncio.create_task(manager.attach(token, pid, _Socket()))
        await pool.asked.wait()  # the trial is begun and the socket waits for a worker
        stop = asyncio.create_task(manager.stop(pid, "withdrawn by the participant"))
        for _ in range(20):  # let the stop run as far as it can before the worker comes
            await asyncio.sleep(0)
        assert not stop.done()  # it waits for the attach instead of finding nothing live
        pool.go.set()
        lt = await attach
        while not any(isinstance(x, m.Abort) for x in worker.sent):
            await asyncio.sleep(0.01)
        assert [type(x) for x in worker.sent] == [m.RunTrial, m.Abort]  # the drive started is the one stopped
        assert worker.sent[0].trial_id == lt.trial_id
        assert lt.stop_close[0] == CLOSE_WITHDRAWN
        lt.ended.set()  # as the pump does once the worker has stored the abort
        assert await stop is True
        lt.pump_task.cancel()

    asyncio.run(scenario())


def test_a_stop_with_nothing_attaching_or_live_says_nothing_ran(db, protocol):
    manager = SessionManager(db, _HeldPool(_Worker()), world="kinematic")
    assert asyncio.run(manager.stop(12345, "withdrawn")) is False
