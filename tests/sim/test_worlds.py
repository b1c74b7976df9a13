"""The SUMO world and the kinematic world agree, tick by tick (issue 2's acceptance test)."""

from __future__ import annotations

import numpy as np
import pytest

from server.sim.model import Action, CarState
from server.sim.sumo_world import SumoWorld, SumoWorldError
from server.sim.world import KinematicWorld
from server.sim.worlds import make_world

TOL = 0.05  # [m] and [m/s]


def _random_start(rng, model):
    human_lane = int(rng.integers(0, 2))
    human = CarState(0.0, model.lane_centre(human_lane), float(rng.uniform(5, 25)))
    robot = CarState(float(rng.uniform(-10, 10)), model.lane_centre(1 - human_lane), float(rng.uniform(5, 25)))
    return human, robot


def _max_diff(a: CarState, b: CarState) -> float:
    return max(abs(p - q) for p, q in zip(a, b, strict=True))


def test_worlds_agree_on_200_random_action_sequences(model, protocol, sumo):
    rng = np.random.default_rng(2018)
    kin = KinematicWorld(model)
    worst, collisions_seen, lane_changes_seen = 0.0, 0, 0
    for episode in range(200):
        road = protocol.conditions.road_lengths_m[episode % 2]
        human, robot = _random_start(rng, model)
        a, b = kin.reset(road, human, robot), sumo.reset(road, human, robot)
        assert (a.human_lane, a.robot_lane) == (b.human_lane, b.robot_lane)
        for tick in range(30):
            acts = []
            for car in (a.human, a.robot):
                act = Action(int(rng.integers(0, 5)))
                if car is None or car.y >= road:  # past the end: taken off the road, as in a trial
                    acts.append(None)
                else:
                    acts.append(act if model.is_allowed(car, act) else Action.STAY)
            a, b = kin.step(*acts), sumo.step(*acts)
            for ka, kb in ((a.human, b.human), (a.robot, b.robot)):
                assert (ka is None) == (kb is None), (episode, tick)
                if ka is not None:
                    worst = max(worst, _max_diff(ka, kb))
                    assert _max_diff(ka, kb) < TOL, (episode, tick)
            assert (a.human_lane, a.robot_lane) == (b.human_lane, b.robot_lane), (episode, tick)
            assert a.collision == b.collision, (episode, tick)
            collisions_seen += a.collision
            lane_changes_seen += a.human is not None and a.human_lane != model.lane(human.x)
    # the random sequences must have exercised lane changes and collisions, or the test proves little
    assert collisions_seen > 0 and lane_changes_seen > 0
    assert worst < 1e-6  # in practice SUMO places the cars exactly


def test_sumo_lanes_come_from_sumo(model, protocol, sumo):
    # drive the human across the lane border and read SUMO's own lane index on the way
    st = sumo.reset(100.0, CarState(0.0, model.lane_centre(0), 15.0), CarState(30.0, model.lane_centre(1), 15.0))
    lanes = [st.human_lane]
    for _ in range(10):
        st = sumo.step(Action.LEFT, Action.STAY)
        lanes.append(st.human_lane)
        assert st.human_lane == model.lane(st.human.x)
    assert lanes[0] == 0 and lanes[-1] == 1


def test_a_car_that_left_is_taken_out_of_the_world(model, protocol, sumo):
    sumo.reset(100.0, CarState(0.0, 2.0, 15.0), CarState(0.0, 6.0, 15.0))
    st = sumo.step(None, Action.STAY)
    assert st.human is None and st.human_lane is None and st.robot is not None
    st = sumo.step(None, Action.STAY)
    assert st.robot.y == pytest.approx(6.0)
    assert not st.collision


def test_only_one_sumo_world_per_process(model, protocol, sumo):
    with pytest.raises(SumoWorldError, match="already open"):
        SumoWorld(model, protocol)


def test_unknown_world_is_refused(model, protocol):
    with pytest.raises(ValueError, match="unknown world"):
        make_world("carla", model, protocol)
