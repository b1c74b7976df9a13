"""Calibrating a population to target figures (server/bots/calibrate.py, `merge-study calibrate`): the
targets file's checks, the free parameters' places, the search, and a whole fit through the simulator
on a toy target it can reach exactly (made by the simulator itself from known parameters)."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from server.bots.calibrate import (
    CalibrationError,
    Free,
    Simulator,
    calibrate,
    candidate,
    check_frees,
    distance,
    figure,
    load_targets,
    parse_free,
    parse_targets,
    search,
    start_values,
    targets_from_trials,
)
from server.bots.population import load_population, parse_population
from study_protocol import load_protocol

ROOT = Path(__file__).resolve().parents[2]
PAPER_TARGETS = ROOT / "study_protocol" / "targets" / "paper.toml"
PAPER_POP = ROOT / "study_protocol" / "populations" / "paper.toml"
TEMPLATE = ROOT / "study_protocol" / "populations" / "paper-template.toml"
STAGE1 = ROOT / "study_protocol" / "populations" / "paper-stage1.toml"  # the second stage's template

# a cheap toy: participants who merge at once (scripted) or never (keep); the share of keep drivers
# is the weight being fitted, and sets the human failure rate
TOY = {"name": "toy", "model": [{"name": "merge", "weight": 1.0}, {"name": "keep", "weight": 0.25}]}


def small_protocol():
    """The paper's protocol with 6 trials a participant and a 3-step planner: a cheap simulator for the toy."""
    p = load_protocol()
    return p.model_copy(update={"schedule": p.schedule.model_copy(update={"trials": 6}),
                                "planner": p.planner.model_copy(update={"horizon_steps": 3})})


def small_protocol_file(tmp_path: Path) -> Path:
    folder = tmp_path / "small"
    shutil.copytree(ROOT / "study_protocol" / "protocols" / "paper", folder)
    toml = folder / "protocol.toml"
    text = toml.read_text()
    assert "trials = 18" in text and "horizon_steps = 6" in text
    toml.write_text(text.replace("trials = 18", "trials = 4").replace("horizon_steps = 6", "horizon_steps = 3"))
    return toml


def test_the_paper_targets_are_table_one():
    t = load_targets(PAPER_TARGETS)
    hv = [x.value for x in t.target if x.measure == "human_failure"]
    av = [x.value for x in t.target if x.measure == "robot_failure"]
    assert hv == [0.152, 0.103, 0.075, 0.043, 0.095, 0.083]
    assert av == [0.522, 0.103, 0.075, 0.021, 0.063, 0.067]
    assert [x.alpha for x in t.target[:6]] == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    # the binomial error at the paper's 63 trials per alpha
    assert t.target[0].error(t.trials_per_alpha) == pytest.approx(math.sqrt(0.152 * 0.848 / 63))
    # a rate of 0 still has an error (the floor of p(1-p) at 0.01)
    zero = parse_targets({"name": "z", "target": [{"measure": "human_failure", "alpha": 0, "value": 0.0,
                                                   "trials": 25}]})
    assert zero.target[0].error(None) == pytest.approx(0.02)


@pytest.mark.parametrize("bad, words", [
    ({"measure": "human_failure", "alpha": 0, "value": 1.5, "trials": 10}, "share of trials"),
    ({"measure": "human_merge_s", "alpha": 0, "value": 2.0}, "standard error"),
    ({"measure": "lap_time", "alpha": 0, "value": 0.1, "trials": 10}, "measure"),
    ({"measure": "human_failure", "alpha": 2, "value": 0.1, "trials": 10}, "alpha"),
    ({"measure": "human_failure", "alpha": 0, "value": 0.1}, "give its se or trials"),
])
def test_a_bad_target_is_refused_with_its_place(bad, words):
    with pytest.raises(CalibrationError) as err:
        parse_targets({"name": "t", "target": [{"measure": "robot_failure", "alpha": 0, "value": 0.5,
                                                "trials": 9}, bad]}, "t.toml")
    assert "t.toml" in str(err.value) and words in str(err.value)


def test_a_figure_given_twice_or_nothing_to_fit_is_refused():
    row = {"measure": "human_failure", "alpha": 0.2, "value": 0.1, "trials": 9}
    with pytest.raises(CalibrationError, match="given twice"):
        parse_targets({"name": "t", "target": [row, row]})
    with pytest.raises(CalibrationError, match="held out"):
        parse_targets({"name": "t", "target": [{**row, "fit": False}]})


def test_free_parameters_name_places_in_the_template():
    pop = load_population(TEMPLATE)
    frees = [parse_free("collaborative.delay_s.median=0.1:1"), parse_free("gap.weight=0.1:3"),
             parse_free("gap.noise.high=0.01:0.2")]
    assert start_values(pop, frees) == [0.3, 0.5, 0.05]
    c = candidate(pop, frees, [0.7, 2.0, 0.1])
    comps = {m.name: m for m in c.model}
    assert comps["collaborative"].params["delay_s"].median == 0.7
    assert comps["gap"].weight == 2.0 and comps["gap"].params["noise"].high == 0.1
    assert comps["collaborative"].params["noise"].high == 0.05  # not free: as in the template
    # a fixed value may be set where the template has none
    c2 = candidate(pop, [Free("gap.reflex_ttc_s", 0.5, 2)], [1.5])
    assert {m.name: m for m in c2.model}["gap"].params["reflex_ttc_s"] == 1.5


@pytest.mark.parametrize("text, words", [
    ("collaborative.delay_s.median", "PATH=LOW:HIGH"),
    ("collaborative.delay_s.median=1:0.5", "LOW < HIGH"),
    ("collaborative.delay_s.median=a:b", "PATH=LOW:HIGH"),
])
def test_a_malformed_free_parameter_is_refused(text, words):
    with pytest.raises(CalibrationError, match=words):
        parse_free(text)


@pytest.mark.parametrize("path, words", [
    ("selfish.weight", "no single model"),
    ("collaborative.delay_s", "is a distribution"),
    ("collaborative.delay_s.mode", "not permitted"),  # a field the distribution does not have
    ("collaborative.noise.high.x", "below a single value"),
    ("collaborative.noise.dist", "no field"),
])
def test_a_free_parameter_the_template_lacks_is_refused(path, words):
    with pytest.raises(CalibrationError, match=words):
        check_frees(load_population(TEMPLATE), [Free(path, 0.1, 0.2)])


def test_a_range_the_population_file_would_refuse_is_refused_before_the_fit():
    # a noise's upper end below its lower end (0) cannot be drawn
    with pytest.raises(CalibrationError, match="is refused"):
        check_frees(load_population(TEMPLATE), [Free("collaborative.noise.high", -0.5, 0.2)])


def test_cma_search_finds_the_minimum_of_a_known_function_and_starts_where_told():
    calls = []

    def f(x):
        calls.append(x)
        return (x[0] - 0.3) ** 2 + (x[1] - 4.0) ** 2 / 25

    frees = [Free("a", 0.0, 1.0), Free("b", 0.0, 10.0)]
    best, value, n = search(f, frees, [0.9, 9.0], method="cma", budget=200, seed=1)
    assert calls[0] == [0.9, 9.0]  # the start first
    assert n <= 200 + 10  # the budget (up to the last generation's size)
    assert best[0] == pytest.approx(0.3, abs=0.03) and best[1] == pytest.approx(4.0, abs=0.3)
    assert value == pytest.approx(f(best))
    again = search(f, frees, [0.9, 9.0], method="cma", budget=200, seed=1)
    assert again[0] == best  # seeded: the same search twice


def test_a_small_first_step_refines_around_the_start_and_a_step_outside_the_unit_range_is_refused():
    frees = [Free("a", 0.0, 1.0), Free("b", 0.0, 10.0)]

    def spread(step):
        calls = []
        search(lambda x: calls.append(x) or sum(x), frees, [0.5, 5.0], method="cma", budget=9, seed=3, step=step)
        # the first generation's farthest point from the start, as a share of each range
        return max(max(abs(x[0] - 0.5), abs(x[1] - 5.0) / 10) for x in calls[1:9])

    near, wide = spread(0.02), spread(0.3)
    assert near < 0.1 < wide
    with pytest.raises(CalibrationError, match="--step"):
        search(lambda x: 0.0, frees, [0.5, 5.0], method="cma", budget=4, step=0.0)


def test_grid_search_takes_every_point_and_never_ends_worse_than_its_start():
    frees = [Free("a", 0.0, 1.0)]
    seen = []
    best, value, n = search(lambda x: abs(x[0] - 0.52), frees, [0.5], method="grid", points=5,
                            on_eval=lambda x, d: seen.append(x[0]))
    assert seen == [0.5, 0.0, 0.25, 0.75, 1.0]  # the start, then the grid (0.5 once)
    assert best == [0.5] and value == pytest.approx(0.02) and n == 5


def test_a_toy_target_made_by_known_parameters_is_reached_exactly():
    protocol = small_protocol()
    template = parse_population(TOY)
    truth = candidate(template, [Free("keep.weight", 0.1, 2.0)], [1.0])
    with Simulator(protocol, participants=6, seeds=[5], jobs=1) as sim:
        rows = sim.run(truth)
    targets = targets_from_trials(rows, name="toy", source="the simulator at keep.weight = 1")
    assert {t.measure for t in targets.target} == {"human_failure", "robot_failure", "collision"}
    assert distance(targets, rows)[0] == 0.0
    fit = calibrate(protocol, template, [Free("keep.weight", 0.1, 1.9)], targets, participants=6, seeds=[5],
                    method="grid", points=3, jobs=1)  # the grid 0.1, 1.0, 1.9 holds the truth
    assert fit.start_distance > 0  # the template (0.25) is off the target
    assert fit.distance == 0.0
    for t in targets.target:
        assert fit.figures[t.key] == pytest.approx(t.value)
    assert [h["values"]["keep.weight"] for h in fit.history][0] == 0.25


def test_figures_count_fixed_alpha_trials_of_the_asked_condition():
    rows = [{"alpha": 0.2, "road": 100.0, "human_success": False, "robot_success": True, "collision": False,
             "human_merge_s": None, "robot_merge_s": 2.0},
            {"alpha": 0.2, "road": 200.0, "human_success": True, "robot_success": True, "collision": False,
             "human_merge_s": 3.0, "robot_merge_s": 4.0},
            {"alpha": 0.2, "road": 100.0, "adaptive": True, "human_success": False, "robot_success": False,
             "collision": True, "human_merge_s": None, "robot_merge_s": None}]
    assert figure(rows, "human_failure", 0.2)[:2] == (0.5, 2)
    assert figure(rows, "human_failure", 0.2, 200.0)[:2] == (0.0, 1)
    assert figure(rows, "robot_merge_s", 0.2)[:2] == (3.0, 2)
    assert figure(rows, "collision", 0.4) == (None, 0, None)


def test_the_command_fits_and_writes_a_population_file_with_its_record(tmp_path):
    targets = tmp_path / "targets.toml"
    targets.write_text('name = "toy"\ntrials_per_alpha = 20\n' + "".join(
        f'[[target]]\nmeasure = "human_failure"\nalpha = {a}\nvalue = 0.5\n' for a in (0.0, 0.6)) +
        '[[target]]\nmeasure = "robot_failure"\nalpha = 0.6\nvalue = 0.1\nfit = false\n')
    template = tmp_path / "toy.toml"
    template.write_text('name = "toy"\n[[model]]\nname = "merge"\n[[model]]\nname = "keep"\nweight = 0.2\n')
    out = tmp_path / "fitted.toml"
    cmd = [sys.executable, "-m", "server", "calibrate", "--population", str(template), "--free",
           "keep.weight=0.2:1.8", "--targets", str(targets), "--method", "grid", "--points", "3",
           "--participants", "3", "--seeds", "4", "--check-seeds", "9", "--jobs", "1", "--out", str(out),
           "--protocol", str(small_protocol_file(tmp_path))]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "human_failure (alpha 0.6)" in proc.stdout and "held out" in proc.stdout
    fitted = load_population(out)  # a population file the virtual study takes
    record = tomllib.loads(out.read_text())["calibration"]
    assert record["method"] == "grid" and record["seeds"] == [4] and record["check_seeds"] == [9]
    assert record["targets"]["hash"] == load_targets(targets).hash
    assert record["fitted"]["keep.weight"] in (0.2, 1.0, 1.8)
    assert {m.name: m.weight for m in fitted.model}["keep"] == record["fitted"]["keep.weight"]
    assert record["evaluations"] == 3 and record["distance"] <= record["template_distance"]
    assert record["figures"]["robot_failure (alpha 0.6)"]["fit"] is False
    # the record is not part of what is drawn: the hash is the population's own
    assert fitted.hash == parse_population({k: v for k, v in tomllib.loads(out.read_text()).items()
                                            if k != "calibration"}).hash


@pytest.mark.parametrize("args, words", [
    (["--free", "keep.weight=0.2:1.8"], "--population"),
    (["--population", "{pop}"], "--free"),
    (["--population", "{pop}", "--free", "keep.weight"], "PATH=LOW:HIGH"),
    (["--population", "{pop}", "--free", "keep.weight=0.2:1", "--method", "annealing"], "cma or grid"),
    (["--population", "{pop}", "--free", "keep.weight=0.2:1", "--seeds", "1", "--check-seeds", "1"],
     "does not use"),
    (["--population", "{pop}", "--free", "keep.weight=0.2:1", "--targets", "{pop}"], "target"),
    (["--from-db", "sqlite:///nowhere.sqlite"], "--study-id"),
    (["--from-db", "sqlite:///nowhere.sqlite", "--study-id", "1"], "no database file"),
    (["--from-db", "sqlite:///x.sqlite", "--study-id", "1", "--population", "{pop}"], "drop --population"),
])
def test_bad_command_lines_are_refused_with_a_reason(tmp_path, args, words):
    pop = tmp_path / "toy.toml"
    pop.write_text('name = "toy"\n[[model]]\nname = "merge"\n[[model]]\nname = "keep"\n')
    args = [a.replace("{pop}", str(pop)) for a in args]
    proc = subprocess.run([sys.executable, "-m", "server", "calibrate", *args], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert words in proc.stderr and "Traceback" not in proc.stderr


def test_the_shipped_paper_population_is_fitted_and_says_so():
    pop = load_population(PAPER_POP)
    record = tomllib.loads(PAPER_POP.read_text())["calibration"]
    assert record["targets"]["hash"] == load_targets(PAPER_TARGETS).hash
    assert record["template"]["hash"] == load_population(STAGE1).hash
    assert set(record["check_seeds"]).isdisjoint(record["seeds"])
    # the file is its template with the fitted values in their places, nothing else changed
    assert candidate(load_population(STAGE1), [Free(p, -1e9, 1e9) for p in record["fitted"]],
                     list(record["fitted"].values())).hash == pop.hash
    # and that template is the first stage's fit, from the shipped template, and says so
    first = tomllib.loads(STAGE1.read_text())["calibration"]
    assert first["template"]["hash"] == load_population(TEMPLATE).hash
    assert first["targets"]["hash"] == record["targets"]["hash"]
    targets = load_targets(PAPER_TARGETS)
    assert set(record["figures"]) == {t.key for t in targets.target}  # every figure beside its target
    assert all(0 <= f["fitted"] <= 1 and 0 <= f["check"] <= 1 for f in record["figures"].values())
