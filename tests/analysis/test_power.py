"""Power by simulation (analysis/power.py, `merge-study power`): replicates drawn from a pool of
simulated participants, the report's own tests run on each; no effect gives about the nominal rate of
false positives, the paper's large effect is found, the figures are reproducible."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from analysis.exclusions import apply_exclusions
from analysis.load import load_export
from analysis.power import power, resample
from analysis.results import pooled_stats
from server.bots.virtual import HumanSpec, run_virtual_study
from server.db.export import export
from study_protocol import load_protocol


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    """The analysed trials of 12 simulated `gap` participants (kinematic world)."""
    tmp = tmp_path_factory.mktemp("power")
    url = f"sqlite:///{tmp / 'pool.sqlite'}"
    protocol = load_protocol()
    run_virtual_study(url, protocol, participants=12, human=HumanSpec("gap"), world="kinematic", seed=5, jobs=2)
    export(url, tmp / "export")
    return protocol, apply_exclusions(load_export(tmp / "export"), protocol, include_simulated=True).trials


def test_a_replicate_is_n_participants_of_the_pool_each_its_own(pool):
    _, trials = pool
    rng = np.random.default_rng(0)
    sub = resample(trials, 8, rng)  # no more than the pool: without replacement
    assert sub["participant_id"].str.rsplit("~", n=1).str[0].nunique() == 8
    sample = resample(trials, 20, np.random.default_rng(5))  # more than the pool: with replacement
    ids = sample["participant_id"].unique()
    assert len(ids) == 20  # drawn twice: two participants
    assert sample["participant_id"].str.rsplit("~", n=1).str[0].nunique() <= 12
    for pid in ids:
        own = sample[sample["participant_id"] == pid].drop(columns="participant_id").reset_index(drop=True)
        origin = trials[trials["participant_id"] == pid.rsplit("~", 1)[0]].drop(columns="participant_id")
        assert own.equals(origin.reset_index(drop=True))
    shuffled = resample(trials, 20, np.random.default_rng(5), null=True)  # the same participants
    moved = 0
    for pid in ids:  # the null keeps each participant's alphas per road length, in another order
        a = sample[sample["participant_id"] == pid]
        b = shuffled[shuffled["participant_id"] == pid]
        for road in a["road_length_m"].unique():
            x, y = a.loc[a["road_length_m"] == road, "alpha"], b.loc[b["road_length_m"] == road, "alpha"]
            assert sorted(x) == sorted(y)
            moved += int((x.to_numpy() != y.to_numpy()).any())
    assert moved > 0


def test_no_effect_gives_about_the_nominal_rate_of_false_positives(pool):
    protocol, trials = pool
    result = power(protocol, trials, [8], replicates=120, seed=1, null=True, jobs=2)
    for key in ("robot_merge_anova_alpha", "human_merge_anova_alpha", "robot_merge_ttest_0.6_vs_1.0",
                "human_merge_ttest_0.6_vs_1.0"):
        per = result.tests[key][8]
        assert per["computed"] >= 110, key
        assert per["power"] <= 0.13, (key, per)  # nominal 0.05; 120 replicates
    rates = [result.tests[k][8]["power"] for k in result.tests]
    assert np.median(rates) <= 0.1


def test_the_robots_alpha_effect_is_found_and_more_often_with_more_participants(pool):
    protocol, trials = pool
    full = pooled_stats(protocol, trials)
    assert full["robot_merge_anova_alpha"]["p"] < 1e-3  # the pool itself shows the paper's main effect
    result = power(protocol, trials, [3, 12], replicates=40, seed=2, jobs=2)
    per = result.tests["robot_merge_anova_alpha"]
    assert per[12]["power"] >= 0.8 and per[12]["power"] >= per[3]["power"]
    assert result.smallest_n("robot_merge_anova_alpha") in (3, 12)
    assert 0.0 <= per[3]["ci_low"] <= per[3]["power"] <= per[3]["ci_high"] <= 1.0


def test_the_same_seed_gives_the_same_figures_with_any_number_of_jobs(pool):
    protocol, trials = pool
    one = power(protocol, trials, [4, 6], replicates=6, seed=9, jobs=1).as_dict()
    two = power(protocol, trials, [4, 6], replicates=6, seed=9, jobs=2).as_dict()
    assert one == two
    assert one != power(protocol, trials, [4, 6], replicates=6, seed=10, jobs=1).as_dict()


def test_bad_sizes_and_levels_are_refused(pool):
    protocol, trials = pool
    for kwargs in ({"sizes": [1]}, {"sizes": []}, {"sizes": [4], "replicates": 0}, {"sizes": [4], "level": 1.5}):
        sizes = kwargs.pop("sizes")
        with pytest.raises(ValueError):
            power(protocol, trials, sizes, **kwargs)


def test_the_command_writes_the_table_files_and_plot(tmp_path):
    cmd = [sys.executable, "-m", "server", "power"]
    out = tmp_path / "out"
    proc = subprocess.run(cmd + ["--sizes", "3,5", "--replicates", "4", "--pool", "6", "--human", "gap",
                                 "--jobs", "2", "--seed", "3", "--out", str(out)],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "robot_merge_anova_alpha" in proc.stdout and "smallest N" in proc.stdout
    data = json.loads((out / "power.json").read_text())
    assert data["sizes"] == [3, 5] and data["replicates"] == 4 and data["pool_participants"] == 6
    assert data["human"] == "gap" and data["protocol_hash"]
    assert set(data["tests"]["robot_merge_anova_alpha"]) == {"3", "5"}
    assert (out / "power.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "power.csv").read_text().splitlines()[0] == "test,n,power,ci_low,ci_high,significant,computed"
    # the pool from a stored study: its simulated participants when asked for
    url = f"sqlite:///{tmp_path / 'pilot.sqlite'}"
    run_virtual_study(url, load_protocol(), participants=4, human=HumanSpec("keep"), world="kinematic", seed=1,
                      jobs=2)
    proc = subprocess.run(cmd + ["--db", url, "--study-id", "1", "--include-simulated", "--sizes", "2,4",
                                 "--replicates", "3", "--jobs", "1", "--out", str(tmp_path / "pilot")],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "pilot" / "power.json").read_text())["pool_participants"] == 4
    proc = subprocess.run(cmd + ["--db", url, "--study-id", "1", "--sizes", "2"], capture_output=True, text=True,
                          timeout=600, cwd=tmp_path)  # without the flag the rules leave every participant out
    assert proc.returncode == 2 and "analysed participant" in proc.stderr
    for bad, says in ((["--sizes", "1,x"], "--sizes"), (["--db", "sqlite:///x.sqlite"], "--study-id"),
                      (["--db", "sqlite:///x.sqlite", "--study-id", "1"], "no database file"),
                      (["--level", "2"], "--level"), (["--include-simulated"], "--db")):
        proc = subprocess.run(cmd + bad, capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert proc.returncode == 2 and says in proc.stderr and "Traceback" not in proc.stderr
