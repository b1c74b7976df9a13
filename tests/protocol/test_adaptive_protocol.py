"""Adaptive conditions in the protocol (study_protocol/schema.py) and the shipped `paper-adaptive`
protocol beside the paper's, which stays as published."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from study_protocol import load_protocol
from study_protocol.loader import ProtocolError
from study_protocol.schedule import schedule_for

ADAPTIVE = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols" / "paper-adaptive" / "protocol.toml"


def test_the_papers_protocol_has_its_12_conditions_and_no_adaptive_one(protocol):
    assert [c.key for c in protocol.conditions.all()] == [
        f"{r:g}m_a{a:g}" for r in (100, 200) for a in (0, 0.2, 0.4, 0.6, 0.8, 1)]
    assert protocol.conditions.adaptive == []


def test_paper_adaptive_adds_adaptive_robots_to_the_papers_12(protocol):
    p = load_protocol(ADAPTIVE)
    keys = [c.key for c in p.conditions.all()]
    assert keys[:6] == [c.key for c in protocol.conditions.all()][:6]
    assert set(c.key for c in protocol.conditions.all()) < set(keys)
    assert sorted(set(keys) - set(c.key for c in protocol.conditions.all())) == [
        "100m_adaptive-complement", "100m_adaptive-match", "200m_adaptive-complement", "200m_adaptive-match"]
    # the same task: roads, dynamics, rewards, planner, questions
    for part in ("road", "car", "dynamics", "reward", "planner", "start", "trial", "questionnaire"):
        assert getattr(p, part) == getattr(protocol, part), part
    assert p.conditions.road_lengths_m == protocol.conditions.road_lengths_m
    assert p.schedule.assignment == protocol.schedule.assignment


def test_adaptive_trials_are_drawn_like_the_others_and_start_from_the_prior_mean():
    p = load_protocol(ADAPTIVE)
    levels: Counter = Counter()
    for key in range(60):
        for spec in schedule_for(p, 5, f"participant-{key}"):
            if spec.practice:
                continue
            levels[spec.level] += 1
            if spec.adaptive is not None:
                assert spec.alpha == pytest.approx(0.5)  # 1 - 0.5 and 0.5: the uniform prior's mean
                assert spec.condition.adaptive.rule == spec.adaptive
    assert set(levels) == set(p.conditions.levels())
    n = sum(levels.values())
    for level, count in levels.items():  # uniform over 16 conditions: each level 2/16 of the trials
        assert abs(count / n - 2 / 16) < 0.03, level


def _write(tmp_path, conditions: str, extra: str = "") -> Path:
    text = ADAPTIVE.read_text()
    start = text.index("\n[conditions]") + 1
    end = text.index("\n[estimator]") + 1
    text = text[:start] + conditions + "\n" + text[end:] + extra
    for md in ADAPTIVE.parent.glob("*.md"):
        (tmp_path / md.name).write_text(md.read_text())
    path = tmp_path / "protocol.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("conditions, message", [
    ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\nadaptive = [{ rule = "mirror" }]', "rule"),
    ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\nadaptive = [{ rule = "fixed" }]', "fixed"),
    ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\nadaptive = [{ rule = "match", alpha = 0.2 }]',
     "fixed"),
    ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\n'
     'adaptive = [{ rule = "match" }, { rule = "match" }]', "repeat"),
])
def test_bad_adaptive_conditions_are_refused_with_the_field(tmp_path, conditions, message):
    with pytest.raises(ProtocolError, match=message):
        load_protocol(_write(tmp_path, conditions))


def test_a_fixed_rule_and_a_prior_set_the_start_alpha(tmp_path):
    conditions = ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\n'
                  'adaptive = [{ rule = "fixed", alpha = 0.3 }, { rule = "complement" }]')
    path = _write(tmp_path, conditions)
    text = path.read_text().replace("beta = 20.0", "beta = 20.0\nprior = [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 0]")
    path.write_text(text)
    p = load_protocol(path)
    assert p.conditions.levels() == [0.6, "adaptive-fixed-0.3", "adaptive-complement"]
    specs = [s for key in range(20) for s in schedule_for(p, 1, str(key)) if s.adaptive]
    assert {(s.adaptive, round(s.alpha, 9)) for s in specs} == {("fixed", 0.3), ("complement", 0.15)}  # 1 - 0.85


def test_a_bad_estimator_grid_or_prior_is_refused(tmp_path):
    base = ('[conditions]\nroad_lengths_m = [100.0, 200.0]\nalphas = [0.6]\n')
    path = _write(tmp_path, base)
    good = path.read_text()
    path.write_text(good.replace("grid = [0.0, 0.1,", "grid = [0.1, 0.0,"))
    with pytest.raises(ProtocolError, match="grid"):
        load_protocol(path)
    path.write_text(good.replace("beta = 20.0", "beta = 20.0\nprior = [1, 2]"))
    with pytest.raises(ProtocolError, match="prior"):
        load_protocol(path)
