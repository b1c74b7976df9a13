"""The exact planner against the fixtures (tests/fixtures/), brute force and the paper's Algorithm 1."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_state

from server.planning import plan
from server.planning.brute import brute_force, joint_plan_values
from server.planning.tree import CarTree
from server.sim.model import ACTIONS, Action, CarState
from tests.conftest import read_jsonl

CASES = read_jsonl("planner_cases.jsonl")


def _args(case: dict) -> tuple:
    return (CarState(*case["human"]), CarState(*case["robot"]), case["human_goal"], case["robot_goal"],
            case["alpha"])


@pytest.mark.parametrize("case", CASES, ids=[f"case{i}-N{c['horizon']}" for i, c in enumerate(CASES)])
def test_exact_matches_fixture(params, case):
    result = plan(params, *_args(case), horizon=case["horizon"])
    assert result.value == pytest.approx(case["value"], abs=1e-6)
    assert sorted(a.label for a in result.optimal_robot_actions) == case["optimal_robot_actions"]
    assert result.exact
    assert result.robot_action in result.optimal_robot_actions


@pytest.mark.parametrize("case", [c for c in CASES if c["horizon"] <= 3])
def test_paper_matches_fixture_value(params, case):
    result = plan(params, *_args(case), horizon=case["horizon"], mode="paper")
    assert result.exact
    assert result.value == pytest.approx(case["value"], abs=1e-6)
    assert {a.label for a in result.optimal_robot_actions} <= set(case["optimal_robot_actions"])


def test_exact_equals_brute_force_on_random_states(params):
    rng = np.random.default_rng(20180807)
    checked = 0
    for _ in range(120):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        horizon = int(rng.integers(2, 5))
        value, optimal = brute_force(params.model, human, robot, hg, rg, alpha, horizon)
        result = plan(params, human, robot, hg, rg, alpha, horizon=horizon)
        assert result.value == pytest.approx(value, abs=1e-9), (human, robot, hg, rg, alpha, horizon)
        assert result.optimal_robot_actions == optimal, (human, robot, hg, rg, alpha, horizon)
        checked += 1
    assert checked == 120


def test_predicted_human_action_starts_an_optimal_plan_with_the_chosen_robot_action(params):
    rng = np.random.default_rng(11)
    for _ in range(30):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        values, first_h, first_r = joint_plan_values(params.model, human, robot, hg, rg, alpha, 3)
        result = plan(params, human, robot, hg, rg, alpha, horizon=3, rng=rng)
        pairs = (first_h[:, None] == result.human_action) & (first_r[None, :] == result.robot_action)
        assert values[pairs].max() == pytest.approx(result.value, abs=1e-9)


def test_exact_equals_paper_without_budget_at_horizon_5(params):
    rng = np.random.default_rng(5)
    for _ in range(6):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        exact = plan(params, human, robot, hg, rg, alpha, horizon=5)
        paper = plan(params, human, robot, hg, rg, alpha, horizon=5, mode="paper", budget_s=None)
        assert paper.exact
        assert paper.value == pytest.approx(exact.value, abs=1e-9)
        # The paper's closed set merges first actions that reach the very same state, so its tie
        # set may be smaller, never different.
        assert set(paper.optimal_robot_actions) <= set(exact.optimal_robot_actions)
        assert paper.robot_action in exact.optimal_robot_actions


def test_paper_with_a_tiny_budget_reports_an_unproven_result(params):
    human, robot = CarState(0.0, 6.0, 15.0), CarState(0.0, 2.0, 15.0)
    result = plan(params, human, robot, 0, 1, 0.6, horizon=6, mode="paper", budget_s=1e-4)
    assert not result.exact
    assert result.robot_action in Action
    # the budget is spent before the search starts: it stops after its first expansion (no timing
    # assertion: a loaded machine may take any time to build the trees)
    assert result.nodes == 1


def test_tree_states_equal_the_model_step_by_step(params):
    """The trees' own planner-step arithmetic gives exactly the model's states (no tolerance)."""
    model = params.model
    rng = np.random.default_rng(3)
    for _ in range(20):
        human, _, goal, _, _ = random_state(model, rng)
        tree = CarTree(model, human, goal, 3)
        tree.build_all()
        for _ in range(10):
            car, node = human, 0
            for k in range(3):
                kids = tree.children(k, np.array([node]))[0]
                allowed = np.nonzero(kids >= 0)[0]
                assert sorted(ACTIONS[a] for a in allowed) == sorted(a.label for a in model.allowed(car))
                action = Action(int(rng.choice(allowed)))
                node = int(kids[action])
                lv = tree.levels[k + 1]
                for s in range(model.sim_steps_per_planner_step):
                    car = model.step(car, action)
                    assert (lv.sy[node, s], lv.sx[node, s]) == (car.y, car.x)
                state = lv.state[node]
                assert (tree.graph.x[k + 1][state], tree.graph.v[k + 1][state]) == (car.x, car.v)
                # The model's array reward (its scalar one differs from it in the last bit of exp).
                assert tree.reward(k + 1, np.array([node]))[0] == model.lane_reward_arrays(np.array([car.x]), goal)[0]


def test_alone_the_robot_maximises_its_own_reward(params):
    """Once the human has left, the robot plans over its own tree: the best own reward, weighted."""
    model = params.model
    robot = CarState(10.0, 2.0, 15.0)
    result = plan(params, None, robot, 0, 1, 0.6, horizon=3)
    tree = CarTree(model, robot, 1, 3)
    paths = tree.leaf_paths()
    totals = sum(tree.reward(k + 1, paths[:, k]) for k in range(3))
    assert result.value == pytest.approx(0.6 * totals.max(), abs=1e-12)
    assert result.optimal_robot_actions == (Action.LEFT,)  # toward its goal lane at once
    zero = plan(params, None, robot, 0, 1, 0.0, horizon=3)
    assert zero.optimal_robot_actions == (Action.LEFT,) and zero.value == 0.0


@pytest.mark.parametrize("bad, message", [
    ({"robot": CarState(0.0, 9.0, 15.0)}, "off the road"),
    ({"robot": CarState(0.0, 2.0, 31.0)}, "outside"),
    ({"robot_goal": 2}, "lane index"),
    ({"alpha": 1.5}, "alpha"),
    ({"mode": "greedy"}, "mode"),
    ({"horizon": 0}, "horizon"),
])
def test_invalid_arguments_are_refused_with_a_reason(params, bad, message):
    args = {"human": CarState(0.0, 6.0, 15.0), "robot": CarState(0.0, 2.0, 15.0), "human_goal": 0,
            "robot_goal": 1, "alpha": 0.6, "horizon": 2} | bad
    with pytest.raises(ValueError, match=message):
        plan(params, **args)


def test_planning_for_the_human_by_swapping_roles(params):
    """The documented way to plan for the human: its car as `robot`, weight 1 - alpha. The value is
    the same joint optimum, and the optimal first actions are the human's in optimal joint plans."""
    rng = np.random.default_rng(8)
    for _ in range(20):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        values, first_h, _ = joint_plan_values(params.model, human, robot, hg, rg, alpha, 3)
        swapped = plan(params, robot, human, rg, hg, 1.0 - alpha, horizon=3)
        assert swapped.value == pytest.approx(values.max(), abs=1e-9)
        best_per_human_leaf = values.max(axis=1)
        expected = {Action(int(a)) for a in first_h[best_per_human_leaf >= values.max() - 1e-9]}
        assert set(swapped.optimal_robot_actions) == expected
