"""A whole participant written as the runtime writes it, exported, and read back from the files.

The export must give back exactly what was written (floats to the last bit), with every column
named in the codebook with its type.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import re
from datetime import datetime
from pathlib import Path

import pandas as pd
import pytest

from server.db import queries as q
from server.db.export import export
from server.db.models import Participant, Study
from server.sim.criticality import MEASURES
from tests.db.scripted import run_scripted

TRIALS_REQUIRED = (
    "participant_id, trial_index, practice, simulated, road_length_m, alpha, outcome, collision, human_success, "
    "robot_success, human_merge_time_s, robot_merge_time_s, human_reward, robot_reward, q1, q2, trial_id, study_id, "
    "seed, robot_colour, human_start_lane, robot_start_lane, human_start_speed_mps, robot_start_speed_mps, "
    "planner_mode, world, duration_s, started_at, ended_at, q1_value, q2_value").split(", ")
PARTICIPANTS_REQUIRED = ("participant_id, study_id, label, external_id, gender, age, driving_licence, simulated, "
                         "consent_at, step, completed").split(", ")
RESPONSES_REQUIRED = "participant_id, trial_index, practice, q1, q2, q1_value, q2_value, response_time_s".split(", ")
TICKS_REQUIRED = (
    "participant_id, trial_index, tick, t_s, human_y_m, human_x_m, human_v_mps, human_lane, robot_y_m, robot_x_m, "
    "robot_v_mps, robot_lane, human_action, robot_action, keys, human_reward, robot_reward, collision, "
    "planner_value, planner_elapsed_ms, planner_exact").split(", ")


def codebook_columns(path: Path) -> dict[str, list[tuple[str, str, str]]]:
    """{table: [(column, type, unit)]} as the codebook lists them."""
    tables: dict[str, list] = {}
    current = None
    for line in path.read_text(encoding="utf-8").splitlines():
        if m := re.match(r"## `(\w+)\.csv`", line):
            current = tables.setdefault(m.group(1), [])
        elif current is not None and (m := re.match(r"\| `(\w+)` \| ([^|]+) \| ([^|]+) \| (.+) \|$", line)):
            assert m.group(4).strip(), f"column {m.group(1)} has no meaning"
            current.append((m.group(1), m.group(2).strip(), m.group(3).strip()))
    return tables


def _parse(kind: str, text: str):
    if text == "":
        return None
    if kind == "integer":
        return int(text)
    if kind == "float":
        return float(text)
    if kind == "True/False":
        assert text in ("True", "False"), text
        return text == "True"
    if kind == "ISO 8601 time":
        value = datetime.fromisoformat(text)
        assert value.utcoffset() is not None and value.utcoffset().total_seconds() == 0, text
        return value
    return text


def read_table(out: Path, table: str, book) -> list[dict]:
    kinds = {name: kind for name, kind, _ in book[table]}
    with open(out / f"{table}.csv", newline="", encoding="utf-8") as f:
        return [{k: _parse(kinds[k], v) for k, v in row.items()} for row in csv.DictReader(f)]


def _label(protocol, i: int, value: int) -> str:
    return {o.value: o.label for o in protocol.questionnaire[i].options}[value]


def write_participant(db, protocol, *, seed: int = 7001, simulated: bool = False) -> dict:
    """One participant's whole study, written the way the runtime and the API write it."""
    with db.session() as s:
        study = q.create_study(s, protocol, seed=seed, name="Round trip")
        p = q.create_participant(s, study, label="P07", external_id=f"5f1c-{seed}", simulated=simulated)
        q.record_consent(s, p)
        q.record_demographics(s, p, gender="female", age=34, driving_licence=True)
        pid, schedule = p.id, q.schedule_of(p)
    trials = []
    for spec in schedule:
        with db.session() as s:
            p = s.get(Participant, pid)
            q.set_step(s, p, "trial", current_trial_index=spec.index)
            trial = q.start_trial(s, p, spec, planner_mode="exact", world="kinematic",
                                  node_id=f"node-{spec.index % 2}")  # two nodes took turns
            q.log_event(s, p, "connect", "ws open", trial=trial)
            tid = trial.id
        result, ticks = run_scripted(protocol, spec)
        for start in range(0, len(ticks), 25):  # flushed in pieces, as the runtime does
            with db.session() as s:
                q.add_ticks(s, tid, ticks[start:start + 25])
        with db.session() as s:
            q.finish_trial(s, tid, result)
        answer = {"q1": spec.index % 3, "q2": (2 * spec.index + 1) % 3, "response_time_s": 1.25 + spec.index / 7}
        with db.session() as s:
            q.record_response(s, q.trial_by_index(s, s.get(Participant, pid), spec.index), **answer)
        trials.append({"spec": spec, "result": result, "ticks": ticks, "answer": answer, "trial_id": tid})
    with db.session() as s:
        p = s.get(Participant, pid)
        q.complete_participant(s, p)
        return {"participant": p, "study_id": p.study_id, "trials": trials}


@pytest.fixture
def written(db, protocol):
    return write_participant(db, protocol)


def test_a_participant_exported_is_what_was_written(db, protocol, written, tmp_path):
    out = tmp_path / "export"
    files = export(db, out)
    for name in ("participants", "trials", "responses", "ticks", "codebook"):
        assert files[name].is_file()
    book = codebook_columns(files["codebook"])
    p = written["participant"]
    trials = written["trials"]
    assert len(trials) == 19 and sum(not t["spec"].practice for t in trials) == 18

    [prow] = read_table(out, "participants", book)
    assert prow["participant_id"] == p.public_id and prow["study_id"] == written["study_id"]
    assert (prow["label"], prow["external_id"], prow["gender"], prow["age"], prow["driving_licence"]) == \
        ("P07", p.external_id, "female", 34, True)
    assert prow["simulated"] is False and prow["completed"] is True and prow["step"] == "done"
    assert prow["consent_at"] == p.consent_at and prow["completion_code"] == p.completion_code
    assert prow["trials_ended"] == 18 and prow["responses"] == 19

    rows = read_table(out, "trials", book)
    assert [r["trial_index"] for r in rows] == list(range(19))
    for row, w in zip(rows, trials, strict=True):
        spec, res, ans = w["spec"], w["result"], w["answer"]
        assert row["trial_id"] == w["trial_id"] and row["participant_id"] == p.public_id
        assert (row["practice"], row["simulated"]) == (spec.practice, False)
        assert (row["road_length_m"], row["alpha"], row["seed"], row["robot_colour"]) == \
            (spec.road_length_m, spec.alpha, spec.seed, spec.robot_colour)
        assert (row["human_start_lane"], row["robot_start_lane"], row["human_goal_lane"], row["robot_goal_lane"]) == \
            (spec.human_lane, spec.robot_lane, spec.human_goal, spec.robot_goal)
        assert (row["human_start_speed_mps"], row["robot_start_speed_mps"]) == (spec.human_speed_mps,
                                                                                spec.robot_speed_mps)
        assert (row["planner_mode"], row["world"]) == ("exact", "kinematic")
        assert (row["outcome"], row["collision"], row["duration_s"]) == (res.outcome, res.collision, res.duration_s)
        assert (row["human_success"], row["robot_success"]) == (res.human.success, res.robot.success)
        assert (row["human_merge_time_s"], row["robot_merge_time_s"]) == (res.human.merge_time_s,
                                                                          res.robot.merge_time_s)
        assert (row["human_reward"], row["robot_reward"]) == (res.human.reward, res.robot.reward)
        assert row["n_ticks"] == len(w["ticks"])
        assert {m: row[m] for m in MEASURES} == res.criticality.as_dict()
        assert row["node_id"] == f"node-{w['spec'].index % 2}"
        assert row["started_at"] <= row["ended_at"]
        assert (row["q1_value"], row["q2_value"]) == (ans["q1"], ans["q2"])
        assert (row["q1"], row["q2"]) == (_label(protocol, 0, ans["q1"]), _label(protocol, 1, ans["q2"]))
        assert row["response_time_s"] == ans["response_time_s"]

    responses = read_table(out, "responses", book)
    assert [(r["trial_index"], r["practice"], r["q1"], r["q1_value"], r["q2"], r["q2_value"], r["response_time_s"])
            for r in responses] == [
        (w["spec"].index, w["spec"].practice, _label(protocol, 0, w["answer"]["q1"]), w["answer"]["q1"],
         _label(protocol, 1, w["answer"]["q2"]), w["answer"]["q2"], w["answer"]["response_time_s"])
        for w in trials]

    ticks = read_table(out, "ticks", book)
    expected = []
    for w in trials:
        for t in w["ticks"]:
            planner = t.planner or {}
            expected.append({
                "participant_id": p.public_id, "trial_id": w["trial_id"], "trial_index": w["spec"].index,
                "tick": t.tick, "t_s": t.t,
                "human_y_m": t.human and t.human.y, "human_x_m": t.human and t.human.x,
                "human_v_mps": t.human and t.human.v, "human_lane": t.human_lane,
                "robot_y_m": t.robot and t.robot.y, "robot_x_m": t.robot and t.robot.x,
                "robot_v_mps": t.robot and t.robot.v, "robot_lane": t.robot_lane,
                "human_action": t.human_action, "robot_action": t.robot_action, "keys": t.keys or None,
                "partner_keys": None,  # the robot drove its car (issue 29: a pair's drive has the partner's keys)
                "human_reward": t.human_reward, "robot_reward": t.robot_reward, "collision": t.collision,
                "world_collision": t.world_collision, "planner_value": planner.get("value"),
                "planner_elapsed_ms": planner.get("elapsed_ms"), "planner_exact": planner.get("exact"),
                "planner_nodes": planner.get("nodes"), "safety_override": planner.get("safety_override"),
                "safety_rejected": planner.get("safety_rejected") or None,
                "safety_response": planner.get("safety_response"),
                "planner_replayable": planner.get("replayable"),
                "planner_tiebreak_state": planner.get("tiebreak_state"),
                "estimate_mean": planner.get("estimate_mean"),
                "estimate": None if planner.get("estimate") is None else json.dumps(planner["estimate"]),
                "estimate_updated": planner.get("estimate_updated"), "estimator_ms": planner.get("estimator_ms"),
                "robot_alpha": planner.get("robot_alpha"),
            })
    assert len(ticks) == len(expected) > 19 * 10
    for got, want in zip(ticks, expected, strict=True):
        assert got == want
    for r in ticks:  # a car that left the road has no state at all
        for car in ("human", "robot"):
            if r[f"{car}_y_m"] is None:
                assert (r[f"{car}_x_m"], r[f"{car}_v_mps"], r[f"{car}_lane"], r[f"{car}_action"]) == (None,) * 4
    assert any(r["keys"] == "up+left" for r in ticks)

    events = read_table(out, "events", book)
    assert [(e["kind"], e["trial_index"]) for e in events] == [("connect", i) for i in range(19)]


def test_the_codebook_names_every_exported_column(db, written, tmp_path):
    files = export(db, tmp_path / "out")
    book = codebook_columns(files["codebook"])
    text = files["codebook"].read_text()
    for name, path in files.items():
        if path.suffix != ".csv":
            continue
        with open(path, newline="") as f:
            header = next(csv.reader(f))
        assert [c for c, _, _ in book[path.stem]] == header, name
        assert len(set(header)) == len(header)
    assert book["trials"] and set(TRIALS_REQUIRED) <= {c for c, _, _ in book["trials"]}
    assert set(PARTICIPANTS_REQUIRED) <= {c for c, _, _ in book["participants"]}
    assert set(RESPONSES_REQUIRED) <= {c for c, _, _ in book["responses"]}
    assert set(TICKS_REQUIRED) <= {c for c, _, _ in book["ticks"]}
    units = {c: u for c, _, u in book["ticks"]}
    assert (units["t_s"], units["human_y_m"], units["robot_v_mps"], units["planner_elapsed_ms"]) == \
        ("s", "m", "m/s", "ms")
    # the questions with their option values and labels, for the study exported
    assert "0 = No; 1 = Don't know; 2 = Yes" in text and "0 = No; 1 = Safe enough; 2 = Yes" in text


def test_the_export_is_deterministic_and_reads_into_pandas(db, written, tmp_path):
    a = export(db, tmp_path / "a")
    b = export(db, tmp_path / "b")
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].read_bytes() == b[name].read_bytes(), name
    trials = pd.read_csv(a["trials"])
    assert trials["practice"].dtype == bool and trials["simulated"].dtype == bool
    assert trials["road_length_m"].dtype == float and trials["trial_index"].dtype == "int64"
    assert trials["q1"].isin(["No", "Don't know", "Yes"]).all()
    assert len(trials[~trials["practice"]]) == 18
    ticks = pd.read_csv(a["ticks"], keep_default_na=True)
    assert ticks["collision"].dtype == bool and len(ticks) == sum(len(t["ticks"]) for t in written["trials"])
    assert not list(tmp_path.glob("a/.*.part"))  # no half-written file left behind


def test_an_export_can_be_limited_to_one_study(db, protocol, written, tmp_path):
    other = write_participant(db, protocol, seed=99, simulated=True)
    files = export(db.url, tmp_path / "one", study_id=other["study_id"])
    book = codebook_columns(files["codebook"])
    parts = read_table(tmp_path / "one", "participants", book)
    assert [r["participant_id"] for r in parts] == [other["participant"].public_id]
    assert parts[0]["simulated"] is True
    assert {r["study_id"] for r in read_table(tmp_path / "one", "trials", book)} == {other["study_id"]}
    studies = read_table(tmp_path / "one", "studies", book)
    with db.session() as s:
        stored = s.get(Study, other["study_id"])
        assert [(r["study_id"], r["protocol_hash"], r["seed"]) for r in studies] == \
            [(stored.id, stored.protocol_hash, 99)]
        assert files[f"protocol_{stored.id}"].read_text().strip() == stored.protocol_json
    everything = export(db, tmp_path / "all")
    assert len(read_table(tmp_path / "all", "participants", codebook_columns(everything["codebook"]))) == 2


def test_aborted_and_unfinished_trials_are_exported_and_flagged(db, protocol, tmp_path):
    with db.session() as s:
        study = q.create_study(s, protocol, seed=5)
        p = q.create_participant(s, study)
        first, second = q.schedule_of(p)[:2]
        aborted = q.start_trial(s, p, first, planner_mode="exact", world="kinematic")
        _, ticks = run_scripted(protocol, first, dawdle=True)
        q.add_ticks(s, aborted.id, ticks[:12])
        q.finish_trial(s, aborted.id, None, outcome="aborted")
        q.start_trial(s, p, second, planner_mode="exact", world="kinematic")  # still running
    files = export(db, tmp_path)
    rows = read_table(tmp_path, "trials", codebook_columns(files["codebook"]))
    assert [(r["trial_index"], r["outcome"], r["human_success"], r["n_ticks"]) for r in rows] == \
        [(0, "aborted", None, 12), (1, None, None, 0)]
    assert rows[0]["duration_s"] == ticks[11].t and rows[1]["ended_at"] is None
    assert rows[0]["q1"] is None and rows[0]["q1_value"] is None


@pytest.mark.skipif(importlib.util.find_spec("pyarrow") is None,
                    reason="pyarrow is optional (the `parquet` extra) and not installed; ticks.parquet needs it")
def test_ticks_parquet_has_the_same_rows_typed(db, written, tmp_path):
    files = export(db, tmp_path)
    book = codebook_columns(files["codebook"])
    frame = pd.read_parquet(files["ticks_parquet"])
    assert list(frame.columns) == [c for c, _, _ in book["ticks"]]
    from_csv = read_table(tmp_path, "ticks", book)
    assert len(frame) == len(from_csv)
    assert frame["collision"].dtype == bool and frame["tick"].dtype == "int64"
    for got, want in zip(frame.to_dict("records"), from_csv, strict=True):
        assert {k: (None if pd.isna(v) or v == "" else v) for k, v in got.items()} == want  # CSV: "" is none


def test_the_export_reads_one_snapshot_while_the_study_runs(db, study_ids):
    from sqlalchemy import func, select

    from server.db.export import _snapshot

    sid, _ = study_ids
    count = select(func.count()).select_from(Participant)
    with _snapshot(db.engine) as conn:
        before = conn.execute(count).scalar()
        with db.session() as s:  # a participant joins in the middle of the export
            q.create_participant(s, s.get(Study, sid))
        assert conn.execute(count).scalar() == before
    with db.session() as s:
        assert s.scalar(count) == before + 1
