"""The study archive: one zip a reviewer can open without this tool.

    write_archive(db, target_zip, *, study_id=None) -> ArchiveResult

The zip holds one folder, ``merge-study-archive-study<ID>/`` (``-all-studies`` without a study id):

- ``README.md``: what is where, how to check the protocol's hash, how to cite;
- ``data/``: the export (server/db/export.py): ``studies.csv``, ``participants.csv``, ``trials.csv``,
  ``responses.csv``, ``ticks.csv``, ``events.csv``, ``codebook.md`` and ``protocol_study<ID>.json``;
  it is an export folder, so ``merge-study report --export data/`` reads it as well;
- ``datapackage.json``: a Frictionless Data Package, a Table Schema per CSV file (types, units,
  descriptions, primary and foreign keys), and ``dataset_description.json``: the Psych-DS description
  (schema.org Dataset, ``variableMeasured`` = every column). Both are generated from the export's
  column definitions, the same ones the codebook is written from (`TABLES`, `KEYS`);
- ``protocol/study<ID>/protocol.json``: the protocol as stored, byte for byte, so its SHA-256 is the
  study's ``protocol_hash`` (``protocol.sha256`` holds it), and its Markdown texts as files;
- ``provenance.json``: each study's seed, protocol hash and the code that created it, the code that
  made the archive (package version and git commit, server/provenance.py), Python and platform, and
  the version of every installed distribution (``requirements.txt``: the same, pinned);
- ``report/``: the analysis (`merge-study report`: report.html, stats.json, figures, tables) when
  the data allows it (an analysed trial); otherwise ``report/NOT_MADE.md`` says why.

``ticks.parquet`` is left out: the archive's tables are the CSV files the package describes.
"""

from __future__ import annotations

import hashlib
import json
import platform
import shutil
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from server import provenance
from server.db.database import Database
from server.db.export import datapackage, export, psych_ds_description
from study_protocol.loader import protocol_from_json

CITATION = ("Bansal, S., Cosgun, A., Nakhaei, A., Fujimura, K. (2018). Collaborative Planning for Mixed-Autonomy "
            "Lane Merging. IEEE/RSJ International Conference on Intelligent Robots and Systems (IROS).")


@dataclass
class ArchiveResult:
    path: Path
    folder: str  # the zip's top folder
    files: list[str]  # every file in the zip, relative to the top folder
    report: bool  # the analysis report is in it
    report_reason: str = ""  # why not, when it is not


def installed_distributions() -> dict[str, str]:
    """Every installed distribution's version, by its canonical name (the locked environment)."""
    out: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata.get("Name")
        if name:
            out.setdefault(name.lower().replace("_", "-"), dist.version)
    return dict(sorted(out.items()))


def _studies(data: Path) -> list[dict]:
    import csv

    with (data / "studies.csv").open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def _ended_trials(data: Path) -> int:
    """Non-practice trials of the export that ended with a result (what the analysis can use)."""
    import csv

    with (data / "trials.csv").open(encoding="utf-8", newline="") as f:
        return sum(1 for r in csv.DictReader(f)
                   if r["practice"] == "False" and r["outcome"] in ("completed", "collision", "timeout"))


def _report(data: Path, out: Path, study_id: int | None, include_simulated: bool | None) -> str:
    """The analysis report into `out`; '' when made, else why not."""
    if not _ended_trials(data):  # said without loading the analysis (pandas, statsmodels, matplotlib)
        return "no trial has ended yet (practice and aborted trials are not analysed)"
    # Submodules, not the package: see server/cli/analysis_cmd.py
    from analysis.exclusions import apply_exclusions
    from analysis.load import ExportError as AnalysisError
    from analysis.load import export_protocol, load_export
    from analysis.report import write_report
    from study_protocol import load_protocol

    try:
        found = export_protocol(data, study_id)
        protocol, source = (found[0], f"the study's protocol ({found[1].name})") if found else (
            load_protocol(), "the paper's protocol (default)")
        loaded = load_export(data, study_id=None if study_id is None else str(study_id))
        loaded.source = "the study archive's data/ folder"
        analysed = apply_exclusions(loaded, protocol, include_simulated=include_simulated)
        if analysed.n_trials == 0:
            simulated = "" if include_simulated else ", simulated"
            return (f"no trial is analysed after the protocol's exclusions (practice, aborted{simulated} and "
                    "excluded trials are left out)")
        write_report(analysed, protocol, out, protocol_source=source)
    except AnalysisError as exc:
        return f"the report could not be made: {exc}"
    return ""


def write_archive(db: str | Database, target: str | Path, *, study_id: int | None = None,
                  include_simulated: bool | None = None) -> ArchiveResult:
    """Write the study archive (every study, or `study_id`) as the zip `target`; see the module docstring.
    `include_simulated`: the report analyses simulated participants too (None: the protocol's setting).
    Raises server.db.export.ExportError when the export cannot be made (no such study, ...)."""
    target = Path(target)
    folder = f"merge-study-archive-study{study_id}" if study_id is not None else "merge-study-archive-all-studies"
    created = datetime.now(UTC).isoformat(timespec="seconds")
    with tempfile.TemporaryDirectory(prefix="merge-study-archive-") as tmp:
        root = Path(tmp) / folder
        data = root / "data"
        files = export(db, data, study_id=study_id)
        if "ticks_parquet" in files:
            files.pop("ticks_parquet").unlink()
        studies = _studies(data)
        version, commit = provenance.package_version(), provenance.git_commit()
        for st in studies:
            sid = int(st["study_id"])
            text = (data / f"protocol_study{sid}.json").read_text(encoding="utf-8").rstrip("\n")
            if hashlib.sha256(text.encode()).hexdigest() != st["protocol_hash"]:
                raise RuntimeError(f"study {sid}'s stored protocol does not match its hash")
            pdir = root / "protocol" / f"study{sid}"
            pdir.mkdir(parents=True)
            (pdir / "protocol.json").write_bytes(text.encode())
            (pdir / "protocol.sha256").write_text(f"{st['protocol_hash']}  protocol.json\n", encoding="utf-8")
            protocol = protocol_from_json(text)
            for key, body in sorted(protocol.text_content.items()):  # named as beside the protocol's TOML
                name = Path(str(getattr(protocol.texts, key, f"{key}.md"))).name
                (pdir / name).write_text(body, encoding="utf-8")
        deps = installed_distributions()
        (root / "requirements.txt").write_text("".join(f"{n}=={v}\n" for n, v in deps.items()), encoding="utf-8")
        (root / "provenance.json").write_text(json.dumps({
            "archive_created_at": created,
            "archived_by": {"software": "merge-study", "version": version, "commit": commit,
                            "python": sys.version.split()[0], "platform": platform.platform()},
            "studies": [{"study_id": int(st["study_id"]), "name": st["name"], "seed": int(st["seed"]),
                         "protocol_hash": st["protocol_hash"], "created_at": st["created_at"],
                         "created_by": {"version": st["software_version"] or None,
                                        "commit": st["software_commit"] or None}} for st in studies],
            "dependencies": deps,
        }, indent=2) + "\n", encoding="utf-8")
        what = f"study {study_id}" if study_id is not None else f"{len(studies)} studies"
        name = f"merge-study-study{study_id}" if study_id is not None else "merge-study-all-studies"
        description = (f"Data of {what} of the double-lane-merge user study (human driver and collaborative "
                       f"autonomous car; Bansal et al., IROS 2018), run with merge-study {version or ''}: "
                       "participants, trials, answers and every simulation step. See data/codebook.md.")
        protocols = [{"name": f"protocol_study{st['study_id']}", "path": f"data/protocol_study{st['study_id']}.json",
                      "format": "json", "mediatype": "application/json",
                      "description": f"study {st['study_id']}'s protocol as stored (canonical JSON, SHA-256 "
                                     f"{st['protocol_hash']} without the final newline)"} for st in studies]
        (root / "datapackage.json").write_text(json.dumps(datapackage(
            name=name, title=f"Merge Study: {what}", description=description, directory="data", created=created,
            extra_resources=protocols), indent=2) + "\n", encoding="utf-8")
        (root / "dataset_description.json").write_text(json.dumps(psych_ds_description(
            name=f"Merge Study: {what}", description=description, created=created, version=version,
            citation=CITATION), indent=2) + "\n", encoding="utf-8")
        reason = _report(data, root / "report", study_id, include_simulated)
        if reason:
            shutil.rmtree(root / "report", ignore_errors=True)
            (root / "report").mkdir()
            (root / "report" / "NOT_MADE.md").write_text(f"# No report\n\n{reason}.\n", encoding="utf-8")
        (root / "README.md").write_text(_readme(what, studies, bool(not reason), reason), encoding="utf-8")
        target.parent.mkdir(parents=True, exist_ok=True)
        part = target.with_name(f".{target.name}.part")
        listed = []
        with zipfile.ZipFile(part, "w", compression=zipfile.ZIP_DEFLATED) as z:
            for path in sorted(root.rglob("*")):
                if path.is_file():
                    rel = path.relative_to(root).as_posix()
                    listed.append(rel)
                    z.write(path, f"{folder}/{rel}")
        part.replace(target)
    return ArchiveResult(target, folder, listed, report=not reason, report_reason=reason)


def _readme(what: str, studies: list[dict], report: bool, reason: str) -> str:
    lines = [
        f"# Merge Study archive: {what}", "",
        "Data of the double-lane-merge user study (Bansal et al., \"Collaborative Planning for Mixed-Autonomy "
        "Lane Merging\", IROS 2018), as recorded by merge-study. Everything here is plain text (CSV, JSON, "
        "Markdown) or HTML and needs no merge-study to read.", "",
        "- `data/`: the tables (UTF-8 CSV) and `codebook.md`, which describes every column;",
        "- `datapackage.json`: the same description for machines (Frictionless Data Package: a Table Schema "
        "per table with types, units, primary and foreign keys; check it with `frictionless validate "
        "datapackage.json`);",
        "- `dataset_description.json`: the Psych-DS / schema.org description of the dataset;",
        "- `protocol/study<ID>/`: each study's protocol as run (`protocol.json`, its texts as Markdown); "
        "`sha256sum protocol.json` prints the hash in `protocol.sha256` and in `data/studies.csv`;",
        "- `provenance.json`, `requirements.txt`: the studies' seeds, the code that created them and "
        "made this archive, and every installed package's version;",
        "- `report/`: " + ("the analysis (`report.html`, `stats.json`, `figures/`, `tables/`)." if report
                           else f"no report: {reason}."), "",
        "## Studies", "",
    ]
    for st in studies:
        lines.append(f"- study {st['study_id']} \"{st['name']}\": seed {st['seed']}, protocol SHA-256 "
                     f"`{st['protocol_hash']}`, created by merge-study {st['software_version'] or '(unrecorded)'}"
                     + (f" at commit `{st['software_commit']}`" if st["software_commit"] else ""))
    lines += ["", "## Cite", "", CITATION, ""]
    return "\n".join(lines)
