"""`merge-study admin ...` (in-process through typer's runner; one real process for the prompt) and the
first-run hint of `serve`."""

from __future__ import annotations

import os
import subprocess
import sys

from fastapi.testclient import TestClient
from typer.testing import CliRunner

from server.api.app import create_app
from server.auth import verify_password
from server.cli import _register
from server.cli import app as cli
from server.db import Database, queries
from server.settings import Settings


class _Result:
    def __init__(self, returncode: int, stdout: str, stderr: str):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def _run(*args: str, password: str | None = None, stdin: str | None = None) -> _Result:
    _register()
    env = {"MERGE_STUDY_ADMIN_PASSWORD": password}  # None unsets it
    r = CliRunner().invoke(cli, ["admin", *args], input=stdin, env=env)
    return _Result(r.exit_code, r.stdout, r.stderr)


def _process(*args: str, stdin: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_ADMIN_PASSWORD"}
    return subprocess.run([sys.executable, "-m", "server", "admin", *args], capture_output=True, text=True,
                          input=stdin, env=env, timeout=60)


def _study_db(path) -> str:
    """A new, migrated study database at `path` (as `merge-study serve` or `migrate` leaves it)."""
    url = f"sqlite:///{path}"
    db = Database(url)
    db.upgrade()
    db.dispose()
    return url


def _hash(url: str, username: str) -> str | None:
    db = Database(url)
    try:
        with db.session() as s:
            admin = queries.admin_by_username(s, username)
            return None if admin is None else admin.password_hash
    finally:
        db.dispose()


def test_create_from_the_environment_or_a_prompt_and_never_from_argv(tmp_path):
    url = _study_db(tmp_path / "study.sqlite")
    proc = _run("create", "alice", "--db", url, password="a long enough password")
    assert proc.returncode == 0, proc.stderr
    assert "Admin 'alice' created" in proc.stdout and "a long enough password" not in proc.stdout + proc.stderr
    stored = _hash(url, "alice")
    assert stored.startswith("$argon2id$") and verify_password(stored, "a long enough password")
    # the prompt asks twice (a real process: the password is read with getpass)
    proc = _process("create", "bob", "--db", url, stdin="typed at the prompt\ntyped at the prompt\n")
    assert proc.returncode == 0, proc.stderr
    assert verify_password(_hash(url, "bob"), "typed at the prompt")
    # there is no way to give the password on the command line
    proc = _run("create", "carol", "--db", url, "--password", "visible in ps")
    assert proc.returncode == 2 and _hash(url, "carol") is None
    proc = _run("create", "carol", "visible in ps", "--db", url, password="a long enough password")
    assert proc.returncode == 2 and _hash(url, "carol") is None
    listed = _run("list", "--db", url)
    assert [line.split("\t")[0] for line in listed.stdout.splitlines()] == ["alice", "bob"]


def test_refusals_are_one_line_and_change_nothing(tmp_path):
    url = _study_db(tmp_path / "study.sqlite")
    proc = _run("create", "alice", "--db", url, password="short")
    assert proc.returncode == 2 and proc.stderr.strip() == "error: the password must have at least 10 characters"
    assert _hash(url, "alice") is None
    assert _run("create", "alice", "--db", url, password="a long enough password").returncode == 0
    before = _hash(url, "alice")
    proc = _run("create", "alice", "--db", url, password="another long password")
    assert proc.returncode == 2 and "exists already" in proc.stderr and _hash(url, "alice") == before
    assert f"`merge-study admin set-password alice --db {url}`" in proc.stderr
    proc = _run("create", "al ice", "--db", url, password="a long enough password")
    assert proc.returncode == 2 and "without spaces" in proc.stderr
    proc = _run("set-password", "nobody", "--db", url, password="a long enough password")
    assert proc.returncode == 2 and "no admin 'nobody'" in proc.stderr
    proc = _run("set-password", "alice", "--db", url, password="a brand new password")
    assert proc.returncode == 0 and verify_password(_hash(url, "alice"), "a brand new password")


def test_serve_says_how_to_create_the_first_admin_in_its_own_database(tmp_path, capfd):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    lines: list[str] = []
    app = create_app(Settings(db_url=url, pool_size=0, secret_key="k" * 32), world="kinematic",
                     announce=lines.append)
    with TestClient(app):
        pass
    err = capfd.readouterr().err
    hint = f"No admin account yet: create one with `merge-study admin create NAME --db {url}`"
    assert hint in err
    assert len(lines) == 1 and "Participant link" in lines[0]  # the participant link stays alone on stdout
    # the hint, followed literally in another folder, creates the account in the server's database
    command = err.split("`")[1].replace("NAME", "alice").split()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "MERGE_STUDY_ADMIN_PASSWORD": "a long enough password"}
    env.pop("MERGE_STUDY_DB_URL", None)
    proc = subprocess.run([sys.executable, "-m", "server", *command[1:]], capture_output=True, text=True,
                          env=env, cwd=elsewhere, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert _hash(url, "alice") is not None and not (elsewhere / "data").exists()
    with TestClient(create_app(Settings(db_url=url, pool_size=0, secret_key="k" * 32), world="kinematic",
                               announce=lines.append)):
        pass
    assert "No admin account" not in capfd.readouterr().err


def test_a_relative_database_is_named_by_its_absolute_path_in_hints(tmp_path):
    _study_db(tmp_path / "rel.sqlite")
    _register()
    old = os.getcwd()
    os.chdir(tmp_path)
    try:
        r = CliRunner().invoke(cli, ["admin", "list", "--db", "sqlite:///rel.sqlite"], env={"MERGE_STUDY_DB_URL": None})
    finally:
        os.chdir(old)
    assert r.exit_code == 0
    assert f"create one with `merge-study admin create NAME --db sqlite:///{tmp_path / 'rel.sqlite'}`" in r.stdout


def _refused(proc, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_account_commands_refuse_a_database_that_does_not_exist(tmp_path):
    env = {**os.environ, "MERGE_STUDY_ADMIN_PASSWORD": "a long enough password"}
    env.pop("MERGE_STUDY_DB_URL", None)

    def run(*args, cwd=tmp_path, **extra):
        return subprocess.run([sys.executable, "-m", "server", "admin", *args], capture_output=True, text=True,
                              env={**env, **extra}, cwd=cwd, timeout=60)

    missing = tmp_path / "missing.sqlite"
    for args in (("list",), ("create", "alice"), ("set-password", "alice")):
        _refused(run(*args, "--db", f"sqlite:///{missing}"), f"no database at {missing} (--db)",
                 f"merge-study migrate --db sqlite:///{missing}")
    assert not missing.exists()
    # the default database, in a folder that has none: no data/ folder appears
    _refused(run("list"), f"no database at {tmp_path / 'data' / 'merge-study.sqlite'} (the default)")
    assert not (tmp_path / "data").exists()
    _refused(run("list", MERGE_STUDY_DB_URL=f"sqlite:///{missing}"), f"{missing} (MERGE_STUDY_DB_URL)")
    # a file that is not a study database yet (empty)
    empty = tmp_path / "empty.sqlite"
    empty.touch()
    _refused(run("list", "--db", f"sqlite:///{empty}"), "holds no study database yet")
    assert empty.stat().st_size == 0
    # a bad URL
    _refused(run("list", "--db", "mysql://x@y/z"), "unsupported database")
