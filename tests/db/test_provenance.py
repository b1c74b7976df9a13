"""Provenance: the package version (and the git commit in a checkout) recorded with every study, in the
export and in the report's stats.json; outside a checkout there is no commit and no error."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

from sqlalchemy import text

from analysis.exclusions import apply_exclusions
from analysis.load import load_export
from analysis.report import write_report
from server import provenance
from server.db import Database
from server.db import queries as q
from server.db.export import export
from study_protocol.loader import protocol_hash
from tests.db.test_round_trip import codebook_columns, read_table, write_participant

REPO = Path(__file__).resolve().parents[2]
VERSION = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]


def _git_head() -> str | None:
    """HEAD of this repository by git itself, or None when the tests do not run from a git checkout."""
    if not (REPO / ".git").exists():
        return None
    return subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                          check=True).stdout.strip()


def _checkout_commit() -> str | None:
    """The commit this test process records (read once per process: a commit made while the tests run
    does not change it)."""
    commit = provenance.git_commit()
    assert (commit is None) == (_git_head() is None)
    return commit


def test_the_running_code_is_named_by_version_and_commit():
    provenance.git_commit.cache_clear()  # read HEAD now, not when an earlier test first asked
    assert provenance.package_version() == VERSION
    assert provenance.git_commit() == _git_head()
    assert provenance.provenance() == {"package": "merge-study", "version": VERSION, "commit": _git_head()}


def _provenance_of_copy(root: Path, env: dict | None = None) -> dict:
    """server/provenance.py copied under `root` (as an installed package would lie), run there."""
    (root / "server").mkdir(parents=True)
    shutil.copy(REPO / "server" / "provenance.py", root / "server" / "provenance.py")
    script = ("import importlib.util, json, sys\n"
              f"spec = importlib.util.spec_from_file_location('prov', {str(root / 'server' / 'provenance.py')!r})\n"
              "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
              "print(json.dumps(mod.provenance()))\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=root,
                          env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    return json.loads(proc.stdout)


def test_outside_a_checkout_there_is_a_version_and_no_commit(tmp_path):
    # the installed distribution's version (pip install -e . / a wheel), no pyproject beside it
    assert _provenance_of_copy(tmp_path / "site") == {"package": "merge-study", "version": VERSION, "commit": None}


def test_an_unrelated_repository_around_the_package_is_not_its_commit(tmp_path):
    outer = tmp_path / "other-project"
    outer.mkdir()
    git = ["git", "-C", str(outer), "-c", "user.name=t", "-c", "user.email=t@example.org"]
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "commit", "-q", "--allow-empty", "-m", "x"], check=True)
    # a virtualenv inside someone else's repository: git would find that repository from there
    got = _provenance_of_copy(outer / ".venv" / "lib" / "site-packages")
    assert got["commit"] is None and got["version"] == VERSION


def test_without_git_on_the_path_a_checkout_gives_no_commit_and_no_error(tmp_path):
    root = tmp_path / "checkout"
    root.mkdir()
    subprocess.run(["git", "-C", str(root), "init", "-q"], check=True)  # a .git, but no git to read it
    env = {**os.environ, "PATH": str(tmp_path / "empty-bin")}
    assert _provenance_of_copy(root, env=env)["commit"] is None


def test_a_new_study_records_the_code_that_created_it(db, protocol):
    with db.session() as s:
        sid = q.create_study(s, protocol, seed=11).id
    with db.session() as s:
        study = q.study_by_id(s, sid)
        assert (study.software_version, study.software_commit) == (VERSION, _checkout_commit())


def test_studies_made_before_the_migration_keep_no_provenance(db_url, protocol):
    db = Database(db_url)
    try:
        db.upgrade("0002")
        with db.engine.begin() as conn:
            conn.execute(text("INSERT INTO studies (name, protocol_json, protocol_hash, seed, status, "
                              "study_link_token, created_at) VALUES ('old', '{}', 'h', 1, 'open', 'tok', "
                              "CURRENT_TIMESTAMP)"))
        db.upgrade()
        with db.engine.connect() as conn:
            row = conn.execute(text("SELECT name, software_version, software_commit FROM studies")).one()
        assert tuple(row) == ("old", None, None)
        with db.session() as s:
            q.create_study(s, protocol, seed=2)
        db.downgrade("0002")  # the columns go, the studies stay
        with db.engine.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM studies")).scalar() == 2
            columns = conn.execute(text("SELECT * FROM studies")).keys()
        assert "software_version" not in columns and "software_commit" not in columns
    finally:
        db.dispose()


def test_the_export_carries_each_studys_provenance(db, protocol, tmp_path):
    with db.session() as s:
        new = q.create_study(s, protocol, seed=1, name="new").id
        old = q.create_study(s, protocol, seed=2, name="old").id
    with db.engine.begin() as conn:  # as a study created before provenance was recorded
        conn.execute(text("UPDATE studies SET software_version = NULL, software_commit = NULL WHERE id = :i"),
                     {"i": old})
    files = export(db, tmp_path)
    book = codebook_columns(files["codebook"])
    assert [c[:2] for c in book["studies"] if c[0].startswith("software_")] == [
        ("software_version", "text"), ("software_commit", "text")]
    rows = {r["study_id"]: r for r in read_table(tmp_path, "studies", book)}
    assert (rows[new]["software_version"], rows[new]["software_commit"]) == (VERSION, _checkout_commit())
    assert (rows[old]["software_version"], rows[old]["software_commit"]) == (None, None)
    codebook = files["codebook"].read_text(encoding="utf-8")
    made_by = f"merge-study {VERSION}" + (f", git commit `{_checkout_commit()}`" if _checkout_commit() else "")
    assert f"exported by `merge-study export` ({made_by}" in codebook
    assert f"### Study {new}: new\n\nProtocol `protocol_study{new}.json`, SHA-256 `{protocol_hash(protocol)}`. " \
           f"Created by {made_by}" in codebook
    assert "Created by unrecorded code" in codebook.split(f"### Study {old}: old")[1].split("###")[0]


def test_stats_json_names_the_code_of_the_report_and_of_the_study(db, protocol, tmp_path):
    written = write_participant(db, protocol)
    export(db, tmp_path / "export")
    data = load_export(tmp_path / "export", study_id=str(written["study_id"]))
    paths = write_report(apply_exclusions(data, protocol), protocol, tmp_path / "report")
    meta = json.loads(paths["stats"].read_text(encoding="utf-8"))["meta"]
    assert meta["n_trials_analysed"] == 18
    assert meta["provenance"] == {
        "report": {"package": "merge-study", "version": VERSION, "commit": _checkout_commit()},
        "studies": [{"study_id": str(written["study_id"]), "software_version": VERSION,
                     "software_commit": _checkout_commit()}],
    }
