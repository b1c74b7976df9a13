"""Closed-loop behaviour the paper reports, on both worlds, from the symmetric start: side by side,
both at 15 m/s, on the 100 m road.

The planner's human is an agent of the joint plan: the robot plans as if the human drove the
human half of the optimal joint plan. The "collaborating" human below does exactly that (it drives
the human action the robot's planner predicts, the same tick), so the robot's plan is carried out;
the "keep" human keeps its lane and speed.
"""

from __future__ import annotations

import pytest

from server.planning import make_robot, plan
from server.sim.model import Action, TaskModel
from server.sim.trial import Trial
from server.sim.world import HUMAN, ROBOT
from server.sim.worlds import make_world
from study_protocol.schedule import TrialSpec

WORLDS = ["kinematic", "sumo"]
LONGITUDINAL = {Action.ACCELERATE.label, Action.DECELERATE.label}


def _spec(protocol, alpha: float, seed: int, human_lane: int) -> TrialSpec:
    s = protocol.start
    return TrialSpec(index=0, practice=False, road_length_m=100.0, alpha=alpha, seed=seed, human_lane=human_lane,
                     robot_lane=1 - human_lane, human_speed_mps=s.human_speed_mps,
                     robot_speed_mps=s.human_speed_mps, robot_colour=s.robot_palette[0])


def _run(protocol, world, alpha: float, seed: int, human_lane: int, human: str, max_ticks: int | None = None):
    trial = Trial(protocol, _spec(protocol, alpha, seed, human_lane), world)
    robot = make_robot(protocol, alpha)
    robot.reset(seed)
    trial.start()
    while not trial.done and (max_ticks is None or len(trial.ticks) <= max_ticks):
        robot_action = info = human_action = None
        if trial.on_road(ROBOT):
            decision = robot.act(trial.observation(ROBOT))
            robot_action, info = decision.action, decision.info
        if trial.on_road(HUMAN):
            collaborating = human == "collaborating" and info is not None
            human_action = Action.parse(info["human_action"]) if collaborating else Action.STAY
        trial.step(human_action, robot_action, planner=info)
    return trial, trial.ticks


def _toward_goal(model: TaskModel, human_lane: int) -> str:
    """The turn that takes the robot (in the other lane) toward its goal lane, the human's lane."""
    left = model.lane_centre(human_lane) > model.lane_centre(1 - human_lane)
    return Action.LEFT.label if left else Action.RIGHT.label


@pytest.fixture(params=WORLDS)
def world(request, protocol, model):
    with make_world(request.param, model, protocol) as w:
        yield w


def test_alpha_06_separates_then_merges_without_collision(protocol, model, world):
    for seed, human_lane in ((0, 0), (1, 1), (2, 1)):
        trial, ticks = _run(protocol, world, 0.6, seed, human_lane, "collaborating")
        result = trial.result()
        acts = [t.robot_action for t in ticks[1:]]
        assert acts[0] in LONGITUDINAL  # first it separates: speeds up or slows down
        turn = acts.index(_toward_goal(model, human_lane))
        assert all(a in LONGITUDINAL | {Action.STAY.label} for a in acts[:turn])
        gap = [abs(t.human.y - t.robot.y) for t in ticks[: turn + 1]]
        assert gap[-1] > 1.0 and gap == sorted(gap)  # the gap opened before the first turn
        assert result.outcome == "completed" and not result.collision
        assert result.robot.success and result.robot.merge_time_s is not None


def test_alpha_06_first_separates_against_a_keeping_human(protocol, model, world):
    for seed, human_lane in ((0, 0), (1, 1)):
        trial, ticks = _run(protocol, world, 0.6, seed, human_lane, "keep", max_ticks=5)
        acts = [t.robot_action for t in ticks[1:]]
        assert acts and all(a in LONGITUDINAL for a in acts)
        assert abs(ticks[-1].human.y - ticks[-1].robot.y) > abs(ticks[0].human.y - ticks[0].robot.y)


@pytest.mark.parametrize("alpha, allowed_first", [(0.6, LONGITUDINAL), (0.0, None)])
def test_optimal_first_actions_at_the_symmetric_start(protocol, model, alpha, allowed_first):
    for human_lane in (0, 1):
        trial = Trial(protocol, _spec(protocol, alpha, 0, human_lane), world=None)
        human, robot = trial.start_states()
        result = plan(protocol, human, robot, 1 - human_lane, human_lane, alpha)
        optimal = {a.label for a in result.optimal_robot_actions}
        assert _toward_goal(model, human_lane) not in optimal
        if allowed_first is not None:
            assert optimal <= allowed_first


def test_alpha_0_first_action_is_not_aimed_at_its_goal_lane(protocol, model, world):
    for seed in range(4):
        human_lane = seed % 2
        for human in ("keep", "collaborating"):
            trial, ticks = _run(protocol, world, 0.0, seed, human_lane, human, max_ticks=1)
            assert ticks[1].robot_action != _toward_goal(model, human_lane)
