"""Issue 30, the house refactor: report.html from the Jinja2 templates of analysis/templates/ escapes
what the data holds (a participant's id that is markup stays text), its template text is translatable
and English by default, the templates ship with the package; and the export's files, its codebook and
its machine-readable descriptions all come from the one column source (server/db/columns.py)."""

from __future__ import annotations

import csv
import fnmatch
import re
import tomllib
from pathlib import Path

import pytest

from analysis.exclusions import apply_exclusions
from analysis.load import load_export
from analysis.report import write_report
from server.db import codebook, columns
from server.db import export as ex
from server.runtime.headless import simulate_one
from study_protocol import load_protocol
from tests.analysis.virtual_export import write_virtual_export

REPO = Path(__file__).resolve().parents[2]
EVIL = "<script>alert(1)</script>"  # a participant id as a crowdsourcing site could pass it
ESCAPED = "&lt;script&gt;alert(1)&lt;/script&gt;"


@pytest.fixture(scope="module")
def evil_export(tmp_path_factory) -> Path:
    """The report tests' simulated export, with participant v01's id replaced by markup."""
    out = write_virtual_export(tmp_path_factory.mktemp("evil") / "export", participants=3, trials=4)
    for name in ("participants.csv", "trials.csv", "responses.csv", "ticks.csv"):
        path = out / name
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
        changed = [[EVIL if cell == "v01" else cell for cell in row] for row in rows]
        assert changed != rows or name == "responses.csv", f"{name} has no row of v01 to change"
        with open(path, "w", newline="", encoding="utf-8") as f:
            csv.writer(f, lineterminator="\n").writerows(changed)
    return out


def _report(export_dir: Path, out: Path, **kw) -> str:
    protocol = load_protocol()
    study = apply_exclusions(load_export(export_dir), protocol, include_simulated=True)
    assert EVIL in set(study.trials["participant_id"]), "the analysed trials lost the participant"
    paths = write_report(study, protocol, out, trajectories=[(EVIL, 2)], **kw)
    return paths["report"].read_text(encoding="utf-8")


def test_a_participant_id_that_is_markup_is_escaped_in_the_report(evil_export, tmp_path):
    page = _report(evil_export, tmp_path / "report")
    assert "<script" not in page  # the page has no script of its own, nor one from the data
    assert ESCAPED in page  # the id is shown, as text: the trajectory's caption names the participant
    assert f"Participant {ESCAPED}, trial 2" in page
    assert page.startswith("<!doctype html><html lang=\"en\">") and page.endswith("</body></html>")


def test_the_template_text_is_translatable_and_english_by_default(evil_export, tmp_path):
    german = {"Failure rate": "Fehlerrate", "Results": "Ergebnisse",
              "Tests on the %(road)s": "Tests auf der Strecke %(road)s"}
    page = _report(evil_export, tmp_path / "de", gettext=lambda s: german.get(s, s))
    assert '<h2 id="failure">Fehlerrate</h2>' in page and '<h2 id="results">Ergebnisse</h2>' in page
    assert "<h4>Tests auf der Strecke 100 m road</h4>" in page
    english = _report(evil_export, tmp_path / "en")
    assert '<h2 id="failure">Failure rate</h2>' in english and "<h4>Tests on the 100 m road</h4>" in english
    assert "Fehlerrate" not in english


def test_every_template_ships_as_package_data():
    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]["package-data"]
    templates = sorted(p.relative_to(REPO / "analysis").as_posix() for p in (REPO / "analysis" / "templates").iterdir()
                       if p.is_file())
    assert "templates/report.html.j2" in templates
    for name in templates:
        assert any(fnmatch.fnmatch(name, pattern) for pattern in data["analysis"]), f"{name} is not package data"


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """The export of one stored headless trial."""
    root = tmp_path_factory.mktemp("export")
    url = f"sqlite:///{root / 'db.sqlite'}"
    out = simulate_one(load_protocol(), world="kinematic", road=100.0, alpha=0.6, seed=4, human="collaborative",
                       db_url=url)
    assert out["trial_id"] >= 1
    ex.export(url, root / "export")
    return root / "export"


def _codebook_columns(text: str) -> dict[str, list[str]]:
    """table -> the columns its codebook section lists, in order."""
    out: dict[str, list[str]] = {}
    table = None
    for line in text.splitlines():
        if m := re.fullmatch(r"## `(\w+)\.csv`", line):
            table = m.group(1)
            out[table] = []
        elif table and (m := re.match(r"\| `(\w+)` \|", line)):
            out[table].append(m.group(1))
    return out


def test_the_files_the_codebook_and_the_descriptions_come_from_one_column_source(exported):
    assert ex.TABLES is columns.TABLES and codebook.TABLES is columns.TABLES and ex.KEYS is columns.KEYS
    listed = _codebook_columns((exported / "codebook.md").read_text(encoding="utf-8"))
    assert set(listed) == set(columns.TABLES)
    for table, cols in columns.TABLES.items():
        names = [c.name for c in cols]
        with open(exported / f"{table}.csv", newline="", encoding="utf-8") as f:
            header = next(csv.reader(f))
        assert header == names, table
        # every exported column has exactly one codebook entry, and the codebook no other
        assert listed[table] == names and len(set(listed[table])) == len(names), table
        assert [f["name"] for f in ex.table_schema(table)["fields"]] == names, table
    package = ex.datapackage(name="x", title="x", description="x")
    assert [r["name"] for r in package["resources"]] == list(columns.TABLES)
    assert {v["name"] for v in ex.variables_measured()} == {c.name for cols in columns.TABLES.values() for c in cols}


def test_a_row_with_a_column_the_source_does_not_name_cannot_be_written(tmp_path):
    table = ex._CsvTable(tmp_path / "studies.csv", columns.TABLES["studies"])
    try:
        row = {c.name: None for c in columns.TABLES["studies"]}
        with pytest.raises(ex.ExportError, match="undocumented: \\['extra'\\]"):
            table.write({**row, "extra": 1})
        table.write(row)
    finally:
        table.close()
    assert (tmp_path / "studies.csv").read_text(encoding="utf-8").count("\n") == 2
