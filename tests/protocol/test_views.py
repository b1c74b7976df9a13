"""The view as a protocol factor: [view] validation, the schedule's balance of the view (within a
participant, and over participants in join order for a design between participants) on any seed, and
the paper's schedules left exactly as they were."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from study_protocol import load_protocol, schedule_for
from study_protocol.schedule import between_view
from study_protocol.schema import View

VIEWS_PROTOCOL = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols" / "views" / "protocol.toml"
BOTH = ["top-down", "first-person"]


def _with_view(protocol, design: str, views: list[str], **schedule):
    return protocol.model_copy(update={
        "view": View(design=design, views=views),
        "schedule": protocol.schedule.model_copy(update=schedule),
    })


def test_the_paper_is_top_down_and_the_shipped_example_crosses_the_views(protocol):
    assert protocol.view.design == "fixed" and protocol.view.views == ["top-down"]
    assert {t.view for t in schedule_for(protocol, 1, "p")} == {"top-down"}
    example = load_protocol(VIEWS_PROTOCOL)
    assert example.view.design == "within" and example.view.views == BOTH
    sched = schedule_for(example, 3, "someone")
    analysed = [t for t in sched if not t.practice]
    # 24 trials = the 12 conditions once in each view
    assert Counter((t.view, t.condition.key) for t in analysed) == {
        (v, c.key): 1 for v in BOTH for c in example.conditions.all()}
    assert sorted(t.view for t in sched if t.practice) == sorted(BOTH)


@pytest.mark.parametrize("design, views, message", [
    ("fixed", BOTH, "exactly one view"),
    ("within", ["first-person"], "needs two views"),
    ("between", ["top-down"], "needs two views"),
    ("within", ["top-down", "top-down"], "repeat"),
])
def test_a_view_design_that_cannot_work_is_refused(design, views, message):
    with pytest.raises(ValidationError, match=message):
        View(design=design, views=views)
    with pytest.raises(ValidationError):
        View(design="fixed", views=["bird's eye"])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), key=st.text("0123456789abcdef", min_size=1, max_size=32),
       trials=st.integers(1, 60), assignment=st.sampled_from(["uniform", "balanced"]))
def test_within_participants_the_views_are_balanced(protocol, seed, key, trials, assignment):
    p = _with_view(protocol, "within", BOTH, trials=trials, assignment=assignment)
    sched = schedule_for(p, seed, key)
    analysed = [t for t in sched if not t.practice]
    counts = Counter(t.view for t in analysed)
    assert len(analysed) == trials and max(counts.values()) - min(counts.get(v, 0) for v in BOTH) <= 1
    if assignment == "balanced":
        # the conditions balanced within each view too
        for v in BOTH:
            per_cond = Counter(t.condition.key for t in analysed if t.view == v)
            n_cells = len(p.conditions.all())
            assert max(per_cond.values(), default=0) - min(per_cond.get(c.key, 0) for c in p.conditions.all()) <= 1
            assert sum(per_cond.values()) == counts[v] and len(per_cond) == min(n_cells, counts[v])
    # regenerated alike, and the conditions and start states are those of the fixed design
    assert schedule_for(p, seed, key) == sched
    if assignment == "uniform":
        plain = schedule_for(_with_view(protocol, "fixed", ["top-down"], trials=trials, assignment=assignment),
                             seed, key)
        assert [(t.condition, t.seed, t.human_lane, t.robot_speed_mps) for t in plain] == \
               [(t.condition, t.seed, t.human_lane, t.robot_speed_mps) for t in sched]


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 41))
def test_between_participants_the_views_are_balanced_in_join_order(protocol, seed, n):
    p = _with_view(protocol, "between", BOTH)
    drawn = [between_view(p, seed, i) for i in range(n)]
    counts = Counter(drawn)
    assert max(counts.values()) - min(counts.get(v, 0) for v in BOTH) <= 1
    # every whole block of two holds each view once
    for b in range(n // 2):
        assert sorted(drawn[2 * b:2 * b + 2]) == sorted(BOTH)
    # and a participant's trials are all in their view
    for i, v in enumerate(drawn[:3]):
        assert {t.view for t in schedule_for(p, seed, f"k{i}", participant_view=v)} == {v}


def test_between_view_orders_differ_between_seeds(protocol):
    p = _with_view(protocol, "between", BOTH)
    orders = {tuple(between_view(p, seed, i) for i in range(20)) for seed in range(10)}
    assert len(orders) > 1  # drawn, not a fixed alternation


def test_a_stored_view_that_the_protocol_does_not_have_is_refused(protocol):
    p = _with_view(protocol, "between", BOTH)
    with pytest.raises(ValueError, match="not one of"):
        schedule_for(p, 1, "k", participant_view="helicopter")
    with pytest.raises(ValueError, match="negative"):
        between_view(p, 1, -1)
