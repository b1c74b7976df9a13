"""`merge-study serve`: the study server (participant pages, driving socket, admin).

Before anything else (printing a link, migrating, starting the worker pool) the command checks what
would make it fail later: the settings, a SQLite database's folder (refused when missing, unless
`--create-db-dir` or the default `./data/`), and the listening address, which it binds at once and
hands to uvicorn, so a port in use is one line and exit 2 within a second, not an error after the
start-up."""

from __future__ import annotations

import errno
import socket
from pathlib import Path
from typing import Annotated

import typer

from server.cli import app


class StartError(Exception):
    """`serve` cannot start as asked (one line, the message)."""


def bind(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port), as uvicorn binds its own (SO_REUSEADDR: a port left in
    TIME_WAIT is taken, one another process listens on is not); StartError if it cannot be had."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise StartError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        why = exc.strerror or type(exc).__name__
        if exc.errno == errno.EADDRINUSE:
            why = "the port is in use (another server is running there?); stop it or pass another --port"
        elif exc.errno == errno.EACCES:
            why = "permission denied (ports below 1024 need privileges); pass another --port"
        elif exc.errno == errno.EADDRNOTAVAIL:
            why = "this machine has no such address; pass another --host"
        raise StartError(f"cannot listen on {host}:{port}: {why}") from None
    return sock


def check_db_dir(db_url: str, *, create: bool, default: bool) -> None:
    """A SQLite database's folder must exist: created when `create` (--create-db-dir) or when the URL
    is the default one (`./data/`, created on first start); else StartError naming it."""
    from server.db.engine import sqlite_path

    path = sqlite_path(db_url)
    if path is None:
        return
    folder = Path(path).parent
    if folder.is_dir():
        return
    if folder.exists():
        raise StartError(f"the database's folder {folder} is not a folder ({db_url})")
    if create or default:
        folder.mkdir(parents=True, exist_ok=True)
        return
    raise StartError(f"the database's folder {folder} does not exist ({db_url}); create it, or pass "
                     f"--create-db-dir")


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="address to listen on [env MERGE_STUDY_HOST]")] = None,
    port: Annotated[int | None, typer.Option(help="port to listen on [env MERGE_STUDY_PORT]")] = None,
    db: Annotated[str | None, typer.Option(help="database URL [env MERGE_STUDY_DB_URL]; "
                                                "default: SQLite under ./data/")] = None,
    pool_size: Annotated[int | None, typer.Option(help="idle session workers kept started ahead, at least "
                                                       "[env MERGE_STUDY_POOL_SIZE]")] = None,
    max_workers: Annotated[int | None, typer.Option(help="session worker processes at most, 0 = no cap "
                                                         "[env MERGE_STUDY_MAX_WORKERS]")] = None,
    world: Annotated[str, typer.Option(help="sumo (the study) or kinematic (fast, for development)")] = "sumo",
    log_level: Annotated[str, typer.Option(help="uvicorn log level")] = "info",
    forwarded_allow_ips: Annotated[str | None, typer.Option(
        help="comma-separated addresses of reverse proxies whose X-Forwarded-For/-Proto are believed; "
             "default none [env MERGE_STUDY_FORWARDED_ALLOW_IPS]")] = None,
    create_db_dir: Annotated[bool, typer.Option(
        "--create-db-dir", help="create a SQLite database's missing folder (default: refuse it; the default "
                                "./data/ is always created)")] = False,
) -> None:
    """Run the study server. On a fresh database it creates the paper's study and prints its link."""
    # the heavy imports (FastAPI, the app, uvicorn) only after the port is bound: a refusal comes at once
    from server.db import DatabaseURLError
    from server.db.engine import normalise_url
    from server.settings import MissingSecretKey, Settings, default_db_url

    overrides = {k: v for k, v in {"host": host, "port": port, "db_url": db, "pool_size": pool_size,
                                     "max_workers": max_workers, "forwarded_allow_ips": forwarded_allow_ips}.items()
                 if v is not None}
    try:
        settings = Settings(**overrides)
    except (ValueError, DatabaseURLError) as exc:
        from server.cli.db_cmd import settings_error

        typer.echo(f"error: {settings_error(exc)}", err=True)
        raise typer.Exit(2) from None
    if world not in ("sumo", "kinematic"):
        typer.echo("error: --world must be sumo or kinematic", err=True)
        raise typer.Exit(2)

    try:
        settings.require_shared_secret()
    except MissingSecretKey as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None

    try:
        sock = bind(settings.host, settings.port)  # before the start-up: it prints links, starts workers
        try:
            check_db_dir(settings.db_url, create=create_db_dir,
                         default=settings.db_url == normalise_url(default_db_url()))
        except StartError:
            sock.close()
            raise
    except StartError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None

    import uvicorn

    from server.api.app import create_app

    def announce(line: str) -> None:
        typer.echo(line, err=False)

    application = create_app(settings, world=world, announce=announce)
    # proxy headers only from the configured proxies (uvicorn's own default would trust loopback)
    proxies = settings.forwarded_allow_ips.strip()
    config = uvicorn.Config(application, host=settings.host, port=settings.port, log_level=log_level,
                            proxy_headers=bool(proxies), forwarded_allow_ips=proxies or None,
                            ws_max_size=64 * 1024, ws_ping_interval=5.0, ws_ping_timeout=10.0,
                            timeout_graceful_shutdown=5)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
