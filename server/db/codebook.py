"""The export's descriptions, from its one column source (server/db/columns.py): the codebook
(`codebook.md`, for people) and the same columns for machines: a Frictionless Table Schema per table
and the `datapackage.json` around them, the Psych-DS `dataset_description.json` with its
`variableMeasured` (server/db/archive.py writes them into the study archive; `psych_ds_file_name` names
its data files). Nothing here reads the database: server/db/export.py writes the data files."""

from __future__ import annotations

import io
from collections.abc import Iterable, Mapping

from server import provenance
from server.db.columns import FLOW_STAGES, KEYS, TABLE_TEXT, TABLES, Col
from server.db.queries import questions
from study_protocol.schema import Protocol

_KIND_TEXT = {"integer": "integer", "float": "float", "boolean": "True/False", "string": "text",
              "datetime": "ISO 8601 time"}


# --- codebook ----------------------------------------------------------------------------------
def _software(version: str | None, commit: str | None) -> str:
    if version is None and commit is None:
        return "unrecorded code (made before the version was recorded)"
    return f"merge-study {version or '(version unknown)'}" + (f", git commit `{commit}`" if commit else
                                                              " (not run from a git checkout)")


_VIEW_DESIGN = {
    "fixed": "fixed for the study",
    "between": "a factor between participants (`participants.view`)",
    "within": "a factor within participants, balanced alongside the conditions",
}


def codebook_markdown(studies: list[tuple[int, str, str, Protocol]], files: list[str], *,
                      created_by: dict[int, tuple[str | None, str | None]] | None = None,
                      file_names: Mapping[str, str] | None = None) -> str:
    """The codebook: conventions, each study's questions, then every column of every table.

    `file_names`: table -> the file it is in when not `<table>.csv` (the study archive's Psych-DS names,
    `psych_ds_file_name`); each table's section then names its file.
    `created_by`: study id -> (software_version, software_commit) of the code that created it."""
    created_by = created_by or {}
    out = io.StringIO()
    w = out.write
    w("# Codebook of the Merge Study export\n\n")
    w("Data of the double-lane-merge user study (Bansal et al., \"Collaborative Planning for Mixed-Autonomy "
      "Lane Merging\", IROS 2018), exported by `merge-study export` "
      f"({_software(provenance.package_version(), provenance.git_commit())}).\n\n")
    w("## Format\n\n")
    w("- UTF-8 CSV, comma-separated, one header row. A missing value is an empty field.\n")
    w("- Booleans are `True` / `False` (pandas reads them as bool, R's read.csv as logical).\n")
    w("- Floats are written in full: each reads back to the exact stored double.\n")
    w("- Times are ISO 8601 in UTC, e.g. `2024-05-01T12:00:00.123456+00:00`.\n")
    w("- Rows are sorted by study, participant (in the order they joined), trial index and tick.\n")
    w("- Coordinates (ticks): `y` along the road from the start line, `x` across it from the right edge; "
      "lane 0 is the right lane. A car's columns are empty once it has left the road.\n")
    w("- Exclusions are the analysis' business: practice trials, simulated participants, the experimenter's "
      "pilots and trials that did not end are exported and flagged (`practice`, `simulated`, `pilot`, "
      "`outcome`).\n")
    w("- Participants who withdrew, and participants whose data were deleted, are not exported at all: "
      "`flow.csv` counts them (what the database keeps of them: a flagged row, or a tombstone without their "
      "data) and `deletions.csv` is the deletions audit without the participant's id.\n")
    w(f"- Files: {', '.join(f'`{f}`' for f in files)}.\n\n")
    w("## Studies and questions\n\n")
    if not studies:
        w("No study was exported.\n\n")
    for sid, name, phash, protocol in studies:
        w(f"### Study {sid}: {name}\n\n")
        w(f"Protocol `protocol_study{sid}.json`, SHA-256 `{phash}`.")
        if sid in created_by:
            w(f" Created by {_software(*created_by[sid])}.")
        w("\n\n")
        v = protocol.view
        w(f"View: {_VIEW_DESIGN[v.design]} ({', '.join(f'`{name}`' for name in v.views)}; `trials.view`).\n\n")
        for col, q in questions(protocol).items():
            opts = "; ".join(f"{o.value} = {o.label}" for o in q.options)
            w(f"- `{col}` (question id `{q.id}`): \"{q.text}\" Options (value = label): {opts}.\n")
        w("\n")
    for table, cols in TABLES.items():
        w(f"## `{table}.csv`\n\n")
        if file_names and table in file_names:
            w(f"In this folder the file `{file_names[table]}` (a Psych-DS data file name).\n\n")
        if table == "ticks":
            w("One row per simulation step (0.2 s) of every trial. The same columns are in `ticks.parquet` "
              "when pyarrow is installed.\n\n")
        if table == "flow":
            w("The participant flow, one row per study and stage; each participant is counted at one of the "
              "leaf stages, and the stages that are `part_of` a stage add up to it. The exclusions are the "
              "analysis' (analysis/exclusions.py): the report's `tables/flow.csv` and its flow figure add them. "
              "Stages:\n\n" + "".join(f"- `{st}`" + (f" (part of `{up}`)" if up else "") + f": {text}.\n"
                                         for st, up, text in FLOW_STAGES) + "\n")
        if table == "deletions":
            w("Identifying data are left out: the participant's public id and access token (which would link a "
              "row to a person's link or crowdsourcing account) are never exported here. `actor` is an "
              "experimenter's account name or `participant`; `reason` is free text an experimenter typed, to be "
              "checked before publishing.\n\n")
        keys = KEYS[table]
        if keys.primary or keys.foreign:
            w(f"Primary key: {', '.join(f'`{c}`' for c in keys.primary) or 'none'}."
              + "".join(f" `{c}` refers to `{ref}.csv`." for c, ref in keys.foreign) + "\n\n")
        w("| column | type | unit | meaning |\n| --- | --- | --- | --- |\n")
        for c in cols:
            w(f"| `{c.name}` | {_KIND_TEXT[c.kind]} | {c.unit or '-'} | {c.meaning.replace('|', '/')} |\n")
        w("\n")
    return out.getvalue()


# --- the same columns for machines: Frictionless Data Package and Psych-DS --------------------
_TABLE_SCHEMA_TYPES = {"integer": "integer", "float": "number", "boolean": "boolean", "string": "string",
                       "datetime": "datetime"}


def table_schema(table: str) -> dict:
    """The Frictionless Table Schema of one export table: every column with its type, unit and
    meaning (the codebook's), the export's CSV conventions, the primary and foreign keys."""
    fields = []
    for c in TABLES[table]:
        f: dict = {"name": c.name, "type": _TABLE_SCHEMA_TYPES[c.kind], "description": c.meaning}
        if c.unit:
            # Table Schema (v1 and v2, https://specs.frictionlessdata.io/table-schema/#field-descriptors)
            # has no unit property: the field descriptor's own are name, title, description, example,
            # type, format, rdfType and constraints. So the unit is said in the description, where every
            # reader sees it, and kept as the extension property `unit` too (the specs let a descriptor
            # carry properties of its own; frictionless ignores them), for tools that read it.
            f["description"] = f"{c.meaning} [unit: {c.unit}]"
            f["unit"] = c.unit
        if c.kind == "boolean":
            f.update(trueValues=["True"], falseValues=["False"])
        fields.append(f)
    keys = KEYS[table]
    # the export writes a missing value as an empty field, and nothing else is missing
    schema: dict = {"fields": fields, "missingValues": [""]}
    if keys.primary:
        schema["primaryKey"] = list(keys.primary)
    if keys.foreign:
        schema["foreignKeys"] = [{"fields": [col], "reference": {"resource": ref, "fields": [col]}}
                                 for col, ref in keys.foreign]
    return schema


def psych_ds_file_name(table: str, study_id: int | None) -> str:
    """The Psych-DS data file name of a table: keyword-value pairs joined by `_`, ending `_data.csv`
    (`study-3_description-trials_data.csv`; `study-all_...` for an export of every study)."""
    return f"study-{'all' if study_id is None else int(study_id)}_description-{table}_data.csv"


def datapackage(*, name: str, title: str, description: str, directory: str = "", created: str | None = None,
                extra_resources: Iterable[dict] = (), file_names: Mapping[str, str] | None = None,
                version: str | None = None, id: str | None = None, licenses: Iterable[dict] = (),
                contributors: Iterable[dict] = (), sources: Iterable[dict] = (), homepage: str | None = None,
                keywords: Iterable[str] = ()) -> dict:
    """A Frictionless `datapackage.json` describing the export's CSV tables, found under `directory`
    (relative to the package file) as `<table>.csv` or as `file_names` names them, each a tabular data
    resource with its Table Schema; the package's `id`, `version`, `licenses`, `contributors` and
    `sources` as given (Data Package v1 properties, https://specs.frictionlessdata.io/data-package/)."""
    prefix = f"{directory.rstrip('/')}/" if directory else ""
    names = dict(file_names or {})
    resources = [{
        "name": table, "path": f"{prefix}{names.get(table, f'{table}.csv')}", "profile": "tabular-data-resource",
        "format": "csv", "mediatype": "text/csv", "encoding": "utf-8", "description": TABLE_TEXT[table],
        "dialect": {"delimiter": ",", "quoteChar": '"', "header": True, "lineTerminator": "\n"},
        "schema": table_schema(table),
    } for table in TABLES]
    package: dict = {"profile": "data-package", "name": name, "title": title, "description": description}
    if id is not None:
        package["id"] = id
    if version is not None:
        package["version"] = version
    for key, value in (("licenses", list(licenses)), ("contributors", list(contributors)),
                       ("sources", list(sources)), ("keywords", list(keywords))):
        if value:
            package[key] = value
    if homepage is not None:
        package["homepage"] = homepage
    if created is not None:
        package["created"] = created
    package["resources"] = [*resources, *extra_resources]
    return package


def variables_measured() -> list[dict]:
    """Psych-DS `variableMeasured`: one schema.org PropertyValue per column name of the export (a
    name in several tables once, with each table's meaning where they differ)."""
    by_name: dict[str, list[tuple[str, Col]]] = {}
    for table, cols in TABLES.items():
        for c in cols:
            by_name.setdefault(c.name, []).append((table, c))
    out = []
    for name, uses in by_name.items():
        meanings = list(dict.fromkeys(c.meaning for _, c in uses))
        if len(meanings) == 1:
            text = f"{meanings[0]} (in the {', '.join(t for t, _ in uses)} table{'s' if len(uses) > 1 else ''})"
        else:
            text = "; ".join(f"{t} table: {c.meaning}" for t, c in uses)
        v: dict = {"@type": "PropertyValue", "name": name, "description": text,
                   "valueType": _TABLE_SCHEMA_TYPES[uses[0][1].kind]}
        if uses[0][1].unit:
            v["unitText"] = uses[0][1].unit
        out.append(v)
    return out


PSYCH_DS_VERSION = "Psych-DS 1.4.0"  # the specification the study archive's dataset follows


def psych_ds_description(*, name: str, description: str, created: str | None = None, version: str | None = None,
                         citation: Iterable[dict | str] = (), identifier: str | None = None,
                         license: str | None = None, creator: Iterable[dict] = (),
                         is_based_on: Iterable[dict] = ()) -> dict:
    """A Psych-DS `dataset_description.json` (schema.org Dataset) whose `variableMeasured` are the
    export's columns, from the same definitions as the codebook and datapackage.json.

    `version`: the dataset's (schema.org `version`), never the software's, which goes into
    `is_based_on` (schema.org `isBasedOn`: the software, a SoftwareSourceCode with its version);
    `citation`: works the dataset cites (the paper); `identifier`: its DOI as a URL."""
    d: dict = {"@context": "https://schema.org/", "@type": "Dataset", "schemaVersion": PSYCH_DS_VERSION,
               "name": name, "description": description, "variableMeasured": variables_measured(),
               "keywords": ["lane merging", "mixed autonomy", "collaborative planning", "driving study", "SUMO"]}
    if created is not None:
        d["dateCreated"] = created
    if version is not None:
        d["version"] = version
    if identifier is not None:
        d["identifier"] = identifier
    if license is not None:
        d["license"] = license
    for key, value in (("creator", list(creator)), ("citation", list(citation)), ("isBasedOn", list(is_based_on))):
        if value:
            d[key] = value
    return d
