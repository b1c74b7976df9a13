"""The protocol file: the paper's defaults load; malformed files fail with the field and the file."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from study_protocol import DEFAULT_PROTOCOL_PATH, ProtocolError, load_protocol, protocol_hash, schedule_for
from study_protocol.loader import protocol_from_json, protocol_json


def test_the_paper_protocol(protocol):
    assert protocol.conditions.road_lengths_m == [100.0, 200.0]
    assert protocol.conditions.alphas == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert len(protocol.conditions.all()) == 12
    assert protocol.schedule.trials == 18 and protocol.schedule.practice_trials == 1
    assert protocol.planner.horizon_steps == 6 and protocol.planner.step_s == 1.0
    assert protocol.planner.budget_s == 0.2 and protocol.sim_steps_per_planner_step == 5
    q1, q2 = protocol.questionnaire
    assert q1.text == "Was the other car considerate of your goals?"
    assert [o.label for o in q1.options] == ["No", "Don't know", "Yes"]
    assert q2.text == "Did the other car drive safely?"
    assert [o.label for o in q2.options] == ["No", "Safe enough", "Yes"]
    assert "considerate" in q1.help.lower()
    assert set(protocol.text_content) == {"consent", "instructions", "debrief", "screened_out"}
    assert all(len(t) > 100 for t in protocol.text_content.values())


def test_protocol_round_trips_through_its_stored_json(protocol):
    again = protocol_from_json(protocol_json(protocol))
    assert again == protocol and protocol_hash(again) == protocol_hash(protocol)


def _copy(tmp_path: Path, replace: tuple[str, str] | None = None, drop_line: str | None = None) -> Path:
    folder = tmp_path / "proto"
    shutil.copytree(DEFAULT_PROTOCOL_PATH.parent, folder)
    path = folder / "protocol.toml"
    text = path.read_text()
    if replace:
        assert replace[0] in text
        text = text.replace(replace[0], replace[1], 1)
    if drop_line:
        lines = [ln for ln in text.splitlines() if not ln.startswith(drop_line)]
        text = "\n".join(lines)
    path.write_text(text)
    return path


def test_wrong_type_names_field_and_file(tmp_path):
    path = _copy(tmp_path, ("lane_width_m = 4.0", 'lane_width_m = "wide"'))
    with pytest.raises(ProtocolError) as err:
        load_protocol(path)
    assert str(path) in str(err.value) and "road.lane_width_m" in str(err.value)


def test_missing_field_names_field_and_file(tmp_path):
    path = _copy(tmp_path, drop_line="name = ")
    with pytest.raises(ProtocolError) as err:
        load_protocol(path)
    assert str(path) in str(err.value) and "study.name" in str(err.value)
    assert "Field required" in str(err.value)


@pytest.mark.parametrize("line,new,field", [
    ("alphas = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]", "alphas = [0.0, 0.2, 1.5]", "conditions.alphas"),
    ("road_lengths_m = [100.0, 200.0]", "road_lengths_m = [100.0, -50.0]", "conditions.road_lengths_m"),
    ("practice_condition = { road_length_m = 200.0, alpha = 0.6 }",
     "practice_condition = { road_length_m = 300.0, alpha = 0.6 }", "practice_condition.road_length_m"),
    ('assignment = "uniform"', 'assignment = "latin"', "schedule.assignment"),
])
def test_unknown_condition_values_are_refused(tmp_path, line, new, field):
    path = _copy(tmp_path, (line, new))
    with pytest.raises(ProtocolError) as err:
        load_protocol(path)
    assert field in str(err.value) and str(path) in str(err.value)


def test_misspelt_key_is_refused(tmp_path):
    path = _copy(tmp_path, ("gamma = 0.3", "gama = 0.3"))
    with pytest.raises(ProtocolError, match="reward.gama"):
        load_protocol(path)


def test_not_toml_and_missing_texts(tmp_path):
    path = _copy(tmp_path, ("[road]", "[road"))
    with pytest.raises(ProtocolError, match="not valid TOML"):
        load_protocol(path)
    path = _copy(tmp_path / "b", ('consent = "consent.md"', 'consent = "nope.md"'))
    with pytest.raises(ProtocolError, match="texts.consent"):
        load_protocol(path)


def test_schedule_is_a_pure_function_of_seed_and_participant(protocol):
    a = schedule_for(protocol, 42, "p-1")
    assert a == schedule_for(load_protocol(), 42, "p-1")
    assert a != schedule_for(protocol, 42, "p-2")
    assert a != schedule_for(protocol, 43, "p-1")
    assert len(a) == 19 and a[0].practice and not any(t.practice for t in a[1:])
    assert [t.index for t in a] == list(range(19))
    design = {(c.road_length_m, c.alpha) for c in protocol.conditions.all()}
    for t in a:
        assert (t.road_length_m, t.alpha) in design
        assert {t.human_lane, t.robot_lane} == {0, 1}
        assert t.human_speed_mps == 15.0
        assert 5.0 <= t.robot_speed_mps <= 25.0
        assert t.robot_colour in protocol.start.robot_palette
    assert (a[0].road_length_m, a[0].alpha) == (200.0, 0.6)


def test_uniform_assignment_draws_every_condition_over_many_participants(protocol):
    counts: dict = {}
    for p in range(200):
        for t in schedule_for(protocol, 1, f"p{p}")[1:]:
            counts[(t.road_length_m, t.alpha)] = counts.get((t.road_length_m, t.alpha), 0) + 1
    assert len(counts) == 12
    assert min(counts.values()) > 200 * 18 / 12 * 0.8  # roughly uniform
    lanes = [t.human_lane for p in range(50) for t in schedule_for(protocol, 1, f"p{p}")]
    assert 0.35 < sum(lanes) / len(lanes) < 0.65


def test_balanced_assignment_uses_each_condition_equally(protocol):
    balanced = protocol.model_copy(update={"schedule": protocol.schedule.model_copy(
        update={"assignment": "balanced", "trials": 24})})
    sched = schedule_for(balanced, 5, "p")[1:]
    counts: dict = {}
    for t in sched:
        counts[(t.road_length_m, t.alpha)] = counts.get((t.road_length_m, t.alpha), 0) + 1
    assert sorted(counts.values()) == [2] * 12
    orders = {tuple((t.road_length_m, t.alpha) for t in schedule_for(balanced, 5, f"p{i}")[1:]) for i in range(5)}
    assert len(orders) == 5  # the order is shuffled per participant
    eighteen = protocol.model_copy(update={"schedule": protocol.schedule.model_copy(
        update={"assignment": "balanced"})})
    c18: dict = {}
    for t in schedule_for(eighteen, 5, "p")[1:]:
        c18[(t.road_length_m, t.alpha)] = c18.get((t.road_length_m, t.alpha), 0) + 1
    assert len(c18) == 12 and max(c18.values()) - min(c18.values()) <= 1
