"""Fingerprints of what a refactor of the house must keep bit for bit (issue 30).

    python benchmarks/house_bits.py TREE [--json out.json] [--data DIR] [--parts ticks,report,export]

TREE is a source tree (a checkout, or `git archive HEAD` unpacked). Each part runs in a fresh
subprocess with TREE first on sys.path (asserted: the imported `server` is TREE's), so the same
command fingerprints the tree before and after a change:

- ``ticks``: SHA-256 of the tick records (every tick's `as_dict()`, the planner's timings left out:
  `elapsed_ms`, `estimator_ms`, any `*_ms`: the wall clock's; a robot trial's `partner_keys: None`
  left out too, so trees from before issue 29 compare) and results of 60 headless trials: 44
  through `server.runtime.headless.simulate_one` (the paper protocol, its road lengths and alphas in
  turn, the human driver models of server/bots/drivers.py in turn, 40 on the kinematic world and 4 on
  SUMO), 16 through `server.bots.participant.simulate_participant` (the virtual study's path, with
  the answers: 8 trials of the adaptive protocol on the kinematic world, whose robot runs the
  estimator, and 8 of the paper protocol on SUMO).
- ``report``: stats.json, report.html and tables/ of `analysis.report.write_report` on five fixed
  exports: the report tests' simulated export (tests/analysis/virtual_export.py, written once into
  DATA), the fixture tests/analysis/data/fixed (of TREE), the export of the fixed database, the export
  of a second fixed database on the views protocol (the split by view, the view's moderation test),
  and a variant of the first with participants in two languages and one merge time that disagrees
  with its ticks (the split by language, the cross-check's table). Every export sits at a fixed path
  under DATA (the page names its source). The clock and the code's provenance are pinned
  (`generated_at`, package version and commit), the only inputs that differ between two runs.
- ``export``: every file `server.db.export.export` writes from the fixed database (a seeded virtual
  study of 4 participants on the adaptive protocol, 6 trials each, kinematic world, built once into
  DATA and copied, and migrated to the tree's head, before each export), the Frictionless
  `datapackage`, every `table_schema`, `variables_measured` and `psych_ds_description`.

The JSON holds a SHA-256 per file and trial and one per part; equal JSON (but `tree` and
`elapsed_s`) means the same bits. DATA (default build/house-bits) keeps the fixed inputs, so a
later run uses the same ones; delete it to build new ones.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PINNED_TIME = "2026-01-01T00:00:00+00:00"
PINNED_VERSION, PINNED_COMMIT = "0.0.0-house", "0" * 40


def _sha(data: bytes | str) -> str:
    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def _tree_first(tree: Path) -> None:
    sys.path.insert(0, str(tree))
    import server

    where = Path(server.__file__).resolve()
    if not where.is_relative_to(tree.resolve()):
        raise SystemExit(f"`server` imported from {where}, not from {tree}")


def _pin_provenance() -> None:
    from server import provenance

    provenance.package_version = lambda: PINNED_VERSION
    provenance.git_commit = lambda: PINNED_COMMIT


# --- ticks -------------------------------------------------------------------------------------------

def _tick_digest(ticks, result) -> str:
    rows = []
    for t in ticks:
        d = t.as_dict() if hasattr(t, "as_dict") else dict(t)
        if d.get("planner"):
            d["planner"] = {k: v for k, v in d["planner"].items() if not k.endswith("_ms")}
        if "partner_keys" in d and d["partner_keys"] is None:
            del d["partner_keys"]  # a robot trial's tick (the field came with issue 29): as it was before it
        rows.append(d)
    return _sha(json.dumps({"ticks": rows, "result": result}, sort_keys=True))


def part_ticks(tree: Path, data: Path) -> dict:
    import dataclasses

    from server.bots.drivers import HUMAN_MODELS
    from server.bots.participant import HumanSpec, participant_public_id, simulate_participant
    from server.bots.response import ResponseModel
    from server.runtime.headless import simulate_one
    from study_protocol import load_protocol, schedule_for

    paper = load_protocol()
    adaptive = load_protocol(tree / "study_protocol" / "protocols" / "paper-adaptive" / "protocol.toml")
    humans = [*HUMAN_MODELS, "merge"]
    roads, alphas = paper.conditions.road_lengths_m, paper.conditions.alphas
    trials: dict[str, str] = {}
    for i in range(44):
        world = "sumo" if i % 11 == 5 else "kinematic"
        road, alpha, human = roads[i % len(roads)], alphas[(i // 2) % len(alphas)], humans[i % len(humans)]
        seed = 3000 + 7 * i
        out = simulate_one(paper, world=world, road=road, alpha=alpha, seed=seed, human=human, with_ticks=True)
        ticks = out.pop("tick_records")
        trials[f"simulate/{i:02d}/{world}/{human}/road{road:g}/alpha{alpha:g}/seed{seed}"] = _tick_digest(ticks, out)
    for protocol, name, world, model in ((adaptive, "adaptive", "kinematic", "collaborative"),
                                         (adaptive, "adaptive", "kinematic", "selfish"),
                                         (paper, "paper", "sumo", "gap"), (paper, "paper", "sumo", "keep")):
        human = HumanSpec(model)
        pid = participant_public_id(5, human, world, 0)
        specs = schedule_for(protocol, 5, pid)[:4]
        shard = simulate_participant(protocol, 1, pid, specs, world, human, ResponseModel())
        for r in shard.trials:
            result = {**r.result.as_dict(), "answers": dataclasses.asdict(r.answers)}
            trials[f"participant/{name}/{world}/{model}/trial{r.index}"] = _tick_digest(r.ticks, result)
    return {"n": len(trials), "sha256": _sha(json.dumps(trials, sort_keys=True)), "trials": trials}


# --- export --------------------------------------------------------------------------------------------

# name -> (protocol folder, participants, trials per participant (None: the protocol's), driver models)
DATABASES = {
    "fixed": ("paper-adaptive", 4, 6, (("collaborative", {}), ("collaborative", {"selfishness": 0.8}),
                                        ("selfish", {}), ("gap", {}))),
    "views": ("views", 3, None, (("collaborative", {}), ("gap", {}))),
}


def _fixed_db(tree: Path, data: Path, name: str = "fixed") -> Path:
    """A fixed database (a seeded virtual study on the kinematic world): built once, by the tree that
    first runs this, then only copied."""
    db = data / f"{name}.sqlite"
    if not db.exists():
        import sqlite3

        from server.bots.participant import HumanSpec
        from server.bots.virtual import run_virtual_study
        from study_protocol import load_protocol

        folder, participants, trials, humans = DATABASES[name]
        build = data / f"{name}.build"
        shutil.rmtree(build, ignore_errors=True)
        build.mkdir(parents=True)
        protocol = load_protocol(tree / "study_protocol" / "protocols" / folder / "protocol.toml")
        if trials is not None:
            protocol = protocol.model_copy(update={"schedule": protocol.schedule.model_copy(update={"trials": trials})})
        run_virtual_study(f"sqlite:///{build / 'db.sqlite'}", protocol, participants=participants, seed=9,
                          world="kinematic", jobs=1, human=[HumanSpec(m, dict(p)) for m, p in humans])
        src, dst = sqlite3.connect(build / "db.sqlite"), sqlite3.connect(data / f"{name}.sqlite.part")
        src.backup(dst)  # one file, whatever the journal mode left beside it
        src.close()
        dst.close()
        (data / f"{name}.sqlite.part").rename(db)
        shutil.rmtree(build)
    return db


def _files(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): _sha(p.read_bytes()) for p in sorted(root.rglob("*")) if p.is_file()}


def _export_of(tree: Path, data: Path, out: Path, name: str = "fixed") -> Path:
    from server.db import Database
    from server.db.export import export

    out.parent.mkdir(parents=True, exist_ok=True)
    work = out.parent / f"{name}.sqlite"
    shutil.copyfile(_fixed_db(tree, data, name), work)
    db = Database(f"sqlite:///{work}")
    try:
        db.upgrade()  # a tree with a newer migration than the fixed database's
    finally:
        db.dispose()
    export(f"sqlite:///{work}", out)
    return out


def part_export(tree: Path, data: Path) -> dict:
    from server.db import export as ex

    with tempfile.TemporaryDirectory() as tmp:
        files = _files(_export_of(tree, data, Path(tmp) / "export"))
    descriptions = {
        "datapackage": ex.datapackage(name="house-bits", title="House bits", description="fixed", directory="data",
                                      created=PINNED_TIME, version="1",
                                      file_names={t: ex.psych_ds_file_name(t, 1) for t in ex.TABLES}),
        "table_schema": {t: ex.table_schema(t) for t in ex.TABLES},
        "variables_measured": ex.variables_measured(),
        "psych_ds_description": ex.psych_ds_description(name="house-bits", description="fixed", created=PINNED_TIME,
                                                        version="1"),
        "file_names": {t: ex.psych_ds_file_name(t, 1) for t in ex.TABLES},
    }
    described = {k: _sha(json.dumps(v, sort_keys=True, default=str)) for k, v in descriptions.items()}
    return {"files": files, "descriptions": described,
            "sha256": _sha(json.dumps({"files": files, "descriptions": described}, sort_keys=True))}


# --- report --------------------------------------------------------------------------------------------

def _virtual_export(data: Path) -> Path:
    out = data / "virtual-export"
    if not (out / "trials.csv").exists():
        from tests.analysis.virtual_export import write_virtual_export

        tmp = data / "virtual-export.part"
        shutil.rmtree(tmp, ignore_errors=True)
        write_virtual_export(tmp, participants=6, trials=12)
        tmp.rename(out)
    return out


def _variant(src: Path, out: Path) -> Path:
    """The fixed database's export with what the virtual study leaves out: participants in two languages
    and a trial whose exported merge time disagrees with its ticks (the cross-check's table)."""
    import csv

    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(src, out)

    def edit(name: str, change) -> None:
        with open(out / name, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        fields = list(rows[0])
        for i, row in enumerate(rows):
            change(i, row)
        with open(out / name, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fields, lineterminator="\n")
            w.writeheader()
            w.writerows(rows)

    edit("participants.csv", lambda i, r: r.update(language="de" if i % 2 else "en"))

    def bump(i: int, r: dict) -> None:
        if r["practice"] == "False" and r["human_merge_time_s"] and not bump.done:
            r["human_merge_time_s"] = repr(float(r["human_merge_time_s"]) + 1.0)
            bump.done = True

    bump.done = False
    edit("trials.csv", bump)
    return out


def part_report(tree: Path, data: Path) -> dict:
    from datetime import datetime

    import analysis.report as rep
    from analysis.exclusions import apply_exclusions
    from analysis.load import export_protocol, load_export
    from study_protocol import load_protocol

    class Pinned(datetime):
        @classmethod
        def now(cls, tz=None):
            return datetime.fromisoformat(PINNED_TIME)

    rep.datetime = Pinned
    out: dict[str, dict] = {}
    # every export at a fixed path: the report names its source and reads keyevents.csv from it
    work = data / "report-work"
    shutil.rmtree(work, ignore_errors=True)
    fixed = work / "fixed-export"
    shutil.copytree(tree / "tests" / "analysis" / "data" / "fixed", fixed)
    db = _export_of(tree, data, work / "db" / "export")
    sources = {"virtual": _virtual_export(data), "fixed": fixed, "db": db,
               "views": _export_of(tree, data, work / "views" / "export", "views"),
               "variant": _variant(db, work / "variant-export")}
    for name, src in sources.items():
        found = export_protocol(src, None)
        proto, proto_source = (found[0], "the study's protocol") if found else (load_protocol(), "paper")
        study = apply_exclusions(load_export(src), proto, include_simulated=True)
        study.source = str(src)
        paths = rep.write_report(study, proto, work / "reports" / name, protocol_source=proto_source)
        out[name] = {"stats.json": _sha(paths["stats"].read_bytes()),
                     "report.html": _sha(paths["report"].read_bytes()),
                     "tables": {p.name: _sha(p.read_bytes())
                                for p in sorted((work / "reports" / name / "tables").glob("*"))}}
        html = paths["report"].read_text(encoding="utf-8")
        (data / "html").mkdir(parents=True, exist_ok=True)
        (data / "html" / f"{name}-{_sha(str(tree))[:8]}.html").write_text(html, encoding="utf-8")
    return {"reports": out, "sha256": _sha(json.dumps(out, sort_keys=True))}


PARTS = {"ticks": part_ticks, "report": part_report, "export": part_export}


def _child(part: str, tree: Path, data: Path) -> None:
    _tree_first(tree)
    _pin_provenance()
    os.chdir(tree)
    print(json.dumps(PARTS[part](tree, data)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tree", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--data", type=Path, default=REPO / "build" / "house-bits")
    ap.add_argument("--parts", default="ticks,report,export")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    tree, data = a.tree.resolve(), a.data.resolve()
    if a.child:
        _child(a.child, tree, data)
        return
    result: dict = {"tree": str(tree), "parts": {}, "elapsed_s": {}}
    # the fixed inputs first, by this checkout's code, so every tree reads the same ones
    for part in [p for p in ("export", "report", "ticks") if p in a.parts.split(",")]:
        t0 = time.perf_counter()
        env = {**os.environ, "PYTHONHASHSEED": "0"}
        env.pop("PYTHONPATH", None)
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), str(tree), "--data", str(data),
                               "--child", part], capture_output=True, text=True, env=env, cwd=str(tree))
        if proc.returncode != 0:
            sys.stderr.write(proc.stderr)
            raise SystemExit(f"part {part} failed in {tree}")
        result["parts"][part] = json.loads(proc.stdout.strip().splitlines()[-1])
        result["elapsed_s"][part] = round(time.perf_counter() - t0, 1)
        print(f"{part}: {result['parts'][part]['sha256']} ({result['elapsed_s'][part]} s)", flush=True)
    text = json.dumps(result, indent=2, sort_keys=True) + "\n"
    if a.json:
        a.json.write_text(text, encoding="utf-8")
    print(f"written {a.json}" if a.json else text)


if __name__ == "__main__":
    main()
