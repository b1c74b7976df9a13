"""Every rule of docs/task_model.md: dynamics, allowed actions, lanes, collisions, rewards."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.sim.model import ACTIONS, Action, CarState
from tests.conftest import read_jsonl

CASES = read_jsonl("dynamics_cases.jsonl")


def _by_kind(kind):
    return [c for c in CASES if c["kind"] == kind]


def test_fixture_has_every_kind():
    assert {c["kind"] for c in CASES} == {"step", "allowed", "reward", "planner_step"}


@pytest.mark.parametrize("case", _by_kind("step"))
def test_step_matches_fixture(model, case):
    nxt = model.step(CarState(*case["car"]), Action.parse(case["action"]))
    assert list(nxt) == pytest.approx(case["next"], abs=1e-6)


def test_step_arrays_match_scalar_step_on_fixture(model):
    cases = _by_kind("step")
    y, x, v = (np.array([c["car"][i] for c in cases]) for i in range(3))
    acts = np.array([Action.parse(c["action"]) for c in cases])
    y2, x2, v2 = model.step_arrays(y, x, v, acts)
    expected = np.array([c["next"] for c in cases])
    np.testing.assert_allclose(np.stack([y2, x2, v2], axis=1), expected, atol=1e-6)


@pytest.mark.parametrize("case", _by_kind("allowed"))
def test_allowed_matches_fixture(model, case):
    car = CarState(*case["car"])
    assert sorted(a.label for a in model.allowed(car)) == case["actions"]
    mask = model.allowed_mask_arrays(np.array([car.x]))[0]
    assert sorted(ACTIONS[i] for i in np.flatnonzero(mask)) == case["actions"]


@pytest.mark.parametrize("case", _by_kind("reward"))
def test_reward_matches_fixture(model, case):
    car, other = CarState(*case["car"]), CarState(*case["other"])
    assert model.collide(car, other) == case["collide"]
    assert model.lane(car.x) == case["lane"]
    assert model.reward(car, other, case["goal_lane"]) == pytest.approx(case["reward"], abs=1e-6)


@pytest.mark.parametrize("case", _by_kind("planner_step"))
def test_planner_step_checks_every_simulation_state(model, case):
    h, r, collided = model.planner_step(CarState(*case["human"]), CarState(*case["robot"]),
                                        Action.parse(case["human_action"]), Action.parse(case["robot_action"]))
    assert list(h) == pytest.approx(case["human_next"], abs=1e-6)
    assert list(r) == pytest.approx(case["robot_next"], abs=1e-6)
    assert collided == case["collide"]
    assert model.collide(h, r) == case["end_state_overlaps"]


def test_fixture_contains_a_pass_through_that_end_states_miss(model):
    through = [c for c in _by_kind("planner_step") if c["collide"] and not c["end_state_overlaps"]]
    assert through, "the fixture should hold a case where the cars pass through each other"


# --- the rules on a tiny road, independent of the fixture ---------------------------------------

def test_speed_is_clipped_to_zero_and_v_max(model):
    assert model.step(CarState(0, 2, 0.1), Action.DECELERATE).v == 0.0
    assert model.step(CarState(0, 2, 0.0), Action.DECELERATE) == CarState(0, 2, 0.0)
    top = model.step(CarState(0, 2, model.v_max - 0.1), Action.ACCELERATE)
    assert top.v == model.v_max
    assert top.y == pytest.approx((model.v_max - 0.1) * model.dt)  # moves at the old speed


def test_turning_keeps_speed_and_splits_velocity(model):
    car = CarState(10.0, 2.0, 15.0)
    left = model.step(car, Action.LEFT)
    vx = model.v_lat
    assert left.v == 15.0
    assert left.x == pytest.approx(2.0 + vx * model.dt)
    assert left.y == pytest.approx(10.0 + math.sqrt(15.0**2 - vx**2) * model.dt)
    right = model.step(car, Action.RIGHT)
    assert right.x == pytest.approx(2.0 - vx * model.dt)


def test_slow_car_turns_at_its_own_speed(model):
    car = CarState(0.0, 6.0, 1.0)  # slower than v_lat: all of it goes sideways
    nxt = model.step(car, Action.RIGHT)
    assert nxt.y == pytest.approx(0.0)
    assert nxt.x == pytest.approx(6.0 - 1.0 * model.dt)


def test_lateral_position_is_clamped_to_the_road(model):
    near_left = CarState(0.0, model.x_max - 0.1, 15.0)
    assert model.step(near_left, Action.LEFT).x == model.x_max
    near_right = CarState(0.0, model.x_min + 0.1, 15.0)
    assert model.step(near_right, Action.RIGHT).x == model.x_min


def test_turns_are_refused_at_the_road_edges(model):
    at_right = CarState(0.0, model.x_min, 10.0)
    at_left = CarState(0.0, model.x_max, 10.0)
    assert Action.RIGHT not in model.allowed(at_right)
    assert Action.LEFT in model.allowed(at_right)
    assert Action.LEFT not in model.allowed(at_left)
    assert Action.RIGHT in model.allowed(at_left)
    assert len(model.allowed(CarState(0.0, 4.0, 10.0))) == 5


def test_lane_and_sublane_at_boundaries(model):
    w = model.lane_width
    assert model.lane(w - 1e-9) == 0
    assert model.lane(w) == 1  # a lane spans [i*w, (i+1)*w)
    assert model.lane(-1.0) == 0 and model.lane(99.0) == model.lanes - 1  # clamped
    assert model.sublane(model.lane_centre(0)) == 0.0
    assert model.sublane(w) == pytest.approx(1.0)  # lane 1's right border
    assert model.sublane(w - 1e-9) == pytest.approx(1.0)
    xs = np.array([0.9, w - 1e-9, w, 1.5 * w, 2 * w - 0.9])
    np.testing.assert_array_equal(model.lane_arrays(xs), [model.lane(x) for x in xs])
    np.testing.assert_allclose(model.sublane_arrays(xs), [model.sublane(x) for x in xs])


def test_collision_footprint_is_strict(model):
    L, W = model.car_length, model.car_width
    a = CarState(0.0, 0.0, 10.0)  # x = 0 keeps the sums below exact in floating point
    assert model.collide(a, CarState(L - 1e-6, W - 1e-6, 10.0))
    assert not model.collide(a, CarState(L, 0.0, 10.0))  # touching is not overlapping
    assert not model.collide(a, CarState(0.0, W, 10.0))
    assert model.collide_arrays(np.array([0.0, 0.0]), np.array([2.0, 2.0]),
                                np.array([1.0, L]), np.array([2.5, 2.0])).tolist() == [True, False]


def test_reward_in_and_out_of_the_goal_lane(model):
    centre = CarState(0.0, model.lane_centre(1), 10.0)
    far = CarState(100.0, 2.0, 10.0)
    assert model.reward(centre, far, goal_lane=1) == pytest.approx(1.0)  # gamma*e^0 + 1 - gamma
    assert model.reward(centre, far, goal_lane=0) == 0.0
    edge = CarState(0.0, model.lane_width + 1e-9, 10.0)  # just inside lane 1, at its border
    assert model.reward(edge, far, goal_lane=1) == pytest.approx(model.gamma * math.exp(-1) + 1 - model.gamma)
    assert model.reward(centre, CarState(1.0, model.lane_centre(1), 10.0), 1) == model.collision_reward
    assert model.reward(centre, None, goal_lane=1) == pytest.approx(1.0)  # the other car has left
    np.testing.assert_allclose(model.lane_reward_arrays(np.array([centre.x, 2.0]), 1),
                               [model.lane_reward(centre.x, 1), 0.0])


def test_action_names_round_trip():
    for a in Action:
        assert Action.parse(a.label) is a
    with pytest.raises(ValueError, match="unknown action"):
        Action.parse("jump")
