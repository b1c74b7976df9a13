"""The criticality measures stored with each trial and the safety layer's proper response with each
tick (migration 0012), on SQLite and PostgreSQL: what the trial's result says is stored and exported;
a trial ended without its result, and trials stored before the measures (backfill), get them from
their stored ticks."""

from __future__ import annotations

import csv
import dataclasses

from sqlalchemy import update

from server.db import queries as q
from server.db.export import export
from server.db.models import Participant, Trial
from server.sim.criticality import MEASURES, criticality
from server.sim.model import TaskModel
from tests.db.scripted import run_scripted

RESPONSES = [None, "speed-away", "brake", "steer-away"]


def _store(db, protocol, n: int = 3, *, with_response: bool = True):
    """n trials of one participant (results and ticks as the runtime stores them); the ticks' planner
    records carry a safety_response, as the robot's controller gives it."""
    with db.session() as s:
        study = q.create_study(s, protocol, seed=99)
        p = q.create_participant(s, study, label="C1")
        pid, specs = p.id, q.schedule_of(p)[:n]
    out = []
    for spec in specs:
        result, ticks = run_scripted(protocol, spec)
        if with_response:
            ticks = [dataclasses.replace(t, planner={**(t.planner or {}), "safety_response": RESPONSES[t.tick % 4]})
                     for t in ticks]
        with db.session() as s:
            trial = q.start_trial(s, s.get(Participant, pid), spec, planner_mode="exact", world="kinematic")
            q.add_ticks(s, trial.id, ticks)
            tid = trial.id
        out.append((tid, result, ticks))
    return out


def _csv(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_the_results_measures_are_stored_and_exported(db, protocol, tmp_path):
    stored = _store(db, protocol)
    for tid, result, _ in stored:
        with db.session() as s:
            q.finish_trial(s, tid, result)
    model = TaskModel.from_protocol(protocol)
    with db.session() as s:
        for tid, result, ticks in stored:
            row = s.get(Trial, tid)
            assert {m: getattr(row, m) for m in MEASURES} == criticality(model, ticks).as_dict() \
                == result.criticality.as_dict()
            assert row.min_lateral_gap_m is not None
            assert [t.safety_response for t in q.ticks_of(s, tid)] == [RESPONSES[k % 4] for k in range(len(ticks))]
    files = export(db, tmp_path / "export")
    trials = {int(r["trial_id"]): r for r in _csv(files["trials"])}
    for tid, result, _ in stored:
        for m in MEASURES:
            value = getattr(result.criticality, m)
            assert trials[tid][m] == ("" if value is None else repr(value))
    ticks = _csv(files["ticks"])
    assert {r["safety_response"] for r in ticks} == {"", "speed-away", "brake", "steer-away"}
    book = files["codebook"].read_text(encoding="utf-8")
    for name in (*MEASURES, "safety_response"):
        assert f"| `{name}` |" in book


def test_an_abort_without_result_gets_the_measures_of_its_stored_ticks(db, protocol):
    [(tid, result, ticks)] = _store(db, protocol, 1, with_response=False)
    with db.session() as s:
        q.finish_trial(s, tid, None, outcome="aborted")
    with db.session() as s:
        row = s.get(Trial, tid)
        assert row.outcome == "aborted"
        assert {m: getattr(row, m) for m in MEASURES} == result.criticality.as_dict()


def test_trials_stored_before_the_measures_are_filled_from_their_ticks(db, protocol):
    stored = _store(db, protocol, 3, with_response=False)
    for tid, result, _ in stored:
        with db.session() as s:
            q.finish_trial(s, tid, result)
    with db.session() as s:  # as a database migrated from 0010 holds them: every measure NULL
        s.execute(update(Trial).values(**dict.fromkeys(MEASURES)))
    with db.session() as s:
        assert q.backfill_criticality(s) == 3
    with db.session() as s:
        assert q.backfill_criticality(s) == 0  # nothing left to fill
        for tid, result, _ in stored:
            row = s.get(Trial, tid)
            assert {m: getattr(row, m) for m in MEASURES} == result.criticality.as_dict()


def test_migrate_fills_in_the_measures_of_older_trials(db, protocol):
    from typer.testing import CliRunner

    import server.cli.db_cmd  # noqa: F401  (registers `migrate`)
    from server.cli import app

    stored = _store(db, protocol, 2, with_response=False)
    for tid, result, _ in stored:
        with db.session() as s:
            q.finish_trial(s, tid, result)
    with db.session() as s:
        s.execute(update(Trial).values(**dict.fromkeys(MEASURES)))
    out = CliRunner().invoke(app, ["migrate", "--db", db.url])
    assert out.exit_code == 0, out.output
    assert "computed from the stored ticks of 2 trial(s)" in out.output
    with db.session() as s:
        for tid, result, _ in stored:
            assert s.get(Trial, tid).min_ttc_s == result.criticality.min_ttc_s
            assert s.get(Trial, tid).min_lateral_gap_m == result.criticality.min_lateral_gap_m
