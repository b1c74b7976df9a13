"""One interface for the worlds a trial runs in, and the pure kinematic world.

A world owns the two cars' states. `step` applies one action per car for one simulation step and
reads the states back; a car whose action is None has left the road and is taken out of the world.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from server.sim.model import Action, CarState, TaskModel

HUMAN = "human"
ROBOT = "robot"
AGENTS = (HUMAN, ROBOT)


@dataclass(frozen=True)
class WorldState:
    human: CarState | None  # None once the car has left the world
    robot: CarState | None
    human_lane: int | None
    robot_lane: int | None
    collision: bool  # footprint test of the task model (decides collisions)
    world_collision: bool  # the world's own collision signal (SUMO's list); logged only


class World(ABC):
    """A simulated road with one human-driven and one robot car."""

    name: str

    def __init__(self, model: TaskModel):
        self.model = model

    @abstractmethod
    def reset(self, road_length_m: float, human: CarState, robot: CarState) -> WorldState:
        """Start a new trial on a road of this length with the cars at these states."""

    @abstractmethod
    def step(self, human_action: Action | None, robot_action: Action | None) -> WorldState:
        """Advance one simulation step (dt); None takes that car out of the world."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the world's resources."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class KinematicWorld(World):
    """The task model itself, stepped in pure Python: the planner's model and a fast path."""

    name = "kinematic"

    def __init__(self, model: TaskModel):
        super().__init__(model)
        self._cars: dict[str, CarState | None] = {HUMAN: None, ROBOT: None}

    def _state(self) -> WorldState:
        h, r = self._cars[HUMAN], self._cars[ROBOT]
        col = h is not None and r is not None and self.model.collide(h, r)
        return WorldState(
            human=h, robot=r,
            human_lane=None if h is None else self.model.lane(h.x),
            robot_lane=None if r is None else self.model.lane(r.x),
            collision=col, world_collision=col,
        )

    def reset(self, road_length_m: float, human: CarState, robot: CarState) -> WorldState:
        self._cars = {HUMAN: CarState(*map(float, human)), ROBOT: CarState(*map(float, robot))}
        return self._state()

    def step(self, human_action: Action | None, robot_action: Action | None) -> WorldState:
        for agent, action in ((HUMAN, human_action), (ROBOT, robot_action)):
            car = self._cars[agent]
            if car is None:
                continue
            self._cars[agent] = None if action is None else self.model.step(car, action)
        return self._state()

