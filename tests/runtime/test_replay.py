"""`merge-study replay`: stored trials re-run bit for bit (from `simulate` and the virtual study, on
both worlds; live bot sessions: tests/integration/test_bots.py); a tampered tick is found at its tick;
the FCD file reads with sumolib. (Paper-mode calls cut by their budget, and both storage backends:
tests/db/test_replay_storage.py.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import sumolib
from sqlalchemy import select, update

from server.bots.virtual import HumanSpec, run_virtual_study
from server.db import Database
from server.db.models import Tick, Trial
from server.runtime.replay import load_stored, replay
from server.sim.model import TaskModel
from tests.integration.live_server import quick_protocol

REPO = Path(__file__).resolve().parents[2]


def run_cli(*args: str) -> tuple[int, str, str]:
    """The `merge-study` command in this process (the replay loads libsumo here anyway)."""
    from typer.testing import CliRunner

    from server.cli import _register, app

    _register()
    result = CliRunner().invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def small_protocol(time_cap_s: float = 10.0):
    """The paper's protocol with one analysed trial after the practice trial, short drives."""
    p = quick_protocol(countdown_s=1, time_cap_s=time_cap_s, practice_road_m=100.0, trials=1, alphas=[0.6])
    conditions = p.conditions.model_copy(update={"road_lengths_m": [100.0]})
    start = p.start.model_copy(update={"human_speed_mps": 25.0, "robot_speed_mean_mps": 25.0,
                                       "robot_speed_sd_mps": 1.0, "robot_speed_min_mps": 22.0,
                                       "robot_speed_max_mps": p.dynamics.v_max_mps})
    return p.model_copy(update={"conditions": conditions, "start": start})


def trial_ids(url: str) -> list[int]:
    db = Database(url)
    try:
        with db.session() as s:
            return list(s.scalars(select(Trial.id).where(Trial.outcome.is_not(None)).order_by(Trial.id)))
    finally:
        db.dispose()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """Two `simulate --db` trials, one per world, in one database: {world: trial id}."""
    tmp = tmp_path_factory.mktemp("replay-simulate")
    url = f"sqlite:///{tmp / 'sim.sqlite'}"
    ids = {}
    proc = cli("simulate", "--world", "sumo", "--road", "100", "--alpha", "0.6", "--seed", "3", "--human", "gap",
               "--db", url, cwd=tmp)  # the command itself, in a process of its own
    assert proc.returncode == 0, proc.stderr
    ids["sumo"] = json.loads(proc.stdout)["trial_id"]
    code, out, err = run_cli("simulate", "--world", "kinematic", "--road", "100", "--alpha", "0.6", "--seed", "11",
                             "--human", "collaborative", "--db", url)
    assert code == 0, err
    ids["kinematic"] = json.loads(out)["trial_id"]
    return url, ids, tmp


@pytest.mark.parametrize("world", ["sumo", "kinematic"])
def test_a_simulated_trial_replays_identically(simulated, world):
    url, ids, tmp = simulated
    if world == "sumo":  # the command in a process of its own, as an experimenter runs it
        proc = cli("replay", "--db", url, "--trial", str(ids[world]), cwd=tmp)
        code, out, err = proc.returncode, proc.stdout, proc.stderr
    else:
        code, out, err = run_cli("replay", "--db", url, "--trial", str(ids[world]))
    assert code == 0, out + err
    first, second = out.splitlines()[:2]
    assert first == "identical"
    db = Database(url)
    with db.session() as s:
        n = len(s.scalars(select(Tick).where(Tick.trial_id == ids[world])).all())
        trial = s.get(Trial, ids[world])
        assert trial.world == world and trial.tiebreak_seed == trial.seed + 1 and trial.planner_budget_s is None
    db.dispose()
    assert second == f"trial {ids[world]}, {n} ticks compared, {world} world" and n > 20


def test_a_tampered_tick_is_found_at_its_tick(simulated, tmp_path):
    url, ids, _ = simulated
    copy = tmp_path / "tampered.sqlite"
    copy.write_bytes(Path(url.removeprefix("sqlite:///")).read_bytes())
    turl = f"sqlite:///{copy}"
    db = Database(turl)
    with db.session() as s:
        n = len(s.scalars(select(Tick).where(Tick.trial_id == ids["kinematic"])).all())
        k = n // 2
        s.execute(update(Tick).where(Tick.trial_id == ids["kinematic"], Tick.tick == k)
                  .values(human_v=Tick.human_v + 1e-9))
    db.dispose()
    code, out, _ = run_cli("replay", "--db", turl, "--trial", str(ids["kinematic"]))
    assert code == 1
    assert out.startswith(f"differs at tick {k}: human_v: stored ")
    assert "(by 1e-09)" in out.splitlines()[0] or "(by 1.0000" in out.splitlines()[0]
    # a changed robot action (the planner's output) is found as well, in-process
    db = Database(turl)
    with db.session() as s:
        s.execute(update(Tick).where(Tick.trial_id == ids["kinematic"], Tick.tick == k)
                  .values(human_v=Tick.human_v - 1e-9))
        row = s.scalars(select(Tick).where(Tick.trial_id == ids["kinematic"], Tick.tick == 3)).one()
        other = "decelerate" if row.robot_action != "decelerate" else "accelerate"
        row.robot_action = other
    report = replay(load_stored(db, ids["kinematic"]))
    db.dispose()
    assert not report.identical and report.difference.tick == 3
    assert [f for f, *_ in report.difference.fields] == ["robot_action"]
    assert report.difference.fields[0][1] == other


def test_bad_requests_get_one_line_errors(simulated):
    url, ids, tmp = simulated
    for args, text in ((("--db", url, "--trial", "999999"), "error: no trial with id 999999"),
                       (("--db", url, "--trial", str(ids["sumo"]), "--world", "mars"), "error: --world must be one of"),
                       (("--db", f"sqlite:///{tmp / 'nothing.sqlite'}", "--trial", "1"), "error: no database file")):
        code, out, err = run_cli("replay", *args)
        assert code == 2 and err.startswith(text) and len(err.splitlines()) == 1 and not out


def test_the_fcd_file_reads_with_sumolib(simulated, tmp_path, protocol):
    url, ids, _ = simulated
    out = tmp_path / "trial.fcd.xml"
    code, text, err = run_cli("replay", "--db", url, "--trial", str(ids["sumo"]), "--fcd", str(out))
    assert code == 0 and text.startswith("identical"), text + err
    db = Database(url)
    with db.session() as s:
        ticks = s.scalars(select(Tick).where(Tick.trial_id == ids["sumo"]).order_by(Tick.tick)).all()
    db.dispose()
    steps: dict[float, dict[str, dict]] = {}
    for timestep, vehicle in sumolib.xml.parse_fast_nested(str(out), "timestep", ["time"], "vehicle",
                                                            ["id", "x", "y", "angle", "type", "speed", "pos",
                                                             "lane", "slope"]):
        steps.setdefault(float(timestep.time), {})[vehicle.id] = vehicle
    assert sorted(steps) == [pytest.approx(k.t) for k in ticks]
    half, lanes, w = protocol.car.length_m / 2, protocol.road.lanes, protocol.road.lane_width_m
    for k in ticks:
        cars = steps[min(steps, key=lambda t: abs(t - k.t))]
        for agent in ("human", "robot"):
            y, x, v, lane = (getattr(k, f"{agent}_{c}") for c in ("y", "x", "v", "lane"))
            if y is None:
                assert agent not in cars
                continue
            car = cars[agent]
            assert float(car.x) == pytest.approx(y + half, abs=1e-5)
            assert float(car.y) == pytest.approx(x - lanes * w, abs=1e-5)
            assert float(car.speed) == pytest.approx(v, abs=1e-5)
            assert car.lane == f"road_{lane}" and car.type == "study_car" and float(car.angle) == 90.0
            assert float(car.pos) == pytest.approx(y + half + protocol.road.run_in_m, abs=1e-5)
    # and SUMO's own reader of timestep files walks it the same way
    assert sum(1 for _ in sumolib.output.parse_fast(str(out), "timestep", ["time"])) == len(ticks)


@pytest.mark.parametrize("world", ["kinematic", "sumo"])
def test_the_virtual_studys_trials_replay_identically(tmp_path, world):
    url = f"sqlite:///{tmp_path / 'virtual.sqlite'}"
    run_virtual_study(url, small_protocol(), participants=1, human=HumanSpec("gap"), world=world, seed=4, jobs=1)
    ids = trial_ids(url)
    assert len(ids) == 2
    db = Database(url)
    try:
        for tid in ids:
            report = replay(load_stored(db, tid))
            assert report.identical, report.text()
            assert report.ticks_compared > 10 and report.world == world and not report.not_replayable
    finally:
        db.dispose()


def test_the_replay_process_loads_libsumo_and_never_pyarrow(simulated):
    """The replay runs SUMO in the command's own process, so it must not import pandas or pyarrow
    (libsumo bundles a libarrow of its own: docs/architecture.md)."""
    url, ids, tmp = simulated
    code = ("import sys\nfrom typer.testing import CliRunner\nfrom server.cli import _register, app\n_register()\n"
            f"r = CliRunner().invoke(app, ['replay', '--db', {url!r}, '--trial', '{ids['sumo']}', '--fcd', 'f.xml'])\n"
            "print(r.exit_code, r.stdout.splitlines()[0], 'libsumo' in sys.modules, 'pandas' in sys.modules, "
            "'pyarrow' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp)
    assert proc.stdout.split() == ["0", "identical", "True", "False", "False"], proc.stdout + proc.stderr


def test_an_adaptive_robots_trial_replays_identically(tmp_path):
    """The replay's robot follows the trial's adaptive rule (its alpha set from the estimate), as the
    drive's did."""
    from study_protocol.schema import Adaptive, Protocol

    p = small_protocol()
    conditions = p.conditions.model_copy(update={"adaptive": [Adaptive(rule="complement")]})
    schedule = p.schedule.model_copy(update={"trials": 2, "assignment": "balanced"})
    protocol = Protocol.model_validate(p.model_copy(update={"conditions": conditions, "schedule": schedule})
                                       .model_dump())
    url = f"sqlite:///{tmp_path / 'adaptive.sqlite'}"
    run_virtual_study(url, protocol, participants=1, human=HumanSpec("gap"), world="kinematic", seed=4, jobs=1)
    db = Database(url)
    try:
        with db.session() as s:
            adaptive = list(s.scalars(select(Trial.id).where(Trial.adaptive_rule == "complement",
                                                            Trial.outcome.is_not(None))))
        assert len(adaptive) == 1
        report = replay(load_stored(db, adaptive[0]))
        assert report.identical, report.text()
        assert report.ticks_compared > 10
    finally:
        db.dispose()


# --- every stored input used, every stored output compared (issue 23) ---------------------------
def test_every_stored_column_is_classified():
    """A new column of `trials` or `ticks` must be declared an input, an output or neither before the
    replay can claim to check a trial."""
    from server.runtime import replay as r

    kinds = {r.INPUT, r.OUTPUT, r.RECORD, r.NEITHER}
    assert set(r.TRIAL_COLUMNS) == {c.name for c in Trial.__table__.columns}
    assert set(r.TICK_COLUMNS) == {c.name for c in Tick.__table__.columns}
    assert set(r.TRIAL_COLUMNS.values()) <= kinds and set(r.TICK_COLUMNS.values()) <= kinds
    assert set(r.SPEC_COLUMNS) == {c for c, k in r.TRIAL_COLUMNS.items() if k == r.INPUT} - {
        "planner_mode", "safety", "tiebreak_seed", "planner_budget_s", "world",
        "partner", "partner_left_tick", "left_tick", "drive_trial_id"}  # who drove the other car (issue 29)


@pytest.fixture(scope="module")
def virtual(tmp_path_factory):
    """A virtual study's two trials (kinematic world: driven by recorded keys), and one `simulate`
    trial on SUMO (driven by its recorded actions), in one database file each: (url, ids)."""
    tmp = tmp_path_factory.mktemp("replay-virtual")
    url = f"sqlite:///{tmp / 'virtual.sqlite'}"
    run_virtual_study(url, small_protocol(), participants=1, human=HumanSpec("gap"), world="kinematic", seed=6,
                      jobs=1)
    ids = trial_ids(url)
    assert len(ids) == 2
    return url, ids


def tampered(url: str, tmp_path: Path, sql: str, **params) -> str:
    """A copy of the database with one raw SQL statement applied to it."""
    import sqlite3

    copy = tmp_path / f"tampered-{len(list(tmp_path.iterdir()))}.sqlite"
    copy.write_bytes(Path(url.removeprefix("sqlite:///")).read_bytes())
    conn = sqlite3.connect(copy)
    with conn:
        changed = conn.execute(sql, params).rowcount
    conn.close()
    assert changed == 1, (sql, params)
    return f"sqlite:///{copy}"


def _report(url: str, trial_id: int, world: str | None = None):
    db = Database(url)
    try:
        return replay(load_stored(db, trial_id), world)
    finally:
        db.dispose()


def _rows(url: str, trial_id: int) -> list[dict]:
    db = Database(url)
    try:
        return load_stored(db, trial_id).ticks
    finally:
        db.dispose()


def _changed(value):
    """A stored value changed as little as its type allows."""
    import math

    if isinstance(value, bool):
        return not value
    if isinstance(value, float):
        return math.nextafter(value, math.inf)
    if isinstance(value, int):
        return value + 1
    if isinstance(value, str) and value.startswith("["):  # the posterior, a JSON list
        probs = json.loads(value)
        probs[0] = math.nextafter(probs[0], math.inf)
        return json.dumps(probs)
    return {"stay": "left", "left": "stay"}.get(value, value + "+x")


@pytest.mark.parametrize("column", ["planner_value", "planner_exact", "planner_nodes", "safety_override",
                                    "safety_rejected", "estimate_mean", "estimate", "estimate_updated",
                                    "robot_alpha", "robot_action", "human_action", "human_reward", "robot_v",
                                    "world_collision", "t", "planner_replayable"])
def test_each_tick_output_changed_is_found_by_field(virtual, tmp_path, column):
    url, ids = virtual
    rows = _rows(url, ids[1])
    k = next(r["tick"] for r in rows[3:] if r[column] is not None)
    new = _changed(rows[k][column])
    turl = tampered(url, tmp_path, f"UPDATE ticks SET {column} = :v WHERE trial_id = :t AND tick = :k",
                    v=new, t=ids[1], k=k)
    report = _report(turl, ids[1])
    assert not report.identical and report.difference.tick == k, report.text()
    assert [f for f, *_ in report.difference.fields] == [column], report.text()
    assert report.difference.fields[0][1] == new
    code, out, _ = run_cli("replay", "--db", turl, "--trial", str(ids[1]))
    assert code == 1 and out.startswith(f"differs at tick {k}: {column}: stored ")


def test_changed_keys_drive_the_replay(virtual, tmp_path):
    """The participant's keys are the human's input: keys that map to another (allowed) action change the
    replayed drive at that tick, and a label that is not of held keys is reported."""
    from server.runtime.keys import action_from_keys
    from server.sim.model import CarState

    url, ids = virtual
    rows = _rows(url, ids[1])
    model = TaskModel.from_protocol(small_protocol())
    for k in range(3, len(rows)):
        before, row = rows[k - 1], rows[k]
        if row["human_action"] is None:
            continue
        car = CarState(before["human_y"], before["human_x"], before["human_v"])
        for label in ("up", "down", "left", "right", ""):
            held = {n: n in label.split("+") for n in ("up", "down", "left", "right")}
            action = action_from_keys(**held)
            if action.label != row["human_action"] and model.is_allowed(car, action):
                break
        else:
            continue
        break
    else:
        pytest.fail("no tick where other keys give another allowed action")
    turl = tampered(url, tmp_path, "UPDATE ticks SET keys = :v WHERE trial_id = :t AND tick = :k",
                    v=label, t=ids[1], k=k)
    report = _report(turl, ids[1])
    assert not report.identical and report.difference.tick == k, report.text()
    assert "human_action" in [f for f, *_ in report.difference.fields]
    turl = tampered(url, tmp_path, "UPDATE ticks SET keys = 'up+jump' WHERE trial_id = :t AND tick = :k",
                    t=ids[1], k=k)
    report = _report(turl, ids[1])
    assert report.difference.tick == k and report.difference.fields[0][0] == "keys"


def test_keys_added_to_a_trial_stored_without_keys_are_found(simulated, tmp_path):
    url, ids, _ = simulated
    rows = _rows(url, ids["kinematic"])
    assert not any(r["keys"] for r in rows)  # simulate drives the human's actions, no keys
    k = next(r["tick"] for r in rows[2:] if r["human_action"] not in (None, "stay"))
    turl = tampered(url, tmp_path, "UPDATE ticks SET keys = 'down' WHERE trial_id = :t AND tick = :k",
                    t=ids["kinematic"], k=k)
    assert not _report(turl, ids["kinematic"]).identical


@pytest.mark.parametrize("column", ["seed", "tiebreak_seed", "human_speed_mps", "robot_speed_mps", "robot_colour",
                                    "human_lane", "practice", "view", "road_length_m"])
def test_a_changed_start_draw_is_found(virtual, simulated, tmp_path, column):
    """The start draw is derived from the seeds (the schedule; simulate's draw): a changed seed (or any
    drawn field) is a difference of the trial's record, exit 1, even where nothing else would tell."""
    for url, tid in ((virtual[0], virtual[1][1]), (simulated[0], simulated[1]["sumo"])):
        db = Database(url)
        with db.session() as s:
            old = getattr(s.get(Trial, tid), column)
        db.dispose()
        new = {"robot_colour": "#123456", "view": "first-person", "human_lane": 1 - old if column == "human_lane"
               else None}.get(column) or _changed(old)
        turl = tampered(url, tmp_path, f"UPDATE trials SET {column} = :v WHERE id = :t", v=new, t=tid)
        report = _report(turl, tid)
        assert not report.identical and report.difference.tick is None, report.text()
        assert column in [f for f, *_ in report.difference.fields], report.text()
        code, out, _ = run_cli("replay", "--db", turl, "--trial", str(tid))
        assert code == 1 and out.startswith("differs in the trial's record: ") and f"{column}: stored " in out


@pytest.mark.parametrize("column", ["outcome", "collision", "collision_cause", "human_success", "robot_success",
                                    "human_merge_time_s", "robot_merge_time_s", "human_reward", "robot_reward",
                                    "duration_s"])
def test_a_changed_trial_result_is_found(virtual, tmp_path, column):
    url, ids = virtual
    db = Database(url)
    with db.session() as s:
        trial = s.get(Trial, ids[1])
        old = getattr(trial, column)
        assert trial.outcome != "collision"
    db.dispose()
    new = {"outcome": "timeout" if old != "timeout" else "completed", "collision_cause": "robot"}.get(column)
    if new is None:
        new = 1.5 if old is None else _changed(old)
    turl = tampered(url, tmp_path, f"UPDATE trials SET {column} = :v WHERE id = :t", v=new, t=ids[1])
    report = _report(turl, ids[1])
    assert not report.identical and report.difference.tick is None, report.text()
    assert [f for f, *_ in report.difference.fields] == [column], report.text()


def test_a_cut_call_claimed_in_an_exact_trial_is_found(virtual, tmp_path):
    """Only a budgeted paper-mode call can be driven from the record: an exact trial's tick marked as cut
    (to drive a changed robot action unchecked) is a difference."""
    url, ids = virtual
    k = 5
    turl = tampered(url, tmp_path, "UPDATE ticks SET planner_replayable = 0, robot_action = 'stay' "
                    "WHERE trial_id = :t AND tick = :k", t=ids[1], k=k)
    report = _report(turl, ids[1])
    assert not report.identical and report.difference.tick == k
    assert report.difference.fields[0][0] == "planner_replayable"


def test_the_other_world_is_compared_within_the_stated_tolerance(simulated, tmp_path):
    """A SUMO trial replayed on the kinematic world agrees to rounding (SUMO's floats differ by ~1e-15):
    'identical within 1e-09', exit 0; a change above the tolerance is still found."""
    from server.runtime.replay import CROSS_WORLD_TOLERANCE

    url, ids, _ = simulated
    code, out, err = run_cli("replay", "--db", url, "--trial", str(ids["sumo"]), "--world", "kinematic")
    assert code == 0, out + err
    assert out.splitlines()[0].startswith(f"identical within {CROSS_WORLD_TOLERANCE:g} ")
    report = _report(url, ids["sumo"], "kinematic")
    assert report.identical and 0 < report.largest_deviation <= CROSS_WORLD_TOLERANCE
    # on its own world the same trial is identical bit for bit
    own = _report(url, ids["sumo"])
    assert own.identical and own.tolerance == 0 and own.text().splitlines()[0] == "identical"
    rows = _rows(url, ids["sumo"])
    k = len(rows) // 2
    turl = tampered(url, tmp_path, "UPDATE ticks SET robot_y = robot_y + :d WHERE trial_id = :t AND tick = :k",
                    d=10 * CROSS_WORLD_TOLERANCE, t=ids["sumo"], k=k)
    report = _report(turl, ids["sumo"], "kinematic")
    assert not report.identical and report.difference.tick == k
    assert [f for f, *_ in report.difference.fields] == ["robot_y"]
    assert _report(turl, ids["sumo"], "kinematic").text().startswith(f"differs at tick {k}: robot_y")
