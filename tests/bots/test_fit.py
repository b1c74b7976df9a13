"""Fitting the collaborative driver model to a participant's own drives (server/bots/fit.py): exact on
a noiseless driver, recovery of known parameters over 30 simulated participants, the population built
from the fits, and `merge-study calibrate --from-db` on a stored study."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from server.bots.drivers import delay_steps, make_driver
from server.bots.fit import ParticipantFit, fit_participant, population_from_fits, track_of_ticks
from server.bots.population import load_population, parse_population
from server.bots.virtual import play_trial, sub_seed
from server.planning import make_robot
from server.sim.model import TaskModel
from server.sim.worlds import make_world
from study_protocol import load_protocol
from study_protocol.schedule import schedule_for

# where the known participants come from: alpha_H over [0, 1], delays 0.1-0.9 s, noise up to 8 %
KNOWN = parse_population({"name": "known", "model": [{"name": "collaborative", "params": {
    "selfishness": {"dist": "uniform", "low": 0.0, "high": 1.0},
    "delay_s": {"dist": "uniform", "low": 0.1, "high": 0.9},
    "noise": {"dist": "uniform", "low": 0.0, "high": 0.08}}}]})


def _protocol(trials: int):
    p = load_protocol()
    return p.model_copy(update={"schedule": p.schedule.model_copy(update={"trials": trials})})


def _drives(protocol, params: dict, key: str, seed: int = 11):
    """A simulated participant's drives with these parameters (reflex on), as the fit reads them."""
    model = TaskModel.from_protocol(protocol)
    tracks = []
    with make_world("kinematic", model, protocol) as world:
        for spec in schedule_for(protocol, seed, key):
            human = make_driver("collaborative", protocol, reflex=True, **params)
            _, ticks = play_trial(protocol, model, spec, world, human, make_robot(protocol, spec.alpha))
            tracks.append(track_of_ticks(ticks, spec.road_length_m, spec.human_goal, spec.robot_goal))
    return tracks


@pytest.mark.parametrize("selfishness, delay_s", [(0.8, 0.3), (0.4, 0.7), (0.1, 0.0)])
def test_a_noiseless_driver_is_explained_at_every_tick_by_its_own_parameters(selfishness, delay_s):
    protocol = _protocol(5)
    fit = fit_participant(protocol, _drives(protocol, {"selfishness": selfishness, "delay_s": delay_s}, "exact"))
    dt = TaskModel.from_protocol(protocol).dt
    assert fit.noise == 0.0 and fit.matched == 1.0 and fit.log_likelihood == 0.0
    assert fit.delay_s == pytest.approx(delay_steps(delay_s, dt) * dt)
    lo, hi = fit.selfishness_range
    assert lo - 1e-9 <= selfishness <= hi + 1e-9  # the truth is among the best grid values
    assert fit.actions > 50


def test_known_parameters_are_recovered_for_most_of_30_participants():
    protocol = _protocol(6)
    errors = []
    for k in range(30):
        _, params = KNOWN.draw(2026, k)
        params = {n: params[n] for n in ("selfishness", "delay_s", "noise")}
        fit = fit_participant(protocol, _drives(protocol, params, f"recover-{k}", seed=sub_seed(7, k) % 1000))
        errors.append((abs(fit.selfishness - params["selfishness"]), abs(fit.delay_s - params["delay_s"]),
                       abs(fit.noise - params["noise"])))
    e = np.array(errors)
    both = (e[:, 0] <= 0.15) & (e[:, 1] <= 0.15)
    assert both.mean() >= 0.8, e.round(3).tolist()
    assert np.median(e[:, 2]) <= 0.03  # the noise too, roughly


def test_the_population_is_distributed_as_the_estimates_are():
    rng = np.random.default_rng(0)
    s = rng.beta(2, 5, 200)
    fits = [ParticipantFit(str(i), float(s[i]), (float(s[i]), float(s[i])), d, e, 0.0, 100, 1.0)
            for i, (d, e) in enumerate(zip(rng.choice([0.2, 0.4, 0.6], 200), rng.uniform(0, 0.1, 200),
                                           strict=True))]
    data = population_from_fits(fits, name="f", description="test", dt=0.2)
    pop = parse_population(data)  # a population file the virtual study takes
    params = data["model"][0]["params"]
    b = params["selfishness"]
    assert b["dist"] == "beta" and b["a"] / (b["a"] + b["b"]) == pytest.approx(s.mean(), abs=1e-3)
    assert params["delay_s"]["dist"] == "lognormal" and params["delay_s"]["median"] == pytest.approx(0.4)
    draws = np.array([pop.draw(1, k)[1]["selfishness"] for k in range(3000)])
    assert draws.mean() == pytest.approx(s.mean(), abs=0.02) and draws.std() == pytest.approx(s.std(), abs=0.02)
    # participants who do not vary give a fixed value
    same = [ParticipantFit(str(i), 0.5, (0.5, 0.5), 0.4, 0.0, 0.0, 10, 1.0) for i in range(5)]
    fixed = population_from_fits(same, name="f", description="", dt=0.2)["model"][0]["params"]
    assert fixed["selfishness"] == 0.5 and fixed["delay_s"] == pytest.approx(0.4) and fixed["noise"] == 0.0


def test_calibrate_from_db_fits_each_stored_participant_to_themself(tmp_path):
    db = tmp_path / "study.sqlite"
    pop = tmp_path / "known.toml"
    pop.write_text('name = "known"\n[[model]]\nname = "collaborative"\n[model.params]\n'
                   'selfishness = { dist = "uniform", low = 0.0, high = 1.0 }\ndelay_s = 0.3\nnoise = 0.02\n')
    url = f"sqlite:///{db}"
    run = subprocess.run([sys.executable, "-m", "server", "virtual-study", "--db", url, "--participants", "3",
                          "--population", str(pop), "--world", "kinematic", "--jobs", "1", "--seed", "5"],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    cmd = [sys.executable, "-m", "server", "calibrate", "--from-db", url, "--study-id", "1"]
    refused = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert refused.returncode == 2 and "--include-simulated" in refused.stderr  # only simulated participants
    out = tmp_path / "fitted.toml"
    proc = subprocess.run(cmd + ["--include-simulated", "--jobs", "2", "--out", str(out), "--check-seeds", "3",
                                 "--participants", "2"], capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    fitted = load_population(out)
    record = tomllib.loads(out.read_text())["calibration"]
    assert record["method"] == "likelihood per participant" and len(record["participants"]) == 3
    assert fitted.model[0].name == "collaborative"
    # each participant's recorded parameters (human_params) against its fit
    from sqlalchemy import select

    from server.db import Database
    from server.db.models import Participant
    database = Database(url)
    with database.session() as s:
        truth = {p.public_id: json.loads(p.human_params) for p in s.scalars(select(Participant))}
    database.dispose()
    for row in record["participants"]:
        known = truth[row["participant"]]
        assert abs(row["delay_s"] - 0.4) < 1e-9  # 0.3 s is 2 steps of 0.2 s
        assert row["selfishness_low"] - 0.15 <= known["selfishness"] <= row["selfishness_high"] + 0.15
    assert len(record["check"]) == 6 and "study_human_failure" in record["check"][0]
