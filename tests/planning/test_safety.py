"""The safety layer's rule (server/planning/safety.py) on hand-made states, and its tick record."""

from __future__ import annotations

import numpy as np
import pytest

from server.db.queries import tick_row
from server.planning import safety
from server.planning.robot import PlannerRobot
from server.sim.model import Action, CarState
from server.sim.trial import Observation, Trial
from server.sim.world import KinematicWorld
from study_protocol.schedule import TrialSpec


def _obs(robot: CarState, human: CarState, robot_goal: int, human_goal: int) -> Observation:
    return Observation(t=1.0, me=robot, other=human, my_goal=robot_goal, other_goal=human_goal, road_length_m=200.0)


def _names(actions) -> set[str]:
    return {Action(a).label for a in actions}


def test_side_by_side_with_the_human_turning_toward_the_robot(model):
    # The human (right lane) has drifted left toward the robot (left lane), level with it.
    human = CarState(10.0, model.lane_centre(0) + 1.5, 15.0)
    robot = CarState(10.0, model.lane_centre(1), 15.0)
    chk = safety.check("viable", model, human, robot)
    # Turning right (toward the human) could meet the human's next turn: the robot's move would close
    # the gap. Everything that holds or widens the lateral gap leaves a collision to the human alone.
    assert _names(np.nonzero(chk.safe)[0]) == {"accelerate", "decelerate", "stay", "left"}
    assert _names(chk.rejected) == {"right"}
    # The one-step filter cannot tell: the human, turning for a whole second, reaches the robot
    # whatever it does, so it rejects every action.
    one = safety.check("one-step", model, human, robot)
    assert not one.safe.any()


def test_side_by_side_apart_every_non_turning_action_is_safe(model):
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(0.0, model.lane_centre(1), 15.0)
    chk = safety.check("viable", model, human, robot)
    assert {"accelerate", "decelerate", "stay", "left"} <= _names(np.nonzero(chk.safe)[0])
    # Lane centres 4 m apart: one turn of each car toward the other leaves more than a car width.
    step = model.v_lat * model.dt
    assert (model.lane_width - 2 * step >= model.car_width + safety.MARGIN_M) == bool(chk.safe[Action.RIGHT])


def test_the_optimum_untouched_when_it_is_safe(protocol, model):
    # The robot far ahead of the human: nothing it does can reach the human within the horizon.
    human = CarState(0.0, model.lane_centre(0), 15.0)
    robot = CarState(60.0, model.lane_centre(1), 15.0)
    for alpha in protocol.conditions.alphas:
        plain = PlannerRobot(protocol, alpha, safety_mode="none", seed=5)
        layered = PlannerRobot(protocol, alpha, safety_mode="viable", seed=5)
        a = plain.act(_obs(robot, human, 0, 1))
        b = layered.act(_obs(robot, human, 0, 1))
        assert a.action == b.action
        assert b.info["safety"] == "viable" and b.info["safety_override"] is False
        assert b.info["safety_rejected"] == "" and b.info["safety_fallback"] is False
        assert a.info["safety_override"] is None  # no layer ran


def test_no_safe_action_falls_back_to_keeping_apart_longest(protocol, model):
    # The human cut in 1 m ahead of the robot, in its lane, 10 m/s slower: whatever the robot does,
    # a human braking now is hit; nothing passes, and the fallback keeps the cars apart longest.
    robot = CarState(0.0, model.lane_centre(0), 20.0)
    human = CarState(model.car_length + 1.0, model.lane_centre(0), 10.0)
    chk = safety.check("viable", model, human, robot)
    assert not chk.safe.any()
    robot_ctl = PlannerRobot(protocol, 0.6, safety_mode="viable", seed=1)
    d = robot_ctl.act(_obs(robot, human, 1, 0))
    assert d.info["safety_fallback"] is True and d.info["safety_override"] is True
    apart = safety.apart_steps(model, human, robot, 2 * model.sim_steps_per_planner_step)
    assert apart[d.action] == apart[chk.allowed].max()
    assert set(d.info["safety_rejected"].split("+")) == {a.label for a in model.allowed(robot)}


def test_a_robot_behind_must_be_able_to_stop(model):
    # Following in the human's lane: at a long gap everything is fine, at a short one it must brake.
    human = CarState(150.0, model.lane_centre(0), 15.0)
    far = safety.check("viable", model, human, CarState(0.0, model.lane_centre(0), 15.0))
    assert far.safe[Action.ACCELERATE] and far.safe[Action.STAY]
    # the shortest gap at which braking still works, found by the layer's own rule
    gaps = np.linspace(model.car_length, 150.0, 600)
    ok = safety.brake_safe(model, human.y - gaps, 20.0, human.y, human.v)
    assert not ok[0] and ok[-1] and np.all(np.diff(ok.astype(int)) >= 0)  # monotone in the gap
    tight = float(gaps[np.argmax(ok)])
    near = safety.check("viable", model, human, CarState(human.y - tight - 0.5, model.lane_centre(0), 20.0))
    assert near.safe[Action.DECELERATE] and not near.safe[Action.ACCELERATE]


def _state_with_an_unsafe_optimum(protocol, model, rng):
    """Random side-by-side states until the planner's whole optimum is unsafe (so the layer overrides)."""
    for _ in range(400):
        lane = int(rng.integers(0, 2))
        human = CarState(0.0, model.lane_centre(lane) + float(rng.uniform(-0.3, 1.6)) * (1 - 2 * lane),
                         float(rng.uniform(10, 20)))
        robot = CarState(float(rng.uniform(-6, 6)), model.lane_centre(1 - lane), float(rng.uniform(10, 20)))
        if model.collide(human, robot):
            continue
        alpha = float(rng.choice(protocol.conditions.alphas[2:]))
        plain = PlannerRobot(protocol, alpha, safety_mode="none", seed=0)
        from server.planning.planner import plan

        res = plan(plain.params, human, robot, 1 - lane, lane, alpha)
        chk = safety.check("viable", model, human, robot)
        if chk.safe.any() and not any(chk.safe[a] for a in res.optimal_robot_actions):
            return human, robot, lane, alpha, res, chk
    pytest.fail("no state with an unsafe optimum found")


def test_an_override_is_in_the_tick_record(protocol, model):
    human, robot, lane, alpha, res, chk = _state_with_an_unsafe_optimum(protocol, model, np.random.default_rng(11))
    ctl = PlannerRobot(protocol, alpha, safety_mode="viable", seed=0)
    d = ctl.act(_obs(robot, human, lane, 1 - lane))
    assert chk.safe[d.action] and d.action not in res.optimal_robot_actions
    assert d.info["safety_override"] is True and d.info["safety_fallback"] is False
    rejected = set(d.info["safety_rejected"].split("+"))
    assert {a.label for a in res.optimal_robot_actions} <= rejected
    assert d.info["value"] < res.value  # the best safe plan is worth less than the unsafe optimum
    # The trial stores it with the tick, and the tick row carries it to the database.
    spec = TrialSpec(index=1, practice=False, road_length_m=200.0, alpha=alpha, seed=1, robot_colour="#1f77b4",
                     human_lane=1 - lane, robot_lane=lane, human_speed_mps=human.v, robot_speed_mps=robot.v)
    trial = Trial(protocol, spec, KinematicWorld(model))
    trial.start()
    tick = trial.step(Action.STAY, d.action, planner=d.info)
    row = tick_row(1, tick)
    assert row["safety_override"] is True and set(row["safety_rejected"].split("+")) == rejected


def test_unknown_safety_mode_is_refused(protocol):
    with pytest.raises(ValueError, match="unknown safety mode"):
        PlannerRobot(protocol, 0.5, safety_mode="sometimes")


def test_the_search_restricted_to_safe_first_actions_equals_brute_force(params):
    # The layer's re-plan: the optimum over a subset of first robot actions, exact in both modes.
    from conftest import random_state

    from server.planning.brute import joint_plan_values
    from server.planning.planner import plan

    rng = np.random.default_rng(77)
    for _ in range(60):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        horizon = int(rng.integers(2, 4))
        mask = rng.random(5) < 0.5
        mask &= params.model.allowed_mask_arrays(np.float64(robot.x))
        if not mask.any():
            continue
        values, _, first_r = joint_plan_values(params.model, human, robot, hg, rg, alpha, horizon)
        best_leaf = values.max(axis=0)
        keep = mask[first_r]
        best = float(best_leaf[keep].max())
        optimal = tuple(sorted({Action(int(a)) for a in first_r[keep & (best_leaf >= best - 1e-9)]}))
        for mode in ("exact", "paper"):
            res = plan(params, human, robot, hg, rg, alpha, horizon=horizon, mode=mode, first_mask=mask)
            assert res.value == pytest.approx(best, abs=1e-9), (mode, human, robot, alpha, mask)
            assert set(res.optimal_robot_actions) <= set(optimal) and res.robot_action in optimal
            if mode == "exact":
                assert res.optimal_robot_actions == optimal


def test_with_safety_none_the_robot_drives_the_fixtures_optimum(protocol):
    # The optimiser is unchanged: the robot without a layer drives an optimal first action of the
    # independent fixtures, as the planner returns it.
    from dataclasses import replace

    from tests.conftest import read_jsonl

    for case in read_jsonl("planner_cases.jsonl"):
        ctl = PlannerRobot(protocol, case["alpha"], safety_mode="none", seed=3)
        ctl.params = replace(ctl.params, horizon=case["horizon"])
        obs = Observation(t=0.0, me=CarState(*case["robot"]), other=CarState(*case["human"]),
                          my_goal=case["robot_goal"], other_goal=case["human_goal"], road_length_m=200.0)
        d = ctl.act(obs)
        assert d.action.label in case["optimal_robot_actions"]
        assert d.info["value"] == pytest.approx(case["value"], abs=1e-6)
        assert d.info["safety"] == "none" and d.info["safety_override"] is None


def _brake_safe_by_steps(model, rear_y, rear_v, front_y, front_v):
    """The recurrence `brake_safe` computes, one step at a time (its definition)."""
    ry, rv, fy, fv = (np.array(a, dtype=float) for a in np.broadcast_arrays(rear_y, rear_v, front_y, front_v))
    L = model.car_length + safety.MARGIN_M
    ok = fy - ry >= L
    dv = model.accel * model.dt
    for _ in range(int(np.ceil(float(rv.max(initial=0.0)) / dv)) + 1 if rv.size else 0):
        ry = ry + rv * model.dt
        rv = np.maximum(rv - dv, 0.0)
        vx = np.minimum(fv, model.v_lat)
        fy = fy + np.sqrt(np.maximum(fv * fv - vx * vx, 0.0)) * model.dt
        fv = np.maximum(fv - dv, 0.0)
        ok &= fy - ry >= L
    return ok


def _coast_safe_by_steps(model, front_y, front_v, rear_y, rear_v):
    """The recurrence `coast_safe` computes, one step at a time."""
    fy, fv, ry, rv = (np.array(a, dtype=float) for a in np.broadcast_arrays(front_y, front_v, rear_y, rear_v))
    L = model.car_length + safety.MARGIN_M
    ok = fy - ry >= L
    dv = model.accel * model.dt
    closing = rv > fv
    for _ in range(int(np.ceil(float((rv - fv)[closing].max(initial=0.0)) / dv)) + 1 if closing.any() else 0):
        fy = fy + fv * model.dt
        fv = np.minimum(fv + dv, model.v_max)
        ry = ry + rv * model.dt
        ok &= fy - ry >= L
    return ok


@pytest.mark.parametrize("seed", range(6))
def test_brake_and_coast_over_all_steps_at_once_are_the_step_by_step_recurrence(model, seed):
    """Bit for bit, on random gaps and speeds, speeds on the grid of a dt (0, v_max and exact
    multiples of the speed step included) and near the decision boundary, of every shape the layer
    passes (scalars, vectors, a (robot, human) grid)."""
    rng = np.random.default_rng(seed)
    dv = model.accel * model.dt
    for shape in [(), (1,), (7,), (5, 5), (40,)]:
        n = int(np.prod(shape)) if shape else 1
        speeds = np.concatenate([rng.uniform(0.0, model.v_max, n), [0.0, model.v_max, 3 * dv, model.v_lat]])
        v1 = rng.choice(speeds, n).reshape(shape)
        v2 = rng.choice(speeds, n).reshape(shape)
        y2 = rng.uniform(0.0, 300.0, n).reshape(shape)
        # gaps around the stopping distance, where the answer turns
        gap = model.car_length + rng.uniform(-1.0, 1.0, n).reshape(shape) * (1 + v1 * v1 / (2 * model.accel))
        y1 = y2 - np.abs(gap)
        got = safety.brake_safe(model, y1, v1, y2, v2)
        want = _brake_safe_by_steps(model, y1, v1, y2, v2)
        assert got.shape == want.shape and np.array_equal(got, want)
        got = safety.coast_safe(model, y2, v2, y1, v1)
        want = _coast_safe_by_steps(model, y2, v2, y1, v1)
        assert got.shape == want.shape and np.array_equal(got, want)
    # and both answers occur (the test meets the boundary)
    y = np.linspace(0.0, 200.0, 800)
    both = safety.brake_safe(model, 300.0 - y, 20.0, 300.0, 15.0)
    assert both.any() and not both.all()
    assert np.array_equal(both, _brake_safe_by_steps(model, 300.0 - y, 20.0, 300.0, 15.0))
    ahead = safety.coast_safe(model, 300.0, 15.0, 300.0 - y, 25.0)
    assert ahead.any() and not ahead.all()
    assert np.array_equal(ahead, _coast_safe_by_steps(model, 300.0, 15.0, 300.0 - y, 25.0))
