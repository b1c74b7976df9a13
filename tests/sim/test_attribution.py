"""Who caused a collision (server/sim/attribution.py), on hand-made drives of the task model."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from server.sim.attribution import collision_cause
from server.sim.model import Action, CarState


def drive(model, human: CarState, robot: CarState, human_actions, robot_actions, max_steps: int = 200):
    """Ticks of both cars under the given per-step actions (the last one repeats) up to the first touch."""
    ticks = [SimpleNamespace(human=human, robot=robot, human_action=None, robot_action=None,
                             collision=model.collide(human, robot))]
    for k in range(max_steps):
        ah = human_actions[min(k, len(human_actions) - 1)]
        ar = robot_actions[min(k, len(robot_actions) - 1)]
        ah = ah if model.is_allowed(human, ah) else Action.STAY
        ar = ar if model.is_allowed(robot, ar) else Action.STAY
        human, robot = model.step(human, ah), model.step(robot, ar)
        hit = model.collide(human, robot)
        ticks.append(SimpleNamespace(human=human, robot=robot, human_action=ah.label, robot_action=ar.label,
                                     collision=hit))
        if hit:
            break
    return ticks


def side_by_side(model, v=15.0):
    return CarState(0.0, model.lane_centre(0), v), CarState(0.0, model.lane_centre(1), v)


def test_no_collision_no_cause(model):
    h, r = side_by_side(model)
    assert collision_cause(model, drive(model, h, r, [Action.STAY], [Action.STAY], 20)) is None


@pytest.mark.parametrize(("human", "robot", "cause"), [
    (Action.STAY, Action.RIGHT, "robot"),  # the robot turns into a participant who holds still
    (Action.LEFT, Action.STAY, "human"),  # the participant turns into the robot
    (Action.LEFT, Action.RIGHT, "both"),  # both turn toward each other
    (Action.ACCELERATE, Action.RIGHT, "robot"),  # pedals do not move a car sideways
    (Action.LEFT, Action.LEFT, "human"),  # the robot turns away to the edge; the human follows it
])
def test_a_sideways_touch_is_caused_by_who_turned_toward_the_other(model, human, robot, cause):
    h, r = side_by_side(model)
    ticks = drive(model, h, r, [human], [robot], 60)
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == cause


def test_a_rear_end_is_the_rear_cars(model):
    # Same lane from the start: the faster human behind runs into the robot ahead.
    human = CarState(0.0, model.lane_centre(0), 20.0)
    robot = CarState(20.0, model.lane_centre(0), 10.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.STAY])
    assert ticks[-1].collision and collision_cause(model, ticks) == "human"
    # and the other way round
    ticks = drive(model, human._replace(y=20.0, v=10.0), robot._replace(y=0.0, v=20.0), [Action.STAY], [Action.STAY])
    assert ticks[-1].collision and collision_cause(model, ticks) == "robot"


def test_a_cut_in_too_close_is_the_front_cars(model):
    # The robot, just ahead and slower, turns into the human's lane: the human cannot brake in time
    # nor steer out of the way (it is at the road's right edge and the robot fills the lane).
    human = CarState(0.0, model.lane_centre(0), 20.0)
    robot = CarState(model.car_length + 0.5, model.lane_centre(1), 12.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.RIGHT] * 7 + [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "robot"


def test_a_cut_in_with_room_to_brake_leaves_the_rear_car_to_blame(model):
    # The robot turns in 30 m ahead at 5 m/s less: a human who brakes would stop in time; one who
    # holds its speed runs into it.
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(30.0, model.lane_centre(1), 10.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.RIGHT] * 7 + [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "human"


def test_a_rear_car_that_turned_in_behind_is_to_blame(model):
    # The human turns in right behind the slower robot and runs into it.
    human = CarState(0.0, model.lane_centre(0), 20.0)
    robot = CarState(model.car_length + 1.0, model.lane_centre(1), 12.0)
    ticks = drive(model, human, robot, [Action.LEFT] * 7 + [Action.STAY], [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "human"


def test_a_close_cut_in_before_a_participant_who_holds_still_is_the_robots(model, monkeypatch):
    # The robot turns in 1.5 m ahead of the human's bumper at 1 m/s less. Braking at once would have
    # saved the human, but no driver reacts at once: within the reaction time the gap is gone.
    from server.sim.attribution import REACTION_S

    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(model.car_length + 1.5, model.lane_centre(1) - 1.0, 14.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.RIGHT] * 7 + [Action.STAY])
    assert ticks[-1].collision
    hit_after = ticks[-1].human.y / human.v  # [s] from the start, the human keeping its speed
    assert hit_after < REACTION_S + 1.0  # contact came within about a reaction time of the cut-in
    assert collision_cause(model, ticks) == "robot"
    # a driver who reacted at once would have escaped by braking; the reaction time makes it the robot's
    monkeypatch.setattr("server.sim.attribution.REACTION_S", 0.0)
    assert collision_cause(model, ticks) == "human"
