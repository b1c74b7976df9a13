"""A stored trial replays bit for bit from SQLite and from a real PostgreSQL server alike: the stored
doubles read back exactly, and the tie-break generator state of a budget-cut paper-mode call (JSON
text holding 128-bit integers) survives the round trip."""

from __future__ import annotations

from sqlalchemy import select, update

from server.db.models import Tick
from server.runtime.headless import simulate_one
from server.runtime.replay import load_stored, replay


def test_a_trial_replays_identically_from_either_backend(db, db_url, protocol):
    summary = simulate_one(protocol, world="kinematic", road=100.0, alpha=0.4, seed=12, human="merge", db_url=db_url)
    report = replay(load_stored(db, summary["trial_id"]))
    assert report.identical and report.ticks_compared == summary["ticks"], report.text()
    with db.session() as s:  # the smallest change of a double is seen
        k = summary["ticks"] - 2
        row = s.scalars(select(Tick).where(Tick.trial_id == summary["trial_id"], Tick.tick == k)).one()
        import math

        s.execute(update(Tick).where(Tick.trial_id == summary["trial_id"], Tick.tick == k)
                  .values(robot_y=math.nextafter(row.robot_y, math.inf)))
    report = replay(load_stored(db, summary["trial_id"]))
    assert not report.identical and report.difference.tick == k
    assert [f for f, *_ in report.difference.fields] == ["robot_y"]


def test_a_budget_cut_paper_mode_trial_replays_from_either_backend(db, db_url, protocol):
    p = protocol.model_copy(update={"planner": protocol.planner.model_copy(update={"mode": "paper",
                                                                                   "budget_s": 0.0002})})
    p = p.model_copy(update={"trial": p.trial.model_copy(update={"time_cap_s": 2.0})})
    summary = simulate_one(p, world="kinematic", road=100.0, alpha=0.6, seed=8, human="gap", db_url=db_url)
    stored = load_stored(db, summary["trial_id"])
    assert stored.planner_budget_s == 0.0002 and stored.planner_mode == "paper"
    cut = [k["tick"] for k in stored.ticks if k["planner_replayable"] is False]
    assert cut  # a budget far below what the search needs: calls stop at their deadline
    assert all(k["tiebreak_state"] for k in stored.ticks if k["planner_replayable"] is False)
    assert all(k["tiebreak_state"] is None for k in stored.ticks if k["planner_replayable"])
    report = replay(stored)  # the stored action driven there, reported; every other tick checked
    assert report.identical and report.not_replayable == cut, report.text()
    assert f"{len(cut)} tick(s) not replayable" in report.text()


def test_the_export_carries_a_cut_calls_tiebreak_state(db, db_url, protocol, tmp_path):
    import csv

    from server.db.export import export

    p = protocol.model_copy(update={"planner": protocol.planner.model_copy(update={"mode": "paper",
                                                                                   "budget_s": 0.0002})})
    p = p.model_copy(update={"trial": p.trial.model_copy(update={"time_cap_s": 2.0})})
    summary = simulate_one(p, world="kinematic", road=100.0, alpha=0.6, seed=9, human="gap", db_url=db_url)
    stored = {k["tick"]: k for k in load_stored(db, summary["trial_id"]).ticks}
    files = export(db, tmp_path / "out")
    with open(files["ticks"], newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["trial_id"]) == summary["trial_id"]]
    assert len(rows) == len(stored)
    cut = [r for r in rows if r["planner_replayable"] == "False"]
    assert cut, "no call stopped at its budget: nothing to check"
    for r in rows:
        assert r["planner_tiebreak_state"] == (stored[int(r["tick"])]["tiebreak_state"] or "")
