"""The safety layer's proper response (server/planning/safety.py, `proper_response`): a human closing on
the robot that the planner's action would not escape, when an action exists that does without
breaking a rule toward the human, is answered with it (the tick record's `safety_response`); and over
whole drives the robot breaks no rule of responsibility toward the human (server/sim/attribution.py)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bots.adversaries import ADVERSARIES, Adversary
from server.planning import safety
from server.planning.robot import PlannerRobot
from server.runtime.headless import robot_could_avoid, run_trial, run_trial_with_snapshots
from server.sim.attribution import rule_breaches
from server.sim.model import Action, CarState
from server.sim.trial import Observation
from server.sim.world import KinematicWorld
from study_protocol.schedule import schedule_for


def _two_ticks(model, robot: CarState, human: CarState, human_action: Action):
    """Two observations of the robot, one step apart: the human took `human_action`, the robot stayed."""
    h1, r1 = model.step(human, human_action), model.step(robot, Action.STAY)
    return Observation(0.0, robot, human, 0, 1, 200.0), Observation(model.dt, r1, h1, 0, 1, 200.0)


@pytest.mark.parametrize("alpha", [0.6, 1.0])
def test_the_robot_speeds_away_from_a_human_accelerating_into_its_rear(protocol, model, alpha):
    # The robot in its goal lane, a human 1 m behind in the same lane, speeding up.
    robot = CarState(50.0, model.lane_centre(0), 15.0)
    human = CarState(50.0 - model.car_length - 1.4, model.lane_centre(0), 15.0)
    o0, o1 = _two_ticks(model, robot, human, Action.ACCELERATE)
    layered = PlannerRobot(protocol, alpha)
    layered.reset(1)
    layered.act(o0)
    d = layered.act(o1)
    assert d.action == Action.ACCELERATE
    assert d.info["safety_response"] == "speed-away" and d.info["safety_override"] is True
    # the planner alone would not have sped away: the response costs the joint plan value
    bare = PlannerRobot(protocol, alpha, safety_mode="none")
    bare.reset(1)
    bare.act(o0)
    b = bare.act(o1)
    assert b.action != Action.ACCELERATE
    assert b.info["safety_response"] is None
    assert d.info["value"] <= b.info["value"] + 1e-9
    # and the escape is real: holding it, the robot stays clear of the human holding its action
    steps = round(protocol.responsibility.lookahead_s / model.dt)
    apart = safety.contact_steps(model, o1.other, Action.ACCELERATE, o1.me, steps)
    assert apart[Action.ACCELERATE] > steps and apart[b.action] <= steps


def test_no_response_when_nobody_closes(protocol, model):
    robot = CarState(50.0, model.lane_centre(0), 15.0)
    human = CarState(10.0, model.lane_centre(0), 15.0)  # far behind, keeping its speed
    o0, o1 = _two_ticks(model, robot, human, Action.STAY)
    r = PlannerRobot(protocol, 0.6)
    r.reset(1)
    r.act(o0)
    assert r.act(o1).info["safety_response"] is None


def test_the_human_action_the_robot_sees_is_the_one_it_took(model):
    rng = np.random.default_rng(5)
    for _ in range(300):
        car = CarState(float(rng.uniform(0, 100)), float(rng.uniform(model.x_min, model.x_max)),
                       float(rng.uniform(4.0, model.v_max - 1.0)))
        for a in model.allowed(car):
            assert safety.observed_action(model, car, model.step(car, a)) == a


def _breaches_and_causes(protocol, model, human_factory, participants: int):
    world = KinematicWorld(model)
    rho = protocol.responsibility.response_time_s
    out = []
    for n in range(participants):
        for spec in schedule_for(protocol, 7000 + n, f"proper-response-{n}"):
            robot = PlannerRobot(protocol, spec.alpha)
            result, ticks, snaps = run_trial_with_snapshots(protocol, spec, world, human_factory(), robot)
            out.append((spec, result, [b for b in rule_breaches(model, ticks, rho) if b.car == "robot"],
                        result.collision and robot_could_avoid(model, spec, ticks, snaps, rho,
                                                                           protocol.trial.time_cap_s)))
    return out


def test_the_robot_breaks_no_rule_toward_a_participant_who_holds_still(protocol, model):
    from server.bots.drivers import make_driver

    runs = _breaches_and_causes(protocol, model, lambda: make_driver("keep", protocol, reflex=False), 2)
    assert len(runs) == 2 * (protocol.schedule.trials + protocol.schedule.practice_trials)
    assert [b for _, _, bs, _ in runs for b in bs] == []
    assert [r.outcome for _, r, _, _ in runs if r.collision] == []


@pytest.mark.parametrize("name", ADVERSARIES)
def test_adversaries_meet_a_robot_that_breaks_no_rule(protocol, model, name):
    runs = _breaches_and_causes(protocol, model, lambda: Adversary(name, model), 1)
    robot_caused = [r.collision_cause for _, r, _, _ in runs if r.collision and r.collision_cause != "human"]
    assert robot_caused == []
    assert [b for _, _, bs, _ in runs for b in bs] == []


def test_run_trial_with_snapshots_is_run_trial(protocol, model):
    world = KinematicWorld(model)
    spec = next(s for s in schedule_for(protocol, 11, "snap") if not s.practice)
    a, ta = run_trial(protocol, spec, world, Adversary("random", model), PlannerRobot(protocol, spec.alpha))
    b, tb, snaps = run_trial_with_snapshots(protocol, spec, world, Adversary("random", model),
                                            PlannerRobot(protocol, spec.alpha))
    def drive(ticks):  # all but the wall-clock timings of the planner's record
        return [(t.human, t.robot, t.human_action, t.robot_action, t.collision, t.human_reward, t.robot_reward,
                 None if t.planner is None else t.planner.get("safety_response")) for t in ticks]

    assert a == b and drive(ta) == drive(tb)
    # a copy of the human before each of its decisions: at tick k it chose the action of step k + 1
    assert set(snaps) == {k for k in range(len(tb) - 1) if tb[k + 1].human_action is not None}
