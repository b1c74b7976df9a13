"""`merge-study serve`: the study server (participant pages, driving socket, admin)."""

from __future__ import annotations

from typing import Annotated

import typer

from server.cli import app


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
) -> None:
    """Run the study server. On a fresh database it creates the paper's study and prints its link."""
    import uvicorn

    from server.api.app import create_app
    from server.db import DatabaseURLError
    from server.settings import MissingSecretKey, Settings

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

    def announce(line: str) -> None:
        typer.echo(line, err=False)

    application = create_app(settings, world=world, announce=announce)
    # proxy headers only from the configured proxies (uvicorn's own default would trust loopback)
    proxies = settings.forwarded_allow_ips.strip()
    uvicorn.run(application, host=settings.host, port=settings.port, log_level=log_level,
                proxy_headers=bool(proxies), forwarded_allow_ips=proxies or None,
                ws_max_size=64 * 1024, ws_ping_interval=5.0, ws_ping_timeout=10.0, timeout_graceful_shutdown=5)
