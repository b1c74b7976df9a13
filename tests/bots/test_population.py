"""Populations of simulated participants (server/bots/population.py): the file's checks, the draws'
distributions and reproducibility, and a virtual study whose participants each drive with their own
draw, recorded with them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from sqlalchemy import select

from server.bots.population import PopulationError, load_population, parse_population
from server.bots.virtual import HumanSpec, play_trial, run_virtual_study
from server.db import Database, queries
from server.db.export import export
from server.db.models import Participant
from server.planning import make_robot
from server.runtime import flow
from server.sim.model import TaskModel
from server.sim.worlds import make_world
from study_protocol import load_protocol

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "study_protocol" / "populations" / "example.toml"


def _pop(params: dict, model: str = "gap", **more) -> dict:
    return {"name": "t", "model": [{"name": model, "params": params, **more}]}


def _draws(pop, name: str, n: int = 4000, seed: int = 3) -> np.ndarray:
    return np.array([pop.draw(seed, k)[1][name] for k in range(n)])


def test_the_shipped_example_loads_and_says_it_is_not_fitted():
    pop = load_population(EXAMPLE)
    assert pop.name == "example" and "ncalibrated" in pop.description
    assert {c.name for c in pop.model} == {"collaborative", "gap", "selfish"}
    assert "NOT fitted" in EXAMPLE.read_text()


def test_a_draw_is_the_participants_own_and_the_same_for_the_same_seed_and_number():
    pop = load_population(EXAMPLE)
    first = [pop.draw(7, k) for k in range(30)]
    assert first == [pop.draw(7, k) for k in range(30)]  # reproducible
    assert [pop.draw(7, k) for k in range(29, -1, -1)] == first[::-1]  # the order of drawing does not matter
    assert len({json.dumps(d, sort_keys=True) for d in first}) == 30  # each participant differs
    assert first != [pop.draw(8, k) for k in range(30)]  # another seed, other participants
    assert all(d[1]["reflex"] is True for d in first)


def test_the_mixture_follows_its_weights():
    pop = parse_population({"name": "t", "model": [{"name": "keep", "weight": 1},
                                                   {"name": "gap", "weight": 3}]})
    models = [pop.draw(0, k)[0] for k in range(4000)]
    share = models.count("gap") / len(models)
    assert abs(share - 0.75) < 3 * np.sqrt(0.75 * 0.25 / 4000)


def test_each_distribution_draws_what_it_says():
    u = _draws(parse_population(_pop({"min_gap_m": {"dist": "uniform", "low": 4.0, "high": 9.0}})), "min_gap_m")
    assert u.min() >= 4.0 and u.max() <= 9.0
    assert stats.kstest(u, stats.uniform(4.0, 5.0).cdf).pvalue > 1e-3

    spec = {"dist": "normal", "mean": 8.0, "sd": 2.0, "low": 6.0, "high": 13.0}
    t = _draws(parse_population(_pop({"min_gap_m": spec})), "min_gap_m")
    assert t.min() >= 6.0 and t.max() <= 13.0  # truncated: redrawn outside the bounds
    truncated = stats.truncnorm((6.0 - 8.0) / 2.0, (13.0 - 8.0) / 2.0, loc=8.0, scale=2.0)
    assert stats.kstest(t, truncated.cdf).pvalue > 1e-3

    ln = _draws(parse_population(_pop({"delay_s": {"dist": "lognormal", "median": 0.3, "sigma": 0.4}})), "delay_s")
    assert ln.min() > 0 and stats.kstest(ln, stats.lognorm(0.4, scale=0.3).cdf).pvalue > 1e-3

    b = _draws(parse_population(_pop({"selfishness": {"dist": "beta", "a": 2.0, "b": 5.0}}, "collaborative")),
               "selfishness")
    assert stats.kstest(b, stats.beta(2.0, 5.0).cdf).pvalue > 1e-3
    scaled = _draws(parse_population(_pop({"signal_s": {"dist": "beta", "a": 2, "b": 2, "low": 1, "high": 3}})),
                    "signal_s")
    assert scaled.min() >= 1 and scaled.max() <= 3 and abs(scaled.mean() - 2.0) < 0.05

    c = _draws(parse_population(_pop({"horizon": {"dist": "choice", "values": [3, 6], "weights": [1, 3]}},
                                     "selfish")), "horizon")
    assert set(c.tolist()) == {3, 6} and abs((c == 6).mean() - 0.75) < 0.03
    fixed = parse_population(_pop({"min_gap_m": 5.5, "reflex": False})).draw(0, 0)
    assert fixed == ("gap", {"min_gap_m": 5.5, "reflex": False})


@pytest.mark.parametrize("data, says", [
    ({"name": "t", "model": [{"name": "nope"}]}, "unknown driver model"),
    (_pop({"selfishness": 0.5}), "no parameter selfishness"),
    (_pop({"delay_s": {"dist": "normal", "mean": 0.3, "sd": 0.1}}), "delay_s"),  # can draw a negative delay
    (_pop({"noise": {"dist": "uniform", "low": 0.0, "high": 2.0}}), "noise = 2.0"),
    (_pop({"horizon": {"dist": "uniform", "low": 2, "high": 6}}, "selfish"), "give a value or a choice"),
    (_pop({"min_gap_m": {"dist": "gamma"}}), "min_gap_m"),
    (_pop({"min_gap_m": {"dist": "uniform", "low": 5, "high": 3}}), "low (5) must be below high (3)"),
    (_pop({"min_gap_m": {"dist": "normal", "mean": 5}}), "sd"),
    (_pop({"min_gap_m": {"dist": "normal", "mean": 5, "sd": -1}}), "sd"),
    (_pop({"min_gap_m": {"dist": "choice", "values": [1, 2], "weights": [0, 0]}}), "weights"),
    (_pop({"min_gap_m": [1, 2]}), "min_gap_m"),
    (_pop({}, weight=0), "weight"),
    ({"name": "t", "model": []}, "model"),
    ({"name": "t", "model": [{"name": "gap"}], "extra": 1}, "extra"),
])
def test_a_population_that_cannot_be_used_is_refused_with_where_and_why(data, says):
    with pytest.raises(PopulationError) as err:
        parse_population(data)
    assert says in str(err.value)


def test_virtual_participants_drive_with_their_own_draw_and_record_it(tmp_path):
    """Each participant's row holds its draw; its trials are the trials of a driver with exactly those
    parameters; a second run into the same study goes on with the next participants' draws."""
    pop = parse_population({"name": "mixed", "model": [
        {"name": "keep", "weight": 1, "params": {"delay_s": {"dist": "uniform", "low": 0.1, "high": 0.9}}},
        {"name": "gap", "weight": 1, "params": {"min_gap_m": {"dist": "uniform", "low": 4.0, "high": 12.0},
                                                "reflex": False}}]})
    protocol = load_protocol()
    url = f"sqlite:///{tmp_path / 'pop.sqlite'}"
    first = run_virtual_study(url, protocol, participants=2, population=pop, world="kinematic", seed=11, jobs=1)
    more = run_virtual_study(url, None, participants=2, population=pop, world="kinematic", seed=11, jobs=2,
                             study_id=first.study_id)
    assert first.population == {"name": "mixed", "hash": pop.hash} and more.study_id == first.study_id
    db = Database(url)
    with db.session() as s:
        people = list(s.scalars(select(Participant).order_by(Participant.id)))
        assert len(people) == 4
        for number, p in enumerate(people):
            model, params = pop.draw(11, number)
            assert json.loads(p.human_params) == {"model": model, **params}
            assert p.label == f"virtual:{model}" and p.simulated and p.step == "debrief"  # every trial driven
        # the first analysed trial of one participant of each model, played again with its drawn driver
        model_of = TaskModel.from_protocol(protocol)
        for model_name in {"keep", "gap"}:
            p = next(p for p in people if p.label == f"virtual:{model_name}")
            recorded = json.loads(p.human_params)
            human = HumanSpec(recorded.pop("model"), recorded).make(protocol)
            trial = next(t for t in queries.trials_of(s, p) if not t.practice)
            spec = flow.schedule(p)[trial.index]
            world = make_world("kinematic", model_of, protocol)
            robot = make_robot(protocol, spec.alpha, adaptive=spec.condition.adaptive)
            result, ticks = play_trial(protocol, model_of, spec, world, human, robot)
            world.close()
            stored = queries.ticks_of(s, trial.id)
            assert [(k.human_y, k.human_x, k.human_action) for k in stored] == \
                [(k.human.y if k.human else None, k.human.x if k.human else None, k.human_action) for k in ticks]
            assert trial.outcome == result.outcome
    out = tmp_path / "export"
    export(db, out)
    db.dispose()
    rows = (out / "participants.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "human_params" in header and sum('""model""' in r for r in rows[1:]) == 4
    assert "| `human_params` |" in (out / "codebook.md").read_text()


def test_the_command_takes_a_population_file_and_refuses_a_bad_one_cleanly(tmp_path):
    url = f"sqlite:///{tmp_path / 'cli.sqlite'}"
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[[model]]\nname = "gap"\n[model.params]\n'
                   'noise = { dist = "uniform", low = 0, high = 3 }\n')
    cmd = [sys.executable, "-m", "server", "virtual-study", "--participants", "1", "--world", "kinematic",
           "--db", url, "--no-progress"]
    proc = subprocess.run(cmd + ["--population", str(bad)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and "noise" in proc.stderr and "Traceback" not in proc.stderr
    proc = subprocess.run(cmd + ["--population", str(EXAMPLE), "--human", "gap", "--delay-s", "0.5"],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and "drop --human, --delay-s" in proc.stderr
    proc = subprocess.run(cmd + ["--population", str(tmp_path / "missing.toml")], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 2 and "cannot be read" in proc.stderr
    assert not (tmp_path / "cli.sqlite").exists()  # refused before the database was touched
    good = tmp_path / "keep.toml"
    good.write_text('name = "k"\n[[model]]\nname = "keep"\n[model.params]\n'
                    'delay_s = { dist = "uniform", low = 0.1, high = 0.5 }\n')
    proc = subprocess.run(cmd + ["--population", str(good), "--seed", "4"], capture_output=True, text=True,
                          timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["population"]["name"] == "k" and summary["participant_models"] == ["keep"]
    db = Database(url)
    with db.session() as s:
        (p,) = s.scalars(select(Participant))
        assert json.loads(p.human_params) == {"model": "keep", **load_population(good).draw(4, 0)[1]}
    db.dispose()
