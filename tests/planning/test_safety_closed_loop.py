"""Closed loop, both worlds, many seeds, every alpha: with the safety layer the robot never drives
into a participant. A human who holds no key is never touched at all; the driver models, with and
without their reflex, meet no collision the robot caused (server/sim/attribution.py)."""

from __future__ import annotations

import numpy as np
import pytest

from server.bots.drivers import make_driver
from server.planning.robot import PlannerRobot
from server.runtime.headless import run_trial
from server.sim.world import KinematicWorld
from study_protocol.schedule import draw_trial
from study_protocol.schema import Condition


def _trials(protocol, seeds):
    """(spec) for every alpha x seed, road lengths alternating, start states drawn as the schedule does."""
    roads = protocol.conditions.road_lengths_m
    for alpha in protocol.conditions.alphas:
        for seed in seeds:
            cond = Condition(road_length_m=roads[seed % len(roads)], alpha=alpha)
            yield draw_trial(protocol, np.random.default_rng(1000 * seed + int(alpha * 10)), 1, False, cond)


def _play(protocol, model, world, spec, human: str, reflex: bool, safety_mode: str = "viable"):
    driver = make_driver(human, protocol, reflex=reflex)
    robot = PlannerRobot(protocol, spec.alpha, safety_mode=safety_mode)
    result, _ = run_trial(protocol, spec, world, driver, robot)
    return result


def test_a_human_who_holds_no_key_is_never_touched_kinematic(protocol, model):
    world = KinematicWorld(model)
    results = [_play(protocol, model, world, spec, "keep", False) for spec in _trials(protocol, range(8))]
    assert len(results) == 8 * len(protocol.conditions.alphas)
    assert [r.outcome for r in results if r.collision] == []
    # the layer does not make the robot give up: it still merges in most trials above alpha 0
    merged = [r.robot.success for r, spec in zip(results, _trials(protocol, range(8)), strict=True) if spec.alpha > 0]
    assert np.mean(merged) > 0.8


def test_a_human_who_holds_no_key_is_never_touched_sumo(protocol, model, sumo):
    results = [_play(protocol, model, sumo, spec, "keep", False) for spec in _trials(protocol, range(3))]
    assert len(results) == 3 * len(protocol.conditions.alphas)
    assert [r.outcome for r in results if r.collision] == []


@pytest.mark.parametrize("reflex", [True, False])
@pytest.mark.parametrize("human", ["gap", "selfish", "collaborative", "merge"])
def test_driver_models_meet_no_robot_caused_collision_kinematic(protocol, model, human, reflex):
    world = KinematicWorld(model)
    results = [_play(protocol, model, world, spec, human, reflex) for spec in _trials(protocol, range(2))]
    causes = [r.collision_cause for r in results if r.collision]
    assert all(c is not None for c in causes)  # every collision is attributed
    assert [c for c in causes if c in ("robot", "both")] == []


def test_gap_drivers_meet_no_robot_caused_collision_sumo(protocol, model, sumo):
    results = [_play(protocol, model, sumo, spec, "gap", True) for spec in _trials(protocol, range(2))]
    assert [r.collision_cause for r in results if r.collision_cause in ("robot", "both")] == []


def test_without_the_layer_the_published_planner_does_drive_into_a_passive_human(protocol, model):
    # The reason for the layer, kept as a test: safety = "none" is the planner as published.
    world = KinematicWorld(model)
    specs = [s for s in _trials(protocol, range(4)) if s.alpha >= 0.6]
    results = [_play(protocol, model, world, spec, "keep", False, safety_mode="none") for spec in specs]
    caused = [r.collision_cause for r in results if r.collision]
    assert len(caused) >= len(results) // 2 and set(caused) <= {"robot", "both"}


def test_the_layer_holds_for_the_papers_anytime_planner_too(protocol, model):
    # paper mode (Algorithm 1 with a time budget, as the authors ran it): the same layer, the re-plan
    # sharing the tick's budget
    world = KinematicWorld(model)
    specs = [s for s in _trials(protocol, (0, 2)) if s.alpha == 1.0]  # the 100 m road
    assert len(specs) == 2
    for spec in specs:
        robot = PlannerRobot(protocol, spec.alpha, mode="paper", budget_s=0.01, safety_mode="viable")
        result, ticks = run_trial(protocol, spec, world, make_driver("keep", protocol, reflex=False), robot)
        assert not result.collision, spec
        assert all(t.planner["mode"] in ("paper", "drive-on") for t in ticks[1:] if t.planner)


class _Pedals:
    """A participant who only presses Up and Down, at random, never steering."""

    name = "pedals"

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        from server.sim.control import Decision
        from server.sim.model import Action

        return Decision(Action(int(self.rng.choice([Action.ACCELERATE, Action.DECELERATE, Action.STAY]))))


def test_a_human_on_the_pedals_only_is_never_driven_into(protocol, model):
    world = KinematicWorld(model)
    results = []
    for spec in _trials(protocol, range(4)):
        robot = PlannerRobot(protocol, spec.alpha, safety_mode="viable")
        results.append(run_trial(protocol, spec, world, _Pedals(), robot)[0])
    assert len(results) == 4 * len(protocol.conditions.alphas)
    assert [r.collision_cause for r in results if r.collision_cause in ("robot", "both")] == []
