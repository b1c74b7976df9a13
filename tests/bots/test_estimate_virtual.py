"""The robot's estimate of the human's selfishness in the virtual study: collaborative simulated humans
of known alpha_H (recorded with each simulated participant) are told apart, and adaptive robots set
their alpha from the estimate at every tick; the export carries both (docs/task_model.md, "The
estimate of the human's selfishness")."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select

from server.bots.virtual import HumanSpec, run_virtual_study
from server.db import Database, queries
from server.db.export import export
from server.db.models import Participant
from study_protocol.schema import Adaptive, Condition

TRUTHS = (0.1, 0.5, 0.9)
AT_S = 5.0  # the estimate is judged after this much driving [s]
PARTICIPANTS = 3  # per alpha_H, 4 trials each


@pytest.fixture(scope="module")
def study(tmp_path_factory, protocol):
    """Three participants per alpha_H, four 200 m trials each (two fixed robots, two adaptive ones), each
    cut at 6 s: the estimate is judged at 5 s. The humans are the collaborative model itself (reflex off:
    docs/task_model.md says why)."""
    p = protocol.model_copy(update={
        "conditions": protocol.conditions.model_copy(update={
            "road_lengths_m": [200.0], "alphas": [0.0, 1.0],
            "adaptive": [Adaptive(rule="complement"), Adaptive(rule="match")]}),
        "schedule": protocol.schedule.model_copy(update={
            "trials": 4, "assignment": "balanced", "practice_trials": 0,
            "practice_condition": Condition(road_length_m=200.0, alpha=0.0)}),
        "trial": protocol.trial.model_copy(update={"time_cap_s": AT_S + 1.0}),
    })
    url = f"sqlite:///{tmp_path_factory.mktemp('estimate') / 'estimate.sqlite'}"
    sid = None
    for alpha in TRUTHS:
        human = HumanSpec("collaborative", {"selfishness": alpha, "reflex": False})
        result = run_virtual_study(url, p if sid is None else None, participants=PARTICIPANTS, human=human,
                                   world="kinematic", seed=4, jobs=2, study_id=sid)
        sid = result.study_id
    return url, sid


def _rows(url: str) -> list[tuple[float, object, list]]:
    db = Database(url)
    out = []
    with db.session() as s:
        for p in s.scalars(select(Participant).order_by(Participant.id)):
            for t in queries.trials_of(s, p):
                out.append((p.human_alpha, t, queries.ticks_of(s, t.id)))
    db.dispose()
    return out


def test_the_estimate_finds_each_humans_selfishness_after_5_s(study):
    url, _ = study
    rows = _rows(url)
    assert sorted({a for a, _, _ in rows}) == list(TRUTHS)  # recorded with each simulated participant
    at_5: dict[float, list[float]] = {a: [] for a in TRUTHS}
    for alpha, _, ticks in rows:
        k = next(k for k in ticks if k.t >= AT_S - 1e-9 or k is ticks[-1])
        assert k.estimate_mean is not None
        at_5[alpha].append(k.estimate_mean)
    for alpha, means in at_5.items():
        assert len(means) == 4 * PARTICIPANTS
        within = np.mean(np.abs(np.array(means) - alpha) <= 0.2)
        assert within >= 0.7, (alpha, np.round(means, 2))
    averages = [np.mean(at_5[a]) for a in TRUTHS]
    assert averages == sorted(averages) and len(set(np.round(averages, 3))) == 3


def test_every_tick_records_a_normalised_posterior_updated_once_per_planner_step(study, protocol):
    url, _ = study
    grid = protocol.estimator.grid
    for _, _, ticks in _rows(url)[:6]:
        robot_ticks = [k for k in ticks if k.robot_action is not None]
        assert robot_ticks
        for k in robot_ticks:
            post = json.loads(k.estimate)
            assert len(post) == len(grid) and sum(post) == pytest.approx(1.0, abs=1e-6)
            assert k.estimate_mean == pytest.approx(float(np.dot(post, grid)), abs=1e-6)
            assert k.estimator_ms is not None and k.estimator_ms >= 0
        both = [k for k in robot_ticks if k.human_action is not None][1:]
        updated = [k.tick for k in both if k.estimate_updated]
        steps = protocol.sim_steps_per_planner_step
        assert updated and all(b - a == steps for a, b in zip(updated, updated[1:], strict=False))


def test_adaptive_robots_plan_with_their_rule_of_the_estimate(study):
    url, _ = study
    rules = set()
    for _, t, ticks in _rows(url):
        if t.adaptive_rule is None:
            assert {k.robot_alpha for k in ticks if k.robot_alpha is not None} == {t.alpha}
            continue
        rules.add(t.adaptive_rule)
        assert t.alpha == pytest.approx(0.5)  # the rule applied to the uniform prior's mean
        planned = [k for k in ticks if k.robot_alpha is not None]
        want = [1 - k.estimate_mean if t.adaptive_rule == "complement" else k.estimate_mean for k in planned]
        assert [k.robot_alpha for k in planned] == pytest.approx(want, abs=1e-6)
        assert len({round(k.robot_alpha, 6) for k in planned}) > 1
    assert rules == {"complement", "match"}


def test_the_export_carries_the_estimate_and_the_truth(study, tmp_path):
    url, sid = study
    out = tmp_path / "export"
    db = Database(url)
    try:
        export(db, out, study_id=sid)
    finally:
        db.dispose()
    import pandas as pd

    people = pd.read_csv(out / "participants.csv")
    assert sorted(people["human_alpha"].unique()) == list(TRUTHS)
    trials = pd.read_csv(out / "trials.csv")
    assert set(trials["adaptive_rule"].dropna()) == {"complement", "match"}
    ticks = pd.read_csv(out / "ticks.csv")
    for col in ("estimate_mean", "estimate", "estimate_updated", "estimator_ms", "robot_alpha"):
        assert ticks[col].notna().any(), col
    book = (out / "codebook.md").read_text() if (out / "codebook.md").exists() else json.dumps(
        json.loads((out / "datapackage.json").read_text()))
    for col in ("estimate_mean", "human_alpha", "adaptive_rule"):
        assert col in book
    # the analysis reads them: estimate against truth, the trajectory, the adaptive levels beside the fixed
    from analysis.estimate import by_level, trajectory, versus_truth
    from analysis.load import export_protocol, load_export

    data = load_export(out)
    vs = versus_truth(data.participants, data.ticks)
    assert list(vs["human_alpha"]) == list(TRUTHS) and (vs["within"] >= 0.7).all()
    assert list(vs["estimate_mean"]) == sorted(vs["estimate_mean"])
    tid = data.trials["trial_id"].iloc[0]
    path = trajectory(data.ticks, tid)
    assert len(path) > 5 and path["t_s"].is_monotonic_increasing and path["estimate_mean"].between(0, 1).all()
    table = by_level(export_protocol(out)[0], data.trials)
    assert list(table["level"]) == [0.0, 1.0, "adaptive-complement", "adaptive-match"]
    assert table["n_trials"].sum() == len(data.trials) and (table["n_trials"] > 0).all()
    # and the report shows them beside the paper's tables
    from analysis.exclusions import apply_exclusions
    from analysis.report import write_report

    protocol = export_protocol(out)[0]
    write_report(apply_exclusions(data, protocol, include_simulated=True), protocol, tmp_path / "report")
    html = next((tmp_path / "report").glob("*.html")).read_text()
    assert "The robot's estimate of the participant's selfishness" in html
    assert "adaptive-complement" in html and "true αH" in html
    assert (tmp_path / "report" / "figures" / "estimate_trajectories.png").stat().st_size > 0
    assert "over a drive" in html

