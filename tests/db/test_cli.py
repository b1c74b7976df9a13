"""`merge-study migrate` and `merge-study export` as a user runs them.

The main paths run as real processes; the error cases run in-process (Typer's runner, same exit
code and output) except one, which shows a real process prints no traceback.
"""

from __future__ import annotations

import csv
import os
import sqlite3
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from server.cli import _register, app
from server.db import Database
from server.db import queries as q
from tests.db.scripted import run_scripted


def _run(*args: str, env: dict | None = None, cwd=None) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}
    full_env.update(env or {})
    return subprocess.run([sys.executable, "-m", "server", *args], capture_output=True, text=True, timeout=120,
                          env=full_env, cwd=cwd)


def _invoke(*args: str, env: dict | None = None):
    """The command in this process: (exit code, stdout, stderr) like a real run's."""
    _register()
    result = CliRunner().invoke(app, list(args), env={"MERGE_STUDY_DB_URL": None, **(env or {})})
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    return subprocess.CompletedProcess(args, result.exit_code, result.stdout, result.stderr)


def _one_line_error(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_migrate_then_export(db_url, protocol, tmp_path):
    proc = _run("migrate", "--db", db_url)
    assert proc.returncode == 0, proc.stderr
    assert "upgraded from empty to revision" in proc.stdout
    assert "already at revision" in _invoke("migrate", "--db", db_url).stdout
    db = Database(db_url)
    try:
        with db.session() as s:
            study = q.create_study(s, protocol, seed=3)
            p = q.create_participant(s, study)
            for spec in q.schedule_of(p)[:2]:
                trial = q.start_trial(s, p, spec, planner_mode="exact", world="kinematic")
                result, ticks = run_scripted(protocol, spec)
                q.add_ticks(s, trial.id, ticks)
                q.finish_trial(s, trial.id, result)
                q.record_response(s, trial, q1=2, q2=0, response_time_s=4.0)
            public_id = p.public_id
    finally:
        db.dispose()
    out = tmp_path / "export"
    proc = _run("export", "--db", db_url, "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "trials.csv" in proc.stdout and "codebook.md" in proc.stdout
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["participant_id"], r["trial_index"], r["q1"], r["q2"]) for r in rows] == \
        [(public_id, "0", "Yes", "No"), (public_id, "1", "Yes", "No")]
    _one_line_error(_invoke("export", "--db", db_url, "--out", str(out), "--study", "999"), "no study with id 999")


def test_migrate_reads_the_url_from_the_environment(tmp_path):
    target = tmp_path / "env.sqlite"
    proc = _invoke("migrate", env={"MERGE_STUDY_DB_URL": f"sqlite:///{target}"})
    assert proc.returncode == 0, proc.stderr
    assert Database(f"sqlite:///{target}").is_current()


def test_migrate_defaults_to_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    proc = _invoke("migrate")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "data" / "merge-study.sqlite").is_file()


@pytest.mark.parametrize(("args", "env", "fragments"), [
    (("migrate", "--db", "not a url"), {}, ("not a database URL",)),
    (("migrate", "--db", "mysql://u:p@127.0.0.1/x"), {}, ("unsupported database 'mysql'",)),
    (("migrate",), {"MERGE_STUDY_DB_URL": "nonsense"}, ("MERGE_STUDY_DB_URL",)),
    (("export", "--db", "sqlite:////nonexistent/dir/x.sqlite", "--out", "/tmp/x"), {}, ("no database file",)),
])
def test_bad_databases_give_one_line_and_exit_2(args, env, fragments):
    _one_line_error(_invoke(*args, env=env), *fragments)


def test_an_unreachable_server_gives_one_line_from_a_real_process():
    # nothing listens on port 1: refused at once; the password is not printed
    proc = _run("migrate", "--db", "postgresql+psycopg://u:secretpw@127.0.0.1:1/x")
    _one_line_error(proc, "cannot migrate", "***")
    assert "secretpw" not in proc.stderr


def test_export_of_a_database_never_migrated_says_what_to_do(tmp_path):
    path = tmp_path / "old.sqlite"
    sqlite3.connect(path).close()
    _one_line_error(_invoke("export", "--db", f"sqlite:///{path}", "--out", str(tmp_path / "out")),
                    f"run `merge-study migrate --db sqlite:///{path}` first")
    assert not (tmp_path / "out" / "trials.csv").exists()
