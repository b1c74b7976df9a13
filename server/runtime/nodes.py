"""Several server nodes on one PostgreSQL (docs/deploy.md): heartbeats, the sweep, the live registry.

Every `merge-study serve` node has an id (``MERGE_STUDY_NODE_ID``, else generated per process) and,
on PostgreSQL, a row of ``nodes`` whose ``heartbeat_at`` it stamps every ``heartbeat_s``. A node
whose stamp is older than ``node_expiry_s`` is dead: on every beat each node stores the open trials
of dead nodes as aborted (their participants move on and continue, through the proxy, on a live node
from their next trial) and deletes their rows of ``live_sessions``, the registry of the drives running
now that ``/api/admin/live`` reads on every node. The beat also refreshes this node's own rows there
(state, tick, lateness), so another node's list is at most one beat old.

On SQLite (the one-node embedded default) none of this runs: there is one node, its start-up recovery
stores every open trial as aborted, and the live list is the process's own.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import statistics

from sqlalchemy import delete, func, select, update

from server.db import Database
from server.db.models import LiveSession, Node, heartbeat_fresh, utcnow
from server.runtime import flow

log = logging.getLogger("merge_study.nodes")


def register(db: Database, node_id: str) -> None:
    """This node's row, stamped now (a restart with the same id takes its row over)."""
    with db.session() as s:
        now = func.now()  # the database's clock, as every stamp and comparison of heartbeats
        row = s.get(Node, node_id)
        if row is None:
            s.add(Node(id=node_id, host=socket.gethostname()[:255], pid=os.getpid(), started_at=now, heartbeat_at=now))
        else:
            row.host, row.pid, row.started_at, row.heartbeat_at = socket.gethostname()[:255], os.getpid(), now, now
        # what this node's previous run left in the registry is not running any more
        s.execute(delete(LiveSession).where(LiveSession.node_id == node_id))


def unregister(db: Database, node_id: str) -> None:
    """A clean stop: the node's row and registry rows go (its trials were stopped by the pool)."""
    with db.session() as s:
        s.execute(delete(LiveSession).where(LiveSession.node_id == node_id))
        s.execute(delete(Node).where(Node.id == node_id))


def alive_node_ids(db: Database, expiry_s: float) -> set[str]:
    with db.session() as s:
        return set(s.scalars(select(Node.id).where(heartbeat_fresh(expiry_s))))


def live_row_values(lt) -> dict:
    """A `LiveTrial`'s row of ``live_sessions`` (server/runtime/sessions.py)."""
    frame = lt.last_frame or {}
    values = list(lt.lateness_ms)
    return dict(trial_id=lt.trial_id, public_id=lt.participant_public_id, state=lt.state,
                connected=lt.ws is not None, spectators=len(lt.spectators) + len(lt.remote_watchers),
                tick=frame.get("tick"), t_s=frame.get("t"),
                lateness_last_ms=values[-1] if values else None,
                lateness_mean_ms=statistics.fmean(values) if values else None,
                lateness_max_ms=max(values) if values else None, lateness_samples=len(values),
                updated_at=utcnow())


def beat(db: Database, node_id: str, expiry_s: float, live: list) -> int:
    """One heartbeat, one transaction: stamp this node, refresh its registry rows, and store the open
    trials of dead nodes as aborted. Returns how many trials were stored aborted."""
    with db.session() as s:
        now = func.now()
        if s.execute(update(Node).where(Node.id == node_id).values(heartbeat_at=now)).rowcount == 0:
            s.add(Node(id=node_id, host=socket.gethostname()[:255], pid=os.getpid(), started_at=now, heartbeat_at=now))
        for lt in live:
            s.execute(update(LiveSession).where(LiveSession.participant_id == lt.participant_id,
                                                LiveSession.node_id == node_id).values(**live_row_values(lt)))
        swept = flow.abandon_dead_nodes_trials(s, node_id=node_id, expiry_s=expiry_s)
        alive = select(Node.id).where(heartbeat_fresh(expiry_s)).scalar_subquery()
        s.execute(delete(LiveSession).where(LiveSession.node_id != node_id, LiveSession.node_id.not_in(alive)))
        s.execute(delete(Node).where(~heartbeat_fresh(max(expiry_s * 30, 300))))
    return swept


class Heartbeat:
    """The node's heartbeat task (PostgreSQL only): `beat` every ``period_s`` in a thread."""

    def __init__(self, db: Database, node_id: str, *, period_s: float, expiry_s: float, live_trials):
        self.db, self.node_id, self.period_s, self.expiry_s = db, node_id, period_s, expiry_s
        self.live_trials = live_trials  # () -> the LiveTrials running on this node
        self.task: asyncio.Task | None = None

    def start(self) -> None:
        self.task = asyncio.create_task(self._run(), name="node-heartbeat")

    async def _run(self) -> None:
        while True:
            await asyncio.sleep(self.period_s)
            try:
                swept = await asyncio.to_thread(beat, self.db, self.node_id, self.expiry_s,
                                                list(self.live_trials()))
                if swept:
                    log.warning("%d open trial(s) of stopped server node(s) stored as aborted", swept)
            except Exception:  # the database is away: try again next beat (its trials go on)
                log.exception("node heartbeat failed")

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            try:
                await self.task
            except (asyncio.CancelledError, Exception):
                pass
        try:
            await asyncio.to_thread(unregister, self.db, self.node_id)
        except Exception:
            log.exception("could not remove node %s from the database", self.node_id)
