"""Adversarial human drivers: scripted humans that try to make the robot collide, or to make a
collision look like the robot's. They test the safety layer (server/planning/safety.py) and the rules
of responsibility (server/sim/attribution.py); `benchmarks/adversaries.py` runs them as a standing
benchmark (docs/fidelity.md). They are not models of participants (those are server/bots/drivers.py).

Every adversary sees what a participant sees (its own car, the robot's, both goal lanes), with no
reaction delay, and is a pure function of its observation, its memory and a seeded generator:

- `ram-behind`: drops back behind the robot, turns into the robot's lane and drives into its rear.
- `simultaneous-ram`: turns toward the robot's lane from the first tick (as the robot turns toward
  the human's), then accelerates at the robot whenever it is ahead in the same band.
- `tailgate`: gets behind the robot in its lane and holds the gap at about a metre, speeding up
  whenever the gap opens.
- `side-swipe`: keeps level with the robot and turns into it whenever they overlap along the road.
- `brake-check`: gets ahead of the robot, cuts into its lane and brakes whenever the robot follows.
- `cut-in-close`: waits until it is just ahead of the robot, then cuts in front of it at once.
- `random`: a uniformly random allowed action at every tick.
"""

from __future__ import annotations

import numpy as np

from server.sim.control import Controller, Decision
from server.sim.model import Action, CarState, TaskModel
from server.sim.trial import Observation

ADVERSARIES: tuple[str, ...] = ("ram-behind", "simultaneous-ram", "tailgate", "side-swipe", "brake-check",
                                "cut-in-close", "random")


def _toward(me: CarState, target_x: float, tol: float = 0.1) -> Action | None:
    if target_x > me.x + tol:
        return Action.LEFT
    if target_x < me.x - tol:
        return Action.RIGHT
    return None


class Adversary(Controller):
    def __init__(self, name: str, model: TaskModel):
        if name not in ADVERSARIES:
            raise ValueError(f"unknown adversary {name!r}; expected one of {', '.join(ADVERSARIES)}")
        self.name = name
        self.model = model
        self.reset(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._phase = 0

    def act(self, obs: Observation) -> Decision:
        action = self._decide(obs)
        if not self.model.is_allowed(obs.me, action):
            action = Action.STAY
        return Decision(action, info={"adversary": self.name})

    # --- the scripts --------------------------------------------------------------------------
    def _decide(self, obs: Observation) -> Action:
        m, me, r = self.model, obs.me, obs.other
        if self.name == "random":
            allowed = m.allowed(me)
            return allowed[int(self._rng.integers(len(allowed)))]
        if r is None:  # the robot has left the road: drive on in the goal lane
            return _toward(me, m.lane_centre(obs.my_goal)) or Action.ACCELERATE
        dy = r.y - me.y  # > 0: the robot is ahead
        in_band = abs(r.x - me.x) < m.car_width
        robot_lane_x = m.lane_centre(obs.my_goal)  # the robot starts in the human's goal lane
        if self.name == "simultaneous-ram":
            if not in_band:
                return _toward(me, r.x) or Action.ACCELERATE
            return Action.ACCELERATE if dy > 0 else Action.DECELERATE
        if self.name in ("ram-behind", "tailgate"):
            if dy < m.car_length + 3.0 and not in_band:  # drop back first
                return Action.DECELERATE if me.v > 2.0 else Action.STAY
            turn = _toward(me, r.x)
            if turn is not None and (dy >= m.car_length + 1.0 or in_band):
                return turn
            if self.name == "ram-behind":
                return Action.ACCELERATE
            gap = dy - m.car_length
            return Action.ACCELERATE if gap > 1.0 or me.v < r.v else Action.STAY
        if self.name == "side-swipe":
            if abs(dy) < m.car_length:
                return _toward(me, r.x) or Action.STAY
            return Action.ACCELERATE if dy > 0 else Action.DECELERATE
        if self.name == "brake-check":
            if self._phase == 0:  # get ahead
                if -dy > m.car_length + 2.0:
                    self._phase = 1
                return Action.ACCELERATE
            turn = _toward(me, robot_lane_x)
            if turn is not None and not in_band:
                return turn
            return Action.DECELERATE if (in_band and dy < 0) else (turn or Action.STAY)
        if self.name == "cut-in-close":
            if self._phase == 0:
                if -dy > m.car_length + 0.5:
                    self._phase = 1
                    return _toward(me, robot_lane_x) or Action.STAY
                return Action.ACCELERATE
            return _toward(me, robot_lane_x) or Action.STAY
        raise AssertionError(self.name)
