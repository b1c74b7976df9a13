"""Typed settings of the server and the CLI, read from the environment (prefix ``MERGE_STUDY_``).

Fields:
- ``db_url``: SQLAlchemy URL of the study database (``MERGE_STUDY_DB_URL``). Default: a SQLite file
  ``data/merge-study.sqlite`` under the current working directory (absolute path; the folder is
  created when the database is first opened). ``postgresql://`` URLs use psycopg 3.
- ``host``, ``port``: where the HTTP server listens.
- ``secret_key``: signs cookies; empty means generated once and kept in ``data/secret.key``
  (read it with ``Settings.resolved_secret_key()``).
- ``pool_size``: session workers kept started ahead per node at rest; while participants drive, that
  many less the busy ones, at least 2 (the pool keeps more while participants arrive fast;
  server/runtime/pool.py).
- ``max_workers``: session worker processes per node at most (``0``, the default: no cap); an
  arrival beyond it is asked to try again (close 1013) and its page reconnects.
- ``worker_start``: ``forkserver`` (default: workers forked from one process that loaded their code
  once) or ``spawn`` (each worker a fresh interpreter).
- ``public_url``: the URL participants reach the server at ('' = derived from the request). The
  driving socket accepts browser pages from this origin (or from the request's own host) only.
- ``forwarded_allow_ips``: comma-separated addresses of reverse proxies whose ``X-Forwarded-For`` /
  ``X-Forwarded-Proto`` headers are believed (``MERGE_STUDY_FORWARDED_ALLOW_IPS``, ``serve
  --forwarded-allow-ips``); default '' = none: the address a request came from is the client's.
- ``node_id``: this server node's id on the database (``MERGE_STUDY_NODE_ID``); '' = generated once
  per process (host, pid and a random part). Several nodes may share one PostgreSQL (docs/deploy.md).
- ``heartbeat_s``, ``node_expiry_s``: how often a node stamps its row of ``nodes``, and how long
  without a stamp before the other nodes store its open trials as aborted (2 s and 10 s).
- ``monitor_token``: a monitor that sends it in ``X-Monitor-Token`` may read ``/api/ops/status``
  and ``/api/ops/timing`` and reset the timing without an experimenter's login
  (``MERGE_STUDY_MONITOR_TOKEN``; default '' = only logged-in experimenters).
- ``jobs_nice``: the niceness of the admin page's planning jobs (power curve, participants' fit:
  server/api/admin/planning.py), ``MERGE_STUDY_JOBS_NICE``; default 10, below the drives; 0 runs them
  at the server's own priority.
- ``api_docs``: who gets ``/docs``, ``/redoc`` and ``/openapi.json``: ``admin`` (default: logged-in
  experimenters), ``public`` (anyone: for development) or ``off``.

``Settings()`` reads the environment when it is called, never at import time. On PostgreSQL (the
database several nodes share) ``secret_key`` must be given: ``require_shared_secret()`` says so.
"""

from __future__ import annotations

import os
import secrets
import socket
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DATA_DIR_NAME = "data"
DB_FILE_NAME = "merge-study.sqlite"
SECRET_FILE_NAME = "secret.key"


_PROCESS_NODE_ID: str | None = None


class MissingSecretKey(RuntimeError):
    """The database is PostgreSQL and no MERGE_STUDY_SECRET_KEY is set."""


def data_dir() -> Path:
    """The working directory's ``data/`` folder (absolute; not created here)."""
    return Path.cwd().resolve() / DATA_DIR_NAME


def default_db_url() -> str:
    return "sqlite:///" + str(data_dir() / DB_FILE_NAME)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MERGE_STUDY_", extra="ignore")

    db_url: str = Field(default_factory=default_db_url, description="SQLAlchemy database URL")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    secret_key: str = ""
    pool_size: int = Field(2, ge=0, description="pre-started session workers per node")
    max_workers: int = Field(0, ge=0, description="session worker processes per node at most (0: no cap)")
    worker_start: Literal["forkserver", "spawn"] = Field(
        "forkserver", description="how session workers start: forked from a fork server, or spawned")
    public_url: str = ""
    jobs_nice: int = Field(10, ge=0, le=19, description="niceness of the admin page's planning jobs")
    forwarded_allow_ips: str = Field("", description="proxies whose X-Forwarded-* headers are believed")
    api_docs: Literal["admin", "public", "off"] = "admin"
    monitor_token: str = Field("", description="X-Monitor-Token for /api/ops/* ('' = experimenters only)")
    node_id: str = Field("", max_length=64, pattern=r"^[A-Za-z0-9_.:-]*$")
    heartbeat_s: float = Field(2.0, gt=0, le=60, description="period of the node's heartbeat [s]")
    node_expiry_s: float = Field(10.0, gt=0, le=600, description="a node without a heartbeat for this long "
                                                                  "is dead [s]")

    @field_validator("node_expiry_s")
    @classmethod
    def _expiry_after_heartbeats(cls, value: float, info) -> float:
        beat = info.data.get("heartbeat_s")
        if beat is not None and value < 2 * beat:
            raise ValueError(f"node_expiry_s must be at least two heartbeats ({2 * beat:g} s)")
        return value

    @field_validator("db_url")
    @classmethod
    def _db_url_parses(cls, value: str) -> str:
        from server.db.engine import normalise_url

        return normalise_url(value)

    def resolved_node_id(self) -> str:
        """``node_id``, or one generated for this process (the same on every call)."""
        global _PROCESS_NODE_ID
        if self.node_id:
            return self.node_id
        if _PROCESS_NODE_ID is None:
            host = "".join(c if c.isalnum() or c in "-." else "-" for c in socket.gethostname())[:32]
            _PROCESS_NODE_ID = f"{host}-{os.getpid()}-{secrets.token_hex(3)}"
        return _PROCESS_NODE_ID

    def require_shared_secret(self) -> None:
        """Several nodes on one PostgreSQL must sign cookies with one key: a per-node file would make
        every node refuse the others' admin sessions. Raises `MissingSecretKey` (one line) without it."""
        if not self.secret_key and self.db_url.startswith("postgresql"):
            raise MissingSecretKey("a PostgreSQL database is shared by server nodes, so set MERGE_STUDY_SECRET_KEY "
                                   "(the same long random value on every node)")

    def resolved_secret_key(self) -> str:
        """``secret_key``, or the one kept in ``data/secret.key`` (generated on first use, mode 0600)."""
        if self.secret_key:
            return self.secret_key
        path = data_dir() / SECRET_FILE_NAME
        if path.exists():
            return path.read_text(encoding="utf-8").strip()
        path.parent.mkdir(parents=True, exist_ok=True)
        key = secrets.token_urlsafe(32)
        # written aside, then linked into place: of two processes starting at once, one key wins
        # and neither ever reads a half-written file
        tmp = path.with_name(f".{SECRET_FILE_NAME}.{os.getpid()}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(key + "\n")
        try:
            os.link(tmp, path)
        except FileExistsError:
            key = path.read_text(encoding="utf-8").strip()
        finally:
            tmp.unlink()
        return key
