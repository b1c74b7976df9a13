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

`node_loads` says which nodes are overloaded (the study dashboard shows it): over the recent ticks of a
node's running drives (the last 50 of each), a share of missed ticks (started a whole tick or more
late) of `OVERLOAD_MISSED_SHARE` or more, a mean lateness of `OVERLOAD_LATENESS_MS` or more, or a drive
whose worker has `OVERLOAD_BACKLOG_TICKS` or more ticks not stored yet. This node's figures are its
own; another node's come from its rows of ``live_sessions`` (one heartbeat old at most).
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


# A node is overloaded when, over its drives' recent ticks: this share of them or more were missed ...
OVERLOAD_MISSED_SHARE = 0.05
# ... or they started this late on average [ms] (a quarter of the paper's 200 ms tick) ...
OVERLOAD_LATENESS_MS = 50.0
# ... or a drive's worker has this many ticks not stored yet (its writer stores every second: ~5 at most)
OVERLOAD_BACKLOG_TICKS = 15


def missed(values, dt_s: float) -> int:
    """Of these lateness samples [ms], the ticks that started a whole tick (`dt_s`) or more late."""
    return sum(1 for v in values if v >= dt_s * 1000.0)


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
                lateness_missed=missed(values, lt.protocol.dynamics.dt_s), store_backlog=int(lt.store_backlog),
                updated_at=utcnow())


def load(node_id: str, drives: list[dict], *, this_node: bool) -> dict:
    """One node's load from its drives' rows (`live_row_values`): the figures and whether (and why) it
    is overloaded."""
    n = sum(d["lateness_samples"] for d in drives)
    late = sum(d["lateness_missed"] for d in drives)
    mean = (sum(d["lateness_mean_ms"] * d["lateness_samples"] for d in drives if d["lateness_samples"]) / n
            if n else None)
    peak = max((d["lateness_max_ms"] for d in drives if d["lateness_max_ms"] is not None), default=None)
    backlog = max((d["store_backlog"] for d in drives), default=0)
    share = late / n if n else None
    reasons = []
    if share is not None and share >= OVERLOAD_MISSED_SHARE:
        reasons.append(f"{share:.0%} of the recent ticks missed (started a whole tick late or more)")
    if mean is not None and mean >= OVERLOAD_LATENESS_MS:
        reasons.append(f"ticks start {mean:.0f} ms late on average")
    if backlog >= OVERLOAD_BACKLOG_TICKS:
        reasons.append(f"{backlog} ticks of a drive wait to be stored")
    return dict(node_id=node_id, this_node=this_node, drives=len(drives), recent_ticks=n, missed_ticks=late,
                missed_share=share, lateness_mean_ms=mean, lateness_max_ms=peak, store_backlog_max=backlog,
                overloaded=bool(reasons), reasons=reasons)


def node_loads(db: Database, node_id: str | None, live: list, *, shared: bool, expiry_s: float) -> list[dict]:
    """This node's load (from its running drives), then, on a shared database, every other live node's
    that has drives (from ``live_sessions``)."""
    out = [load(node_id or "this node", [live_row_values(lt) for lt in live], this_node=True)]
    if not shared:
        return out
    cols = ("node_id", "lateness_samples", "lateness_missed", "lateness_mean_ms", "lateness_max_ms", "store_backlog")
    with db.session() as s:
        alive = select(Node.id).where(heartbeat_fresh(expiry_s)).scalar_subquery()
        rows = s.execute(select(*(getattr(LiveSession, c) for c in cols))
                         .where(LiveSession.node_id != node_id, LiveSession.node_id.in_(alive))).all()
    by_node: dict[str, list[dict]] = {}
    for r in rows:
        by_node.setdefault(r[0], []).append(dict(zip(cols, r, strict=True)))
    out.extend(load(n, drives, this_node=False) for n, drives in sorted(by_node.items()))
    return out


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
