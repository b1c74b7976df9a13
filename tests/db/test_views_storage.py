"""The view stored and exported (SQLite and PostgreSQL): a participant joining a design with the view
between participants gets their view by join order (balanced), every trial row records the view of its
schedule, and the export's trials.csv / participants.csv and the codebook carry it."""

from __future__ import annotations

from collections import Counter

import pandas as pd

from server.db import queries as q
from server.db.export import export
from server.runtime import flow
from study_protocol.schema import View
from tests.db.scripted import run_scripted
from tests.db.test_round_trip import codebook_columns

BOTH = ["top-down", "first-person"]


def _design(protocol, design: str, views: list[str], trials: int = 4):
    return protocol.model_copy(update={
        "view": View(design=design, views=views),
        "schedule": protocol.schedule.model_copy(update={"trials": trials, "practice_trials": 1}),
    })


def _run_all(s, participant, protocol) -> None:
    """Start and end every trial of the participant's schedule, as the runtime does."""
    for spec in q.schedule_of(participant):
        trial = q.start_trial(s, participant, spec, planner_mode="exact", world="kinematic", safety="viable")
        result, ticks = run_scripted(protocol, spec, dawdle=True)
        q.add_ticks(s, trial.id, ticks[:3])
        q.finish_trial(s, trial.id, result)


def test_views_are_stored_on_participants_and_trials_and_exported(db, protocol, tmp_path):
    between, within = _design(protocol, "between", BOTH), _design(protocol, "within", BOTH)
    with db.session() as s:
        sb = q.create_study(s, between, seed=11, name="between")
        sw = q.create_study(s, within, seed=12, name="within")
        sf = q.create_study(s, protocol, seed=13, name="paper")
        joined = [q.create_participant(s, sb, label=f"b{i}") for i in range(5)]
        pw = q.create_participant(s, sw, label="w")
        pf = q.create_participant(s, sf, label="f")
        for p in joined[:2] + [pw, pf]:
            _run_all(s, p, q.get_protocol(p.study))
        ids = {"between": sb.id, "within": sw.id, "paper": sf.id}
        views_between = [p.view for p in joined]
        trial_views = {p.label: [t.view for t in p.trials] for p in joined[:2] + [pw, pf]}
        schedules = {p.label: [t.view for t in q.schedule_of(p)] for p in joined[:2] + [pw, pf]}

    # between: views by join order in permuted blocks (each pair holds both), every trial in that view
    assert sorted(views_between[:2]) == sorted(BOTH) and sorted(views_between[2:4]) == sorted(BOTH)
    assert max(Counter(views_between).values()) == 3
    for p_view, label in zip(views_between[:2], ["b0", "b1"], strict=True):
        assert set(trial_views[label]) == {p_view}
    # within: both views, as the schedule says; the paper: top-down only, no participant view
    assert trial_views["w"] == schedules["w"] and set(trial_views["w"]) == set(BOTH)
    assert set(trial_views["f"]) == {"top-down"}

    files = export(db, tmp_path / "out")
    trials = pd.read_csv(files["trials"])
    participants = pd.read_csv(files["participants"])
    for label, views in trial_views.items():
        pid = participants.loc[participants.label == label, "participant_id"].item()
        assert trials.loc[trials.participant_id == pid].sort_values("trial_index")["view"].tolist() == views
    by_label = participants.set_index("label")["view"]
    assert [by_label[f"b{i}"] for i in range(5)] == views_between
    assert by_label[["w", "f"]].isna().all()  # no participant view outside a between design

    cols = codebook_columns(files["codebook"])
    assert ("view", "text", "-") in cols["trials"] and ("view", "text", "-") in cols["participants"]
    text = files["codebook"].read_text(encoding="utf-8")
    assert f"### Study {ids['between']}: between" in text
    assert "View: a factor between participants (`participants.view`) (`top-down`, `first-person`" in text
    assert "View: a factor within participants" in text and "View: fixed for the study (`top-down`;" in text


def test_the_participant_state_names_the_views_before_consent(db, protocol):
    within = _design(protocol, "within", BOTH)
    with db.session() as s:
        p = q.create_participant(s, q.create_study(s, within, seed=5))
        state = flow.state(p, lambda text: text)
        paper = flow.state(q.create_participant(s, q.create_study(s, protocol, seed=6)), lambda text: text)
    assert state["step"] == "consent" and sorted(state["views"]) == sorted(BOTH)
    assert state["view"] in BOTH
    assert paper["views"] == ["top-down"] and paper["view"] == "top-down"
