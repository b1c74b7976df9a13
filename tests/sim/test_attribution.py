"""Who caused a collision (server/sim/attribution.py), on hand-made drives of the task model: the rules
of responsibility (docs/task_model.md, "Who caused a collision")."""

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


def test_a_close_cut_in_before_a_participant_who_holds_still_is_the_robots(model):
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
    assert collision_cause(model, ticks, response_time_s=0.0) == "human"


# --- the rules of responsibility: the cases the first rule (the last entry decides) got wrong ------

def keep_gap(model, v_rear, v_front, rho=1.0):
    from server.sim.attribution import keep_distance
    return keep_distance(model, v_rear, v_front, rho)


def test_keep_distance_is_the_response_time_then_braking():
    from server.sim.attribution import keep_distance
    from server.sim.model import TaskModel
    from study_protocol import load_protocol

    m = TaskModel.from_protocol(load_protocol())
    assert keep_distance(m, 15.0, 15.0, 1.0) == 0.0  # a front car at its speed never comes nearer
    assert keep_distance(m, 12.0, 15.0, 1.0) == 0.0
    # 5 m/s faster: 1 s at the closing speed, then dv^2 / (2 a) while braking at a = 2 m/s^2
    assert keep_distance(m, 20.0, 15.0, 1.0) == pytest.approx(5.0 + 25.0 / 4.0)
    assert keep_distance(m, 20.0, 15.0, 0.0) == pytest.approx(25.0 / 4.0)


def test_simultaneous_entry_then_the_rear_human_speeds_into_the_robot_is_the_humans(model):
    # Both turn into the middle at once, the robot well ahead: the band's entry leaves room (equal
    # speeds). Then the human accelerates into the robot's rear: its own speed closes the gap.
    from server.sim.attribution import judge

    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(12.0, model.lane_centre(1), 15.0)
    turns = 4  # 2.4 m each: both reach the middle, where they are in one band
    ticks = drive(model, human, robot, [Action.LEFT] * turns + [Action.ACCELERATE],
                  [Action.RIGHT] * turns + [Action.STAY])
    assert ticks[-1].collision
    entry = next(i for i, t in enumerate(ticks) if abs(t.human.x - t.robot.x) < model.car_width)
    assert ticks[entry].human_action == "left" and ticks[entry].robot_action == "right"  # entered together
    jd = judge(model, ticks)
    assert jd.cause == "human"
    assert {b.car for b in jd.breaches} == {"human"} and jd.breaches[0].rule == "distance"


def test_simultaneous_entry_too_close_is_both(model):
    # Both turn into the middle at once with the human faster right behind: each entered the band at
    # a distance the rear car cannot keep.
    human = CarState(0.0, model.lane_centre(0), 20.0)
    robot = CarState(model.car_length + 2.0, model.lane_centre(1), 12.0)
    ticks = drive(model, human, robot, [Action.LEFT] * 4 + [Action.STAY], [Action.RIGHT] * 4 + [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "both"


def test_a_human_that_gets_behind_the_robot_in_its_lane_and_rams_it_is_to_blame(model):
    # The human turns into the robot's lane well behind it (room: equal speeds), then accelerates.
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(15.0, model.lane_centre(1), 15.0)
    ticks = drive(model, human, robot, [Action.LEFT] * 7 + [Action.ACCELERATE], [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "human"


def test_a_robot_that_cuts_in_and_then_slows_before_a_participant_who_holds_still_is_to_blame(model):
    # The robot, faster, cuts in 6 m ahead (front to front) of a participant holding no key, then
    # slows from 17 m/s over several seconds: braking in the way of a car that kept its speed.
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(6.0, model.lane_centre(1), 17.0)
    slow = ([Action.DECELERATE] + [Action.STAY] * 3) * 30
    ticks = drive(model, human, robot, [Action.STAY], [Action.RIGHT] * 7 + slow, max_steps=400)
    assert ticks[-1].collision
    assert all(t.human_action == "stay" for t in ticks[1:])
    from server.sim.attribution import judge

    jd = judge(model, ticks)
    assert jd.cause == "robot"
    assert jd.breaches[0].car == "robot" and jd.breaches[0].rule == "braking"


def test_a_participant_who_holds_still_behind_a_slower_robot_that_left_room_is_to_blame(model):
    # The robot cuts in 30 m ahead at 4 m/s less and keeps its speed: the rear car had time to brake.
    human = CarState(0.0, model.lane_centre(0), 16.0)
    robot = CarState(35.0, model.lane_centre(1), 12.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.RIGHT] * 7 + [Action.STAY], max_steps=400)
    assert ticks[-1].collision
    entry = next(i for i, t in enumerate(ticks) if abs(t.human.x - t.robot.x) < model.car_width)
    gap = ticks[entry].robot.y - ticks[entry].human.y - model.car_length
    assert gap > keep_gap(model, ticks[entry].human.v, ticks[entry].robot.v)  # the cut-in left room
    assert collision_cause(model, ticks) == "human"


def test_a_rear_car_that_brakes_after_a_close_cut_in_is_not_to_blame(model):
    # The robot cuts in close ahead and slower; the human answers within the response time by braking
    # and still touches: the cut-in left no room.
    human = CarState(0.0, model.lane_centre(0), 18.0)
    robot = CarState(model.car_length + 3.0, model.lane_centre(1), 12.0)
    ticks = drive(model, human, robot, [Action.STAY] * 2 + [Action.DECELERATE], [Action.RIGHT] * 7 + [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "robot"


def test_a_human_who_brakes_in_front_of_the_following_robot_is_to_blame(model):
    # Same lane, the robot following at equal speed 3 m behind: the human brakes hard and keeps braking.
    human = CarState(model.car_length + 3.0, model.lane_centre(0), 15.0)
    robot = CarState(0.0, model.lane_centre(0), 15.0)
    ticks = drive(model, human, robot, [Action.DECELERATE], [Action.DECELERATE] * 3 + [Action.STAY])
    assert ticks[-1].collision
    assert collision_cause(model, ticks) == "human"


def test_a_side_swipe_is_the_turning_cars_even_at_speed(model):
    # Side by side, the human slightly ahead and faster, turns into the robot: the turner's.
    human = CarState(2.0, model.lane_centre(0), 17.0)
    robot = CarState(0.0, model.lane_centre(1), 15.0)
    ticks = drive(model, human, robot, [Action.LEFT], [Action.ACCELERATE])
    assert ticks[-1].collision
    assert abs(ticks[-2].human.x - ticks[-2].robot.x) >= model.car_width  # it closed sideways
    assert collision_cause(model, ticks) == "human"


def test_the_danger_onset_is_the_last_run_of_unsafe_ticks(model):
    # An early unsafe moment the robot caused (braking in the way) is over: the human later closes in
    # on its own, accelerating: the earlier breach does not count.
    from server.sim.attribution import judge

    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(model.car_length + 1.0, model.lane_centre(0), 15.0)
    robot_actions = [Action.DECELERATE] + [Action.ACCELERATE] * 10 + [Action.STAY]
    human_actions = [Action.STAY] * 25 + [Action.ACCELERATE]
    ticks = drive(model, human, robot, human_actions, robot_actions, max_steps=400)
    assert ticks[-1].collision
    jd = judge(model, ticks)
    assert jd.onset > 11
    assert jd.cause == "human"


def test_avoidable_says_whether_the_robot_could_have_escaped_a_ram(model):
    from server.sim.attribution import avoidable

    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(15.0, model.lane_centre(1), 15.0)
    # the robot keeps its speed while the human rams it: it had room to speed away
    ticks = drive(model, human, robot, [Action.LEFT] * 7 + [Action.ACCELERATE], [Action.STAY])
    assert ticks[-1].collision and avoidable(model, ticks, "robot")
    # at the top speed, in its lane's edge with the human right behind and faster: no escape
    human = CarState(0.0, model.x_min, model.v_max)
    robot = CarState(model.car_length + 0.5, model.x_min, model.v_max - 2.0)
    ticks = drive(model, human, robot, [Action.STAY], [Action.STAY])
    assert ticks[-1].collision and not avoidable(model, ticks, "robot")


def test_rule_breaches_lists_a_careful_drivers_faults_whether_or_not_they_hit(model):
    from server.sim.attribution import rule_breaches

    # The robot brakes in front of the human after cutting in close at equal speed, then speeds away:
    # no contact, but a breach of "no braking in the way".
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(model.car_length + 1.5, model.lane_centre(1), 15.0)
    ticks = drive(model, human, robot, [Action.STAY],
                  [Action.RIGHT] * 7 + [Action.DECELERATE] * 3 + [Action.ACCELERATE] * 20, max_steps=40)
    assert not any(t.collision for t in ticks)
    found = rule_breaches(model, ticks)
    assert {(b.car, b.rule) for b in found} >= {("robot", "braking")}
    assert all(b.car == "robot" for b in found)
    # a drive in which both keep their lanes breaks nothing
    h, r = side_by_side(model)
    assert rule_breaches(model, drive(model, h, r, [Action.STAY], [Action.ACCELERATE], 30)) == []
    # and a side-swipe is the turner's rule 1, at the contact
    ticks = drive(model, h, r, [Action.LEFT], [Action.STAY], 60)
    assert [(b.car, b.rule) for b in rule_breaches(model, ticks)] == [("human", "turn")]
