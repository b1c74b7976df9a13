"""A whole trial: outcomes, rewards, success and merge time as docs/task_model.md defines them."""

from __future__ import annotations

import pytest

from server.bots.drivers import KeepDriver, MergeDriver
from server.runtime.headless import run_trial
from server.sim.measures import agent_merge_time, merge_time
from server.sim.model import Action
from server.sim.trial import Trial
from server.sim.world import HUMAN, ROBOT, KinematicWorld
from study_protocol.schedule import TrialSpec


def _spec(**kw) -> TrialSpec:
    base = dict(index=1, practice=False, road_length_m=100.0, alpha=0.6, seed=3, human_lane=0, robot_lane=1,
                human_speed_mps=15.0, robot_speed_mps=15.0, robot_colour="#d62728")
    base.update(kw)
    return TrialSpec(**base)


def test_merge_time_is_the_last_entry_into_the_goal_lane():
    times = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert merge_time(times, [0, 0, 1, 1, 0, 1], goal_lane=1) == 1.0
    assert merge_time(times, [0, 1, 1, 1, 1, 1], goal_lane=1) == 0.2
    assert merge_time(times, [0] * 6, goal_lane=1) is None
    assert agent_merge_time(times, [0, 1, 1, 1, 1, 1], 1, exited=True, lane_at_exit=1) == 0.2
    assert agent_merge_time(times, [0, 1, 1, 1, 1, 0], 1, exited=True, lane_at_exit=0) is None
    assert agent_merge_time(times, [0, 1, 1, 1, 1, 1], 1, exited=False, lane_at_exit=None) is None


def test_two_keeping_cars_both_fail_and_earn_nothing(protocol, model):
    spec = _spec(robot_speed_mps=20.0)
    result, ticks = run_trial(protocol, spec, KinematicWorld(model), KeepDriver(), KeepDriver())
    assert result.outcome == "completed" and not result.collision
    assert not result.human.success and not result.robot.success
    assert result.human.merge_time_s is None and result.human.reward == 0.0
    assert result.robot.exit_time_s == pytest.approx(round(100.0 / 20.0 / model.dt) * model.dt, abs=model.dt)
    assert ticks[0].t == 0.0 and ticks[0].human_action is None
    assert all(t.human_action == "stay" for t in ticks[1:] if t.human is not None and t.human_action)


def test_merging_cars_side_by_side_collide(protocol, model):
    result, ticks = run_trial(protocol, _spec(), KinematicWorld(model), MergeDriver(model), MergeDriver(model))
    assert result.outcome == "collision" and result.collision
    assert result.human.reward == pytest.approx(model.collision_reward)  # the colliding step only
    assert ticks[-1].collision and not any(t.collision for t in ticks[:-1])


def test_a_separated_merge_succeeds_with_its_merge_time(protocol, model):
    spec = _spec(road_length_m=200.0)
    trial = Trial(protocol, spec, KinematicWorld(model))
    trial.start()
    human = MergeDriver(model)
    # the robot keeps its lane: brake hard first so the human is clear, then the human merges
    while not trial.done:
        ah = human.act(trial.observation(HUMAN)).action if trial.t >= 4.0 and trial.on_road(HUMAN) else (
            Action.STAY if trial.on_road(HUMAN) else None)
        ar = Action.DECELERATE if trial.on_road(ROBOT) and trial.t < 4.0 else (
            Action.STAY if trial.on_road(ROBOT) else None)
        trial.step(ah, ar)
    result = trial.result()
    assert result.outcome == "completed"
    assert result.human.success and not result.robot.success
    entered = next(t.t for t in trial.ticks if t.human_lane == spec.human_goal)
    assert result.human.merge_time_s == pytest.approx(entered)
    assert 4.0 < entered < 6.0
    on_goal = [t for t in trial.ticks[1:] if t.human is not None and t.human_lane == spec.human_goal]
    assert result.human.reward == pytest.approx(sum(t.human_reward for t in on_goal))
    assert result.human.reward > 0


def test_time_cap_ends_a_trial_as_timeout(protocol, model):
    spec = _spec(human_speed_mps=0.0, robot_speed_mps=5.0)
    result, ticks = run_trial(protocol, spec, KinematicWorld(model), KeepDriver(), KeepDriver())
    assert result.outcome == "timeout"
    assert ticks[-1].t == pytest.approx(protocol.trial.time_cap_s)
    assert not result.human.success


def test_disallowed_actions_become_stay_and_done_trials_refuse_steps(protocol, model):
    trial = Trial(protocol, _spec(), KinematicWorld(model))
    trial.start()
    tick = trial.step(Action.RIGHT, Action.STAY)  # the human is in lane 0's centre: right is allowed
    assert tick.human_action == "right"
    for _ in range(5):
        trial.step(Action.RIGHT, Action.STAY)
    assert trial.state.human.x == pytest.approx(model.x_min)
    tick = trial.step(Action.RIGHT, Action.STAY)
    assert tick.human_action == "stay"
    trial.abort()
    assert trial.done and trial.result().outcome == "aborted"
    with pytest.raises(RuntimeError):
        trial.step(Action.STAY, Action.STAY)
