"""Whole trials without a person or a planner, for storage tests: scripted drivers on the kinematic world.

Both cars steer towards their goal lane after a delay drawn from the trial's seed, so trials end
in every way (completed, collision, timeout) and their ticks carry keys and planner records.
"""

from __future__ import annotations

import random

from server.sim.model import Action, TaskModel
from server.sim.trial import Tick, Trial, TrialResult
from server.sim.world import HUMAN, ROBOT, KinematicWorld
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

KEYS = {Action.ACCELERATE: "up", Action.DECELERATE: "down", Action.STAY: "", Action.RIGHT: "right",
        Action.LEFT: "left"}


def _towards(model: TaskModel, x: float, goal: int) -> Action:
    centre = model.lane_centre(goal)
    if abs(x - centre) < 0.3:
        return Action.STAY
    return Action.LEFT if x < centre else Action.RIGHT


def run_scripted(protocol: Protocol, spec: TrialSpec, *, dawdle: bool = False) -> tuple[TrialResult, list[Tick]]:
    """Run one trial to its end. ``dawdle``: both keep their lanes and the human brakes to a stop, so the
    trial runs to the time cap (a timeout, never a collision)."""
    model = TaskModel.from_protocol(protocol)
    rng = random.Random(spec.seed)
    human_delay, robot_delay = rng.randint(0, 25), rng.randint(0, 25)
    trial = Trial(protocol, spec, KinematicWorld(model), model)
    trial.start()
    k = 0
    while not trial.done:
        k += 1
        ah = ar = None
        if trial.on_road(HUMAN):
            me = trial.observation(HUMAN).me
            ah = Action.DECELERATE if dawdle else (
                _towards(model, me.x, spec.human_goal) if k > human_delay else Action.ACCELERATE)
        planner = None
        if trial.on_road(ROBOT):
            me = trial.observation(ROBOT).me
            ar = _towards(model, me.x, spec.robot_goal) if k > robot_delay and not dawdle else Action.STAY
            planner = {"value": rng.uniform(-20, 40), "exact": rng.random() < 0.9,
                       "elapsed_ms": rng.uniform(0.5, 190.0), "nodes": rng.randint(1, 10**6)}
            weights = [rng.random() for _ in range(11)]
            posterior = [w / sum(weights) for w in weights]
            planner.update(estimate=posterior, estimate_mean=sum(p * i / 10 for i, p in enumerate(posterior)),
                           estimate_updated=k % 5 == 1, estimator_ms=rng.uniform(0.0, 9.0),
                           robot_alpha=rng.random())
        keys = KEYS[ah] if ah is not None else ""
        if ah is Action.ACCELERATE and k % 7 == 0:
            keys = "up+left"  # a chord the runtime resolves to one action
        trial.step(ah, ar, keys=keys, planner=planner)
    return trial.result(), trial.ticks
