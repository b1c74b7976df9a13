"""Messages between server nodes over PostgreSQL LISTEN/NOTIFY: a spectator on one node watches a
drive running on another (docs/architecture.md, "Several nodes").

Each node LISTENs on one channel of its own (`channel_of(node_id)`). A node that has a spectator for a
drive of another node sends that node ``{"kind": "watch", "pid": PUBLIC_ID, "from": NODE}`` (again
every heartbeat while the spectator stays); the running node answers on the watcher's channel with
``{"kind": "msg", "pid": ..., "msg": {...}}`` for every message the participant's page gets (first
``hello``, the current frame and ``paused``), ``{"kind": "end", "pid": ...}`` at the trial's end, or
``{"kind": "not_live", "pid": ...}``. The database is the one server the nodes share already, so
nothing new runs; a notification is delivered once to every listener, in commit order.

One psycopg 3 async connection listens, another sends (autocommit: each NOTIFY is delivered at once).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
from collections.abc import Awaitable, Callable

import psycopg
from psycopg import sql
from sqlalchemy.engine import make_url

log = logging.getLogger("merge_study.bus")

MAX_PAYLOAD_BYTES = 7900  # PostgreSQL refuses payloads of 8000 bytes or more


def channel_of(node_id: str) -> str:
    """A node's channel: a short identifier whatever the node id's length and characters."""
    return "ms_node_" + hashlib.sha256(node_id.encode()).hexdigest()[:24]


def libpq_url(db_url: str) -> str:
    """The SQLAlchemy URL as a URL psycopg connects with (no ``+psycopg`` driver part)."""
    return make_url(db_url).set(drivername="postgresql").render_as_string(hide_password=False)


class NodeBus:
    """This node's end of the bus: `send` to another node, `on_message` for what arrives."""

    def __init__(self, db_url: str, node_id: str, on_message: Callable[[dict], Awaitable[None]]):
        self.url, self.node_id, self.on_message = libpq_url(db_url), node_id, on_message
        self.channel = channel_of(node_id)
        self._listen: psycopg.AsyncConnection | None = None
        self._send: psycopg.AsyncConnection | None = None
        self._send_lock = asyncio.Lock()
        self._task: asyncio.Task | None = None

    async def start(self) -> None:
        self._listen = await psycopg.AsyncConnection.connect(self.url, autocommit=True)
        await self._listen.execute(sql.SQL("LISTEN {}").format(sql.Identifier(self.channel)))
        self._send = await psycopg.AsyncConnection.connect(self.url, autocommit=True)
        self._task = asyncio.create_task(self._run(), name="node-bus")

    async def _run(self) -> None:
        while True:
            try:
                async for note in self._listen.notifies():
                    try:
                        message = json.loads(note.payload)
                    except ValueError:
                        continue
                    try:
                        await self.on_message(message)
                    except Exception:
                        log.exception("a bus message could not be handled")
            except asyncio.CancelledError:
                raise
            except Exception:  # the connection broke: listen again on a new one
                log.warning("the bus connection was lost; reconnecting")
                await asyncio.sleep(1.0)
                with contextlib.suppress(Exception):
                    await self._listen.close()
                try:
                    self._listen = await psycopg.AsyncConnection.connect(self.url, autocommit=True)
                    await self._listen.execute(sql.SQL("LISTEN {}").format(sql.Identifier(self.channel)))
                except Exception:
                    log.warning("the bus could not reconnect yet")

    async def send(self, node_id: str, message: dict) -> bool:
        """Notify ``node_id``; False if the message was too large or the database refused it."""
        payload = json.dumps(message, separators=(",", ":"))
        if len(payload.encode()) > MAX_PAYLOAD_BYTES:
            log.warning("a bus message of %d bytes was not sent", len(payload.encode()))
            return False
        async with self._send_lock:
            try:
                await self._send.execute("SELECT pg_notify(%s, %s)", (channel_of(node_id), payload))
                return True
            except Exception:
                log.warning("a bus message could not be sent; reconnecting")
                with contextlib.suppress(Exception):
                    await self._send.close()
                with contextlib.suppress(Exception):
                    self._send = await psycopg.AsyncConnection.connect(self.url, autocommit=True)
                return False

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        for conn in (self._listen, self._send):
            if conn is not None:
                with contextlib.suppress(Exception):
                    await conn.close()
