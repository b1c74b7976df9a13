"""The virtual study pairs two simulated humans (issue 29): at a protocol with partners ["robot", "human"],
a simulated participant's human-partner trial drives the other car by a second simulated human drawn for
that trial (from the run's model or population, seeded from the trial's seed), stored as a live pair's
drive is (partner "human", both key streams) and replayed bit for bit; no planner ran for it. Seeded
runs are identical; the robot trials beside them are driven as ever."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import select

from server.bots.participant import Partners, play_pair
from server.bots.population import load_population
from server.bots.virtual import HumanSpec, run_virtual_study
from server.db import Database
from server.db.models import Tick, Trial
from server.runtime.keys import action_from_keys
from server.runtime.replay import load_stored, replay
from server.sim.model import TaskModel
from server.sim.worlds import make_world
from study_protocol.schedule import schedule_for
from study_protocol.schema import Condition
from tests.integration.live_server import quick_protocol
from tests.pairing.helpers import with_partners

HUMAN = HumanSpec("collaborative", {"selfishness": 0.5})
EXAMPLE = Path(__file__).resolve().parents[2] / "study_protocol" / "populations" / "example.toml"
TIMING = {"planner_elapsed_ms", "estimator_ms"}


def _protocol():
    # the protocol's random start speeds: from a symmetric start two copies of one deterministic driver
    # model mirror each other exactly (both hold their lane), as docs/bots.md says
    p = quick_protocol(trials=4, time_cap_s=10.0)
    p = p.model_copy(update={
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [100.0], "alphas": [0.6]}),
        "schedule": p.schedule.model_copy(update={"practice_trials": 0,
                                                  "practice_condition": Condition(road_length_m=100.0, alpha=0.6)}),
    })
    return with_partners(p, partners=("robot", "human"))


def _stored(url: str) -> tuple[list[dict], dict[int, list[dict]]]:
    db = Database(url)
    try:
        with db.session() as s:
            trials = [{c.name: getattr(t, c.key) for c in Trial.__table__.columns}
                      for t in s.scalars(select(Trial).order_by(Trial.id))]
            cols = [c for c in Tick.__table__.columns if c.name not in TIMING]
            ticks = {t["id"]: [dict(zip([c.name for c in cols], r, strict=True)) for r in
                               s.execute(select(*cols).where(Tick.trial_id == t["id"]).order_by(Tick.tick))]
                     for t in trials}
    finally:
        db.dispose()
    return trials, ticks


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("virtual-pairs")
    out = []
    for name in ("one", "two"):
        url = f"sqlite:///{tmp / name}.sqlite"
        result = run_virtual_study(url, _protocol(), participants=2, human=HUMAN, world="kinematic", seed=7, jobs=1)
        out.append((url, result))
    return out


def test_human_partner_trials_are_driven_by_a_simulated_partner_and_stored_as_a_pairs_drive(runs):
    url, result = runs[0]
    trials, ticks = _stored(url)
    assert result.trials == 8 and len(trials) == 8
    pairs = [t for t in trials if t["partner"] == "human"]
    robots = [t for t in trials if t["partner"] == "robot"]
    assert len(pairs) == 4 and len(robots) == 4  # within: 2 + 2 each
    for t in pairs:
        drive = ticks[t["id"]]
        assert drive and [k["tick"] for k in drive] == list(range(len(drive)))
        assert all(k["partner_keys"] is not None for k in drive)  # the partner's keys, every tick
        # no robot planner ran for the partner car: no planner call, no estimate
        assert all(k["planner_value"] is None and k["planner_nodes"] is None and k["estimate"] is None
                   for k in drive)
        # its car moved by its keys, through the server's key rule
        for k in drive[1:]:
            if k["robot_action"] is not None and k["partner_keys"] is not None:
                held = {name: name in k["partner_keys"].split("+") for name in ("up", "down", "left", "right")}
                requested = action_from_keys(**held).label
                assert k["robot_action"] in (requested, "stay"), k  # stay: a move not allowed there
        assert t["partner_participant_id"] is None and t["drive_trial_id"] is None and t["outcome"] is not None
    assert any(k["partner_keys"] for t in pairs for k in ticks[t["id"]])
    for t in robots:
        drive = ticks[t["id"]]
        assert all(k["partner_keys"] is None for k in drive)
        assert any(k["planner_value"] is not None for k in drive)
    # each partner drove toward its own car's goal (the mirrored view): the "robot" car merged
    assert sum(bool(t["robot_success"]) for t in pairs) >= 3, [(t["outcome"], t["robot_success"]) for t in pairs]
    # and a pair's drive replays bit for bit from both key streams
    db = Database(url)
    try:
        for t in pairs:
            report = replay(load_stored(db, t["id"]))
            assert report.identical and report.ticks_compared == len(ticks[t["id"]]), report.text()
            assert "a pair's drive" in report.text()
    finally:
        db.dispose()


def test_seeded_runs_are_identical(runs):
    (url1, r1), (url2, r2) = runs
    t1, k1 = _stored(url1)
    t2, k2 = _stored(url2)
    drop = {"id", "participant_id", "started_at", "ended_at", "node_id", "drive_trial_id"}
    assert [{c: v for c, v in t.items() if c not in drop} for t in t1] == \
        [{c: v for c, v in t.items() if c not in drop} for t in t2]
    assert [[{c: v for c, v in row.items() if c != "trial_id"} for row in k1[t["id"]]] for t in t1] == \
        [[{c: v for c, v in row.items() if c != "trial_id"} for row in k2[t["id"]]] for t in t2]
    assert r1.outcomes == r2.outcomes


def test_the_partner_is_drawn_for_the_trial_and_drives_from_its_own_car():
    """With a population the partner is a draw of it on the trial's partner stream: the same for the
    same trial seed, others for other seeds; with one --human model, that model. The partner drives
    from its own car's point of view (`Trial.observation(ROBOT)`): toward the "robot" car's goal lane."""
    pop = load_population(EXAMPLE)
    assert Partners((HUMAN,)).draw(3) == HUMAN
    assert Partners(population=pop).draw(5) == Partners(population=pop).draw(5)
    assert len({Partners(population=pop).draw(seed).key for seed in range(12)}) > 1
    two = (HUMAN, HumanSpec("gap"))
    assert {Partners(two).draw(seed).key for seed in range(12)} == {h.key for h in two}
    protocol = _protocol()
    model = TaskModel.from_protocol(protocol)
    specs = [s for s in schedule_for(protocol, 7, "key") if s.partner == "human"]
    assert specs
    with make_world("kinematic", model, protocol) as w:
        for spec in specs:
            one, two = HUMAN.make(protocol, model), HUMAN.make(protocol, model)
            result, ticks = play_pair(protocol, model, spec, w, one, two)
            assert ticks[0].partner_keys == "" and all(t.partner_keys is not None for t in ticks)
            assert all(t.planner is None for t in ticks)
            last = [t for t in ticks if t.robot is not None][-1]
            assert result.robot.success and last.robot_lane == spec.robot_goal, result.as_dict()
