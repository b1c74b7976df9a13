"""`merge-study admin ...`: experimenter accounts for the admin pages (/admin).

The password is read from a prompt (typed twice, not echoed), or from ``MERGE_STUDY_ADMIN_PASSWORD``
when that is set (for scripts); never from the command line, where other users and the shell's
history would see it. Errors print one line ``error: ...`` and exit with status 2.

These commands only read or change accounts: they refuse a database that does not exist yet (no
SQLite file, or no study schema), so that a command run in the wrong folder or with a mistyped URL
does not quietly create a new, empty database. `merge-study serve` or `merge-study migrate` creates
one.
"""

from __future__ import annotations

import os
from typing import Annotated

import typer

from server.cli import app
from server.cli.db_cmd import DbOption, _fail, _one_line, _shown, _url

PASSWORD_ENV = "MERGE_STUDY_ADMIN_PASSWORD"

admin_app = typer.Typer(name="admin", help="Experimenter accounts for the admin pages (/admin).",
                        no_args_is_help=True)
app.add_typer(admin_app, name="admin")

Username = Annotated[str, typer.Argument(help="the login name (1-100 characters, no spaces)", show_default=False)]


def _password(username: str) -> str:
    from server.auth import check_password_strength

    password = os.environ.get(PASSWORD_ENV)
    if password is None:
        password = typer.prompt(f"Password for {username}", hide_input=True, confirmation_prompt=True)
    problem = check_password_strength(password, username)
    if problem:
        raise _fail(problem)
    return password


def _check_username(username: str) -> None:
    if not 1 <= len(username) <= 100 or any(c.isspace() for c in username):
        raise _fail("the username must be 1-100 characters without spaces")


def _sqlite_migrated(path) -> bool:
    """Whether the SQLite file holds a migrated database (read-only: the file is left as it is)."""
    import sqlite3

    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            return conn.execute("SELECT count(*) FROM alembic_version").fetchone()[0] > 0
        finally:
            conn.close()
    except sqlite3.Error:
        return False


def _database(db: str | None):
    """The existing study database of `--db` (or the settings), upgraded to the current schema."""
    from sqlalchemy.exc import SQLAlchemyError

    from server.db import Database
    from server.db.engine import command_url, sqlite_path

    url = _url(db)
    where = "--db" if db is not None else ("MERGE_STUDY_DB_URL" if os.environ.get("MERGE_STUDY_DB_URL")
                                           else "the default")
    create = (f"start the server with `merge-study serve --db {command_url(url)}` or run "
              f"`merge-study migrate --db {command_url(url)}` to create it")
    path = sqlite_path(url)
    if path is not None and not path.is_file():
        raise _fail(f"no database at {path.resolve()} ({where}); {create}")
    if path is not None and not _sqlite_migrated(path):  # looked at read-only: an engine would write
        raise _fail(f"{path.resolve()} ({where}) holds no study database yet; {create}")
    database = None
    try:
        database = Database(url)
        if database.current_revision() is None:
            raise _fail(f"{_shown(url)} ({where}) holds no study database yet; {create}")
        database.upgrade()
    except (SQLAlchemyError, OSError) as exc:
        raise _fail(f"cannot open {_shown(url)}: {_one_line(exc)}") from None
    except typer.Exit:
        database.dispose()
        raise
    return database, url


@admin_app.command("create")
def create(username: Username, db: DbOption = None) -> None:
    """Create an admin account (the password from a prompt or MERGE_STUDY_ADMIN_PASSWORD)."""
    from server.auth import hash_password
    from server.db import queries
    from server.db.engine import command_url

    _check_username(username)
    database, url = _database(db)
    try:
        with database.session() as s:
            if queries.admin_by_username(s, username) is not None:
                raise _fail(f"an admin {username!r} exists already in {_shown(url)} (change its password with "
                            f"`merge-study admin set-password {username} --db {command_url(url)}`)")
        password_hash = hash_password(_password(username))
        with database.session() as s:
            queries.create_admin(s, username, password_hash)
    finally:
        database.dispose()
    typer.echo(f"Admin {username!r} created in {_shown(url)}. Log in at /admin.")


@admin_app.command("set-password")
def set_password(username: Username, db: DbOption = None) -> None:
    """Change an admin's password; the admin's sessions in every browser end."""
    from server.auth import hash_password
    from server.db import queries

    database, url = _database(db)
    try:
        with database.session() as s:
            if queries.admin_by_username(s, username) is None:
                raise _fail(f"no admin {username!r} in {_shown(url)}")
        password_hash = hash_password(_password(username))
        with database.session() as s:
            queries.admin_by_username(s, username).password_hash = password_hash
    finally:
        database.dispose()
    typer.echo(f"Password of {username!r} changed; its sessions have ended.")


@admin_app.command("list")
def list_admins(db: DbOption = None) -> None:
    """The admin accounts, oldest first."""
    from sqlalchemy import select

    from server.db.engine import command_url
    from server.db.models import Admin

    database, url = _database(db)
    try:
        with database.session() as s:
            admins = s.execute(select(Admin.username, Admin.created_at).order_by(Admin.id)).all()
    finally:
        database.dispose()
    if not admins:
        typer.echo(f"No admin account in {_shown(url)}: create one with "
                   f"`merge-study admin create NAME --db {command_url(url)}`.")
    for name, created in admins:
        typer.echo(f"{name}\tcreated {created.isoformat(timespec='seconds')}")
