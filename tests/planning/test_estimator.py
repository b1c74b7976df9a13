"""The online estimate of the human's selfishness (server/planning/estimator.py): the likelihood and
the posterior update against hand-computed cases, the posterior's invariants, Q against brute force,
the observed-motion model and the adaptive robot's alpha."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.planning import make_robot
from server.planning.brute import joint_plan_values
from server.planning.estimator import (
    SelfishnessEstimator,
    grid_q_values,
    log_likelihood,
    observed_actions,
    posterior_update,
)
from server.sim.model import N_ACTIONS, Action, CarState, TaskModel
from server.sim.trial import Observation
from study_protocol.schema import Adaptive
from tests.planning.conftest import random_state

NO = -np.inf


def _mask(*actions: Action) -> np.ndarray:
    out = np.zeros(N_ACTIONS, dtype=bool)
    out[list(actions)] = True
    return out


def test_two_grid_values_one_step_by_hand():
    """Grid {0, 1}, beta 1, three allowed actions; at alpha_H = 0 accelerate is worth 1 more than the
    other two, at alpha_H = 1 all three tie. Observed: accelerate."""
    q = np.array([[1.0, 0.0, 0.0, NO, NO],
                  [0.0, 0.0, 0.0, NO, NO]])
    e = math.e
    like = np.array([e / (e + 2), 1 / 3])  # exp(1) / (exp(1) + 2 exp(0)), and a uniform third
    assert np.exp(log_likelihood(q, _mask(Action.ACCELERATE), 1.0)) == pytest.approx(like, abs=1e-12)
    prior = np.log([0.5, 0.5])
    post = np.exp(posterior_update(prior, q, _mask(Action.ACCELERATE), 1.0))
    assert post == pytest.approx(like / like.sum(), abs=1e-12)
    assert post[0] == pytest.approx(0.633478, abs=1e-6)  # 0.576117 / (0.576117 + 1/3)
    # a motion two actions explain (stay or decelerate here) sums their probabilities
    both = np.exp(log_likelihood(q, _mask(Action.STAY, Action.DECELERATE), 1.0))
    assert both == pytest.approx([2 / (e + 2), 2 / 3], abs=1e-12)


def test_hand_computed_from_the_planner_one_planner_step(protocol):
    """Horizon 1, the robot far ahead: only the human's own reward depends on its action. The human on
    lane 0's centre line (x = 2 m), goal lane 1: holding `left` for 1 s at v_lat = 3 m/s ends at x = 5 m,
    in lane 1 at sublane 0.5, reward r = 0.3 exp(-0.5) + 0.7; every other action ends outside the goal
    lane (0). So at alpha_H = 0 all five tie, at alpha_H = 1 left is worth r more."""
    model = TaskModel.from_protocol(protocol)
    human, robot = CarState(0.0, 2.0, 15.0), CarState(80.0, 6.0, 15.0)
    q = grid_q_values(model, human, 1, robot, 0, 1, np.array([0.0, 1.0]))
    r = 0.3 * math.exp(-0.5) + 0.7
    assert np.ptp(q[0]) == pytest.approx(0.0, abs=1e-12)
    assert q[1, Action.LEFT] - q[1, Action.STAY] == pytest.approx(r, abs=1e-12)
    beta = 2.0
    p_left = np.array([1 / 5, math.exp(beta * r) / (math.exp(beta * r) + 4)])
    post = np.exp(posterior_update(np.log([0.5, 0.5]), q, _mask(Action.LEFT), beta))
    assert post == pytest.approx(p_left / p_left.sum(), abs=1e-12)
    # staying instead is evidence for the other end
    post = np.exp(posterior_update(np.log([0.5, 0.5]), q, _mask(Action.STAY), beta))
    p_stay = np.array([1 / 5, 1 / (math.exp(beta * r) + 4)])
    assert post == pytest.approx(p_stay / p_stay.sum(), abs=1e-12)


def test_posterior_stays_normalised_and_ties_change_nothing():
    rng = np.random.default_rng(3)
    log_post = np.log(np.full(11, 1 / 11))
    for _ in range(50):
        q = rng.normal(0, 2, size=(11, N_ACTIONS))
        q[:, rng.integers(3, 5)] = NO if rng.random() < 0.5 else q[:, 3]
        seen = _mask(Action(int(rng.integers(0, 3))))
        log_post = posterior_update(log_post, q, seen, float(rng.uniform(0.5, 10)))
        assert np.exp(log_post).sum() == pytest.approx(1.0, abs=1e-12)
        assert np.all(np.exp(log_post) >= 0)
    before = log_post.copy()
    tied = np.tile(np.array([3.0, 3.0, 3.0, 3.0, NO]), (11, 1))  # every allowed action equally good
    for a in (Action.ACCELERATE, Action.STAY, Action.RIGHT):
        assert np.exp(posterior_update(before, tied, _mask(a), 5.0)) == pytest.approx(np.exp(before), abs=1e-12)
    # a motion no allowed action explains leaves it as it was
    assert np.array_equal(posterior_update(before, tied, _mask(Action.LEFT), 5.0), before)


def test_q_of_every_first_action_equals_brute_force(protocol):
    """Q for every first action and every grid value (not only the optimal ones) against enumeration of
    every joint plan, planned from the human's seat (the human is the planner's `robot`)."""
    model = TaskModel.from_protocol(protocol)
    rng = np.random.default_rng(17)
    grid = np.linspace(0.0, 1.0, 11)
    for _ in range(12):
        human, robot, human_goal, robot_goal, _ = random_state(model, rng)
        horizon = int(rng.integers(1, 4))
        q = grid_q_values(model, human, human_goal, robot, robot_goal, horizon, grid)
        for g, a in enumerate(grid):
            values, _, first_h = joint_plan_values(model, robot, human, robot_goal, human_goal, float(a), horizon)
            want = np.full(N_ACTIONS, NO)
            np.maximum.at(want, first_h, values.max(axis=0))
            assert np.array_equal(np.isfinite(q[g]), np.isfinite(want))
            assert q[g][np.isfinite(want)] == pytest.approx(want[np.isfinite(want)], abs=1e-9)


def test_the_robot_reads_the_action_from_the_motion(protocol):
    model = TaskModel.from_protocol(protocol)
    car = CarState(10.0, 2.0, 15.0)
    for a in Action:
        seen = observed_actions(model, car, model.step(car, a))
        assert seen[a] and seen.sum() == 1
    top = CarState(10.0, 2.0, model.v_max)  # accelerating at top speed moves the car as staying does
    assert set(np.nonzero(observed_actions(model, top, model.step(top, Action.STAY)))[0]) == {
        Action.ACCELERATE, Action.STAY}
    edge = CarState(10.0, model.x_min, 15.0)  # `right` at the right edge is replaced by stay
    assert observed_actions(model, edge, model.step(edge, Action.STAY))[Action.RIGHT]


def test_the_estimator_updates_once_per_planner_step(protocol):
    model = TaskModel.from_protocol(protocol)
    est = SelfishnessEstimator(protocol, model)
    assert est.every == protocol.sim_steps_per_planner_step == 5
    human, robot = CarState(0.0, 2.0, 15.0), CarState(0.0, 6.0, 15.0)
    updates = []
    for _ in range(11):
        nxt_h, nxt_r = model.step(human, Action.LEFT), model.step(robot, Action.STAY)
        updates.append(est.observe(human, nxt_h, robot, 1, 0))
        human, robot = nxt_h, nxt_r
    assert updates == [True, False, False, False, False] * 2 + [True]
    assert est.posterior.sum() == pytest.approx(1.0) and est.mean != pytest.approx(0.5)
    est.reset()
    assert est.mean == pytest.approx(0.5) and est.posterior == pytest.approx(np.full(11, 1 / 11))


@pytest.mark.parametrize("rule", ["complement", "match"])
def test_an_adaptive_robot_plans_with_the_rule_of_its_estimate(protocol, rule):
    model = TaskModel.from_protocol(protocol)
    adaptive = Adaptive(rule=rule)
    robot = make_robot(protocol, 0.5, adaptive=adaptive)
    robot.reset(1)
    human, me = CarState(0.0, 2.0, 15.0), CarState(0.0, 6.0, 13.0)
    alphas, means = [], []
    for _ in range(12):
        d = robot.act(Observation(t=0.0, me=me, other=human, my_goal=0, other_goal=1, road_length_m=200.0))
        alphas.append(d.info["robot_alpha"])
        means.append(d.info["estimate_mean"])
        assert robot.alpha == d.info["robot_alpha"]
        assert sum(d.info["estimate"]) == pytest.approx(1.0, abs=1e-6)
        human, me = model.step(human, Action.LEFT), model.step(me, d.action)
    want = [1 - m if rule == "complement" else m for m in means]
    assert alphas == pytest.approx(want, abs=1e-9)
    assert len(set(np.round(alphas, 6))) > 1  # the estimate moved, and the robot's alpha with it
    fixed = make_robot(protocol, 0.3, adaptive=Adaptive(rule="fixed", alpha=0.3))
    d = fixed.act(Observation(t=0.0, me=me, other=human, my_goal=0, other_goal=1, road_length_m=200.0))
    assert d.info["robot_alpha"] == 0.3
