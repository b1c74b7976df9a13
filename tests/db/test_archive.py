"""`merge-study archive`: a zip a reviewer opens without this tool. The Frictionless package validates
(its foreign keys are real: a broken reference fails), every exported column is described in the
codebook, datapackage.json and dataset_description.json alike, the protocol file hashes to the
study's hash, provenance names the seed, the code and every installed distribution, and the report
is in it when the data allows it (else a note says why)."""

from __future__ import annotations

import csv
import hashlib
import json
import zipfile
from importlib import metadata
from pathlib import Path

import frictionless
import pytest

from server import provenance
from server.db import Database
from server.db import queries as q
from server.db.archive import write_archive
from server.db.export import TABLES
from server.db.models import Participant
from tests.db.scripted import run_scripted


def run_cli(*args: str) -> tuple[int, str, str]:
    """The `merge-study` command, in this process."""
    from typer.testing import CliRunner

    from server.cli import _register, app

    _register()
    result = CliRunner().invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


def _participant(db: Database, study_id: int, protocol, label: str) -> None:
    """One person's whole study (scripted drivers), written as the runtime and the API write it."""
    with db.session() as s:
        p = q.create_participant(s, q.study_by_id(s, study_id), label=label)
        q.record_consent(s, p)
        q.record_demographics(s, p, gender="female", age=30, driving_licence=True)
        pid, schedule = p.id, q.schedule_of(p)
    for spec in schedule:
        with db.session() as s:
            p = s.get(Participant, pid)
            q.set_step(s, p, "trial", current_trial_index=spec.index)
            tid = q.start_trial(s, p, spec, planner_mode="exact", world="kinematic", safety="viable",
                                tiebreak_seed=spec.seed).id
        result, ticks = run_scripted(protocol, spec)
        with db.session() as s:
            q.add_ticks(s, tid, ticks)
            q.finish_trial(s, tid, result)
            q.record_response(s, q.trial_by_index(s, s.get(Participant, pid), spec.index),
                              q1=spec.index % 3, q2=(spec.index + 1) % 3, response_time_s=1.5)
    with db.session() as s:
        q.complete_participant(s, s.get(Participant, pid))


@pytest.fixture(scope="module")
def archived(tmp_path_factory, protocol):
    """A study of two people (and an empty second study), archived by the command: (folder, db url)."""
    tmp = tmp_path_factory.mktemp("archive")
    url = f"sqlite:///{tmp / 'study.sqlite'}"
    db = Database(url)
    db.upgrade()
    with db.session() as s:
        sid = q.create_study(s, protocol, seed=424242, name="Archived study").id
        q.create_study(s, protocol, seed=1, name="Empty study")
    for label in ("P01", "P02"):
        _participant(db, sid, protocol, label)
    db.dispose()
    code, out, err = run_cli("archive", "--db", url, "--study", str(sid), "--out", str(tmp / "a.zip"))
    assert code == 0, err
    assert out.startswith(f"wrote {tmp / 'a.zip'}: ") and "with the report" in out
    with zipfile.ZipFile(tmp / "a.zip") as z:
        names = z.namelist()
        assert all(n.startswith(f"merge-study-archive-study{sid}/") for n in names)
        z.extractall(tmp / "x")
    return tmp / "x" / f"merge-study-archive-study{sid}", url, sid


def _header(path: Path) -> list[str]:
    with path.open(encoding="utf-8", newline="") as f:
        return next(csv.reader(f))


def test_the_package_validates_and_describes_every_column(archived):
    root, _, sid = archived
    report = frictionless.validate(str(root / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])[:5]
    package = json.loads((root / "datapackage.json").read_text())
    tables = {r["name"]: r for r in package["resources"] if r.get("format") == "csv"}
    assert set(tables) == set(TABLES)
    codebook = (root / "data" / "codebook.md").read_text()
    measured = {v["name"]: v for v in json.loads((root / "dataset_description.json").read_text())["variableMeasured"]}
    columns = set()
    for name, resource in tables.items():
        header = _header(root / resource["path"])
        fields = resource["schema"]["fields"]
        assert header == [f["name"] for f in fields], name  # every column of the file, in its order
        for f in fields:
            assert f["description"] and f["type"] in ("integer", "number", "boolean", "string", "datetime")
            assert f"| `{f['name']}` |" in codebook.split(f"## `{name}.csv`")[1].split("\n## ")[0]
        columns |= set(header)
        # data, not headers only (client.csv: measured by browser pages only, and this study is simulated)
        assert sum(1 for _ in (root / resource["path"]).open()) > 1 or name in ("events", "client")
    assert set(measured) == columns and all(v["description"] for v in measured.values())
    schema = {n: r["schema"] for n, r in tables.items()}
    assert schema["ticks"]["primaryKey"] == ["trial_id", "tick"] and schema["trials"]["primaryKey"] == ["trial_id"]
    assert {"fields": ["participant_id"], "reference": {"resource": "participants", "fields": ["participant_id"]}} \
        in schema["trials"]["foreignKeys"]
    assert next(f for f in schema["ticks"]["fields"] if f["name"] == "human_v_mps")["unit"] == "m/s"


def test_a_broken_reference_fails_the_validation(archived, tmp_path):
    """The foreign keys are checked, not only declared: a trial of an unknown participant is refused."""
    import shutil

    root, *_ = archived
    copy = tmp_path / "copy"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("report", "ticks.csv"))
    package = json.loads((copy / "datapackage.json").read_text())
    package["resources"] = [r for r in package["resources"] if r["name"] != "ticks"]
    (copy / "datapackage.json").write_text(json.dumps(package))
    rows = list(csv.reader((copy / "data" / "trials.csv").open(encoding="utf-8", newline="")))
    col = rows[0].index("participant_id")
    rows[3][col] = "f" * 32
    with (copy / "data" / "trials.csv").open("w", encoding="utf-8", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows(rows)
    report = frictionless.validate(str(copy / "datapackage.json"))
    assert not report.valid
    assert "foreign-key" in {e[0] for e in report.flatten(["type"])}


def test_protocol_provenance_and_report_are_in_it(archived):
    root, url, sid = archived
    studies = list(csv.DictReader((root / "data" / "studies.csv").open(encoding="utf-8")))
    assert [s["study_id"] for s in studies] == [str(sid)]  # only the study asked for
    proto = (root / "protocol" / f"study{sid}" / "protocol.json").read_bytes()
    assert hashlib.sha256(proto).hexdigest() == studies[0]["protocol_hash"]
    assert (root / "protocol" / f"study{sid}" / "protocol.sha256").read_text().split()[0] == studies[0]["protocol_hash"]
    assert (root / "protocol" / f"study{sid}" / "consent.md").read_text().strip()
    prov = json.loads((root / "provenance.json").read_text())
    assert prov["studies"][0]["seed"] == 424242 and prov["studies"][0]["protocol_hash"] == studies[0]["protocol_hash"]
    assert prov["archived_by"]["version"] == provenance.package_version()
    assert prov["archived_by"]["commit"] == provenance.git_commit()
    for dist in ("sqlalchemy", "numpy", "fastapi", "libsumo"):
        assert prov["dependencies"][dist] == metadata.version(dist)
    pins = (root / "requirements.txt").read_text().splitlines()
    assert f"numpy=={metadata.version('numpy')}" in pins and len(pins) == len(prov["dependencies"])
    stats = json.loads((root / "report" / "stats.json").read_text())
    assert stats and (root / "report" / "report.html").read_text().lstrip().lower().startswith("<!doctype html")
    assert not (root / "data" / "ticks.parquet").exists()
    description = json.loads((root / "dataset_description.json").read_text())
    assert description["@type"] == "Dataset" and description["schemaVersion"].startswith("Psych-DS")


def test_a_study_without_data_is_archived_with_a_note_instead_of_the_report(archived, tmp_path):
    _, url, sid = archived
    result = write_archive(url, tmp_path / "empty.zip", study_id=sid + 1)
    assert not result.report and "no trial has ended" in result.report_reason
    assert "report/NOT_MADE.md" in result.files and "datapackage.json" in result.files
    with zipfile.ZipFile(result.path) as z:
        z.extractall(tmp_path)
    root = tmp_path / result.folder
    assert frictionless.validate(str(root / "datapackage.json")).valid
    assert "no trial has ended" in (root / "report" / "NOT_MADE.md").read_text()


def test_bad_requests_get_one_line_errors(archived, tmp_path):
    _, url, _ = archived
    zip_out = str(tmp_path / "a.zip")
    for args, text in ((("--db", url, "--study", "999", "--out", zip_out), "error: no study with id 999"),
                       (("--db", f"sqlite:///{tmp_path / 'none.sqlite'}", "--out", zip_out),
                        "error: no database file at"),
                       (("--db", url, "--study", "1", "--out", str(tmp_path)), "is a folder; give the zip file")):
        code, out, err = run_cli("archive", *args)
        assert code == 2 and err.startswith("error: ") and text in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "a.zip").exists() and not (tmp_path / "none.sqlite").exists()
