"""`merge-study plan` as a user runs it: JSON lines in, JSON lines out, in a real process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


def _plan(stdin: str, *args: str) -> list[dict]:
    proc = subprocess.run([sys.executable, "-m", "server", "plan", *args], input=stdin, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines()]


@pytest.mark.parametrize("mode", ["exact", "paper"])
def test_plan_answers_every_fixture_line(mode):
    lines = [line for line in (FIXTURES / "planner_cases.jsonl").read_text().splitlines()
             if line.strip() and json.loads(line)["horizon"] <= 3]
    out = _plan("\n".join(lines) + "\n", "--mode", mode, "--budget-s", "0")
    assert len(out) == len(lines)
    for line, got in zip(lines, out, strict=True):
        case = json.loads(line)
        assert got["value"] == pytest.approx(case["value"], abs=1e-6)
        assert got["exact"] is True and got["elapsed_ms"] >= 0
        assert got["robot_action"] in got["optimal_robot_actions"]
        assert got["human_action"] in {"accelerate", "decelerate", "stay", "right", "left"}
        if mode == "exact":
            assert got["optimal_robot_actions"] == case["optimal_robot_actions"]
        else:
            assert set(got["optimal_robot_actions"]) <= set(case["optimal_robot_actions"])


def test_malformed_lines_get_an_error_and_the_others_an_answer():
    good = json.dumps({"human": [0, 6, 15], "robot": [0, 2, 15], "human_goal": 0, "robot_goal": 1,
                       "alpha": 0.6, "horizon": 3})
    bad = ["{not json", json.dumps({"human": [0, 6, 15], "robot": [0, 2], "human_goal": 0, "robot_goal": 1,
                                    "alpha": 0.6}),
           json.dumps({"human": [0, 6, 15], "robot": [0, 2, 15], "robot_goal": 1, "alpha": 0.6}),
           json.dumps({"human": [0, 6, 15], "robot": [0, 2, 15], "human_goal": 0, "robot_goal": 1, "alpha": 2})]
    out = _plan("\n".join([good, *bad, good]) + "\n")
    assert len(out) == 6
    assert "robot_action" in out[0] and "robot_action" in out[5]
    assert out[0]["value"] == out[5]["value"]
    assert "JSON" in out[1]["error"]
    assert "robot" in out[2]["error"]
    assert "human_goal" in out[3]["error"]
    assert "alpha" in out[4]["error"]
    assert [o["line"] for o in out] == [1, 2, 3, 4, 5, 6]


def test_unknown_mode_is_refused():
    proc = subprocess.run([sys.executable, "-m", "server", "plan", "--mode", "greedy"], input="",
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "mode" in proc.stderr
