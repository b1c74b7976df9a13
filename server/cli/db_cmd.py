"""`merge-study migrate`, `merge-study export` and `merge-study archive`: the study database's commands.

All take ``--db URL`` (default: ``MERGE_STUDY_DB_URL``, else ``data/merge-study.sqlite`` under the
working directory). A bad URL, an unreachable database or a failed export prints one line
``error: ...`` and exits with status 2.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

from server.cli import app

DbOption = Annotated[str | None, typer.Option(
    "--db", help="database URL, e.g. sqlite:///data/merge-study.sqlite or postgresql+psycopg://user:pw@host/db "
    "(default: MERGE_STUDY_DB_URL, else data/merge-study.sqlite)", show_default=False)]


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _one_line(exc: BaseException) -> str:
    from sqlalchemy.exc import DBAPIError

    if isinstance(exc, DBAPIError) and exc.orig is not None:
        exc = exc.orig
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def _url(db: str | None) -> str:
    from pydantic import ValidationError

    from server.db.engine import DatabaseURLError, normalise_url
    from server.settings import Settings

    try:
        return normalise_url(db) if db is not None else Settings().db_url
    except ValidationError as exc:
        raise _fail(f"MERGE_STUDY_DB_URL: {settings_error(exc)}") from None
    except DatabaseURLError as exc:
        raise _fail(str(exc)) from None


def settings_error(exc: Exception) -> str:
    """One line for a settings error (pydantic's message spans several lines)."""
    from pydantic import ValidationError

    if isinstance(exc, ValidationError) and exc.errors():
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"])
        return f"{where}: {e['msg'].removeprefix('Value error, ')}" if where else e["msg"]
    return " ".join(str(exc).split())


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


@contextmanager
def existing_database(db: str | None, verb: str, expected: tuple[type[Exception], ...] = ()) -> Iterator:
    """The study database of ``--db`` for one command, which must exist already (a SQLite file is
    never created here); `expected` errors and the database's own become one-line errors
    (``cannot VERB URL: ...``), and the engine is disposed of whatever happens."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.db import Database
    from server.db.engine import sqlite_path

    url = _url(db)
    path = sqlite_path(url)
    if path is not None and not path.exists():
        raise _fail(f"no database file at {path.resolve()}")
    database = None
    try:
        database = Database(url)
        yield database
    except expected as exc:
        raise _fail(str(exc)) from None
    except (SQLAlchemyError, OSError) as exc:
        raise _fail(f"cannot {verb} {_shown(url)}: {_one_line(exc)}") from None
    finally:
        if database is not None:
            database.dispose()


@app.command()
def migrate(db: DbOption = None) -> None:
    """Upgrade the database to the newest schema (creates a SQLite file if there is none), and compute the
    criticality measures of ended trials stored before them from their ticks."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.db import Database, queries

    url = _url(db)
    database = None
    try:
        database = Database(url)
        before = database.current_revision()
        database.upgrade()
        after = database.current_revision()
        with database.session() as s:  # trials stored before the criticality measures: from their ticks
            filled = queries.backfill_criticality(s)
    except (SQLAlchemyError, OSError) as exc:
        raise _fail(f"cannot migrate {_shown(url)}: {_one_line(exc)}") from None
    finally:
        if database is not None:
            database.dispose()
    change = "already at" if before == after else f"upgraded from {before or 'empty'} to"
    typer.echo(f"{_shown(url)}: {change} revision {after} (head)")
    if filled:
        typer.echo(f"criticality measures computed from the stored ticks of {filled} trial(s) stored before them")


@app.command()
def export(
    out: Annotated[Path, typer.Option("--out", help="folder to write the tables and codebook.md into")],
    db: DbOption = None,
    study: Annotated[int | None, typer.Option("--study", help="export only this study id")] = None,
) -> None:
    """Export participants, trials, responses and ticks as tidy CSV (+ Parquet) with a codebook."""
    from server.db.export import ExportError
    from server.db.export import export as run_export

    with existing_database(db, "export", (ExportError,)) as database:
        files = run_export(database, out, study_id=study)
    typer.echo(f"wrote {len(files)} files to {out}: {', '.join(sorted(p.name for p in files.values()))}")


@app.command()
def archive(
    out: Annotated[Path, typer.Option("--out", help="the zip file to write, e.g. study1-archive.zip")],
    db: DbOption = None,
    study: Annotated[int | None, typer.Option("--study", help="archive only this study id")] = None,
    include_simulated: Annotated[bool, typer.Option(
        "--include-simulated", help="the report analyses simulated participants too")] = False,
) -> None:
    """The citable study archive: export tables, codebook, datapackage.json (Frictionless),
    dataset_description.json (Psych-DS), protocol files and hash, provenance, dependency versions, report."""
    from server.db.archive import write_archive
    from server.db.export import ExportError

    if out.exists() and out.is_dir():
        raise _fail(f"--out {out} is a folder; give the zip file to write")
    with existing_database(db, "archive", (ExportError,)) as database:
        result = write_archive(database, out, study_id=study, include_simulated=include_simulated or None)
    made = "with the report" if result.report else f"without a report ({result.report_reason})"
    typer.echo(f"wrote {out}: {len(result.files)} files in {result.folder}/, {made}")
