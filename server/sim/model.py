"""The double-lane-merge task model, exactly as docs/task_model.md states it.

Scalar functions take and return `CarState`; the `*_arrays` functions are the same rules on numpy
arrays (any broadcastable shapes), which the planner uses to expand whole trees at once. Every
number comes from the protocol through `TaskModel.from_protocol`; none is written here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from study_protocol.schema import Protocol


class Action(IntEnum):
    ACCELERATE = 0
    DECELERATE = 1
    STAY = 2
    RIGHT = 3
    LEFT = 4

    @property
    def label(self) -> str:
        return self.name.lower()

    @classmethod
    def parse(cls, name: str) -> Action:
        try:
            return cls[name.upper()]
        except KeyError:
            raise ValueError(f"unknown action {name!r}; expected one of {', '.join(ACTIONS)}") from None


ACTIONS: tuple[str, ...] = tuple(a.label for a in Action)
N_ACTIONS = len(Action)


class CarState(NamedTuple):
    y: float  # longitudinal position of the car's centre [m], 0 at the start line
    x: float  # lateral position of the centre from the road's right edge [m], grows to the left
    v: float  # longitudinal speed [m/s]


@dataclass(frozen=True)
class TaskModel:
    lanes: int
    lane_width: float  # [m]
    dt: float  # simulation step [s]
    v_max: float  # [m/s]
    v_lat: float  # [m/s]
    accel: float  # [m/s^2]
    car_length: float  # [m]
    car_width: float  # [m]
    gamma: float
    collision_reward: float
    sim_steps_per_planner_step: int

    @classmethod
    def from_protocol(cls, protocol: Protocol) -> TaskModel:
        return cls(
            lanes=protocol.road.lanes,
            lane_width=protocol.road.lane_width_m,
            dt=protocol.dynamics.dt_s,
            v_max=protocol.dynamics.v_max_mps,
            v_lat=protocol.dynamics.v_lat_mps,
            accel=protocol.dynamics.accel_mps2,
            car_length=protocol.car.length_m,
            car_width=protocol.car.width_m,
            gamma=protocol.reward.gamma,
            collision_reward=protocol.reward.collision,
            sim_steps_per_planner_step=protocol.sim_steps_per_planner_step,
        )

    # --- geometry -------------------------------------------------------------------------------
    @property
    def x_min(self) -> float:
        """Lowest lateral position of a car's centre [m]: its right side on the road's right edge."""
        return self.car_width / 2

    @property
    def x_max(self) -> float:
        return self.lanes * self.lane_width - self.car_width / 2

    def lane_centre(self, lane: int) -> float:
        return (lane + 0.5) * self.lane_width

    def lane(self, x: float) -> int:
        return min(max(math.floor(x / self.lane_width), 0), self.lanes - 1)

    def lane_arrays(self, x: np.ndarray) -> np.ndarray:
        return np.clip(np.floor(np.asarray(x) / self.lane_width), 0, self.lanes - 1).astype(np.int64)

    def sublane(self, x: float) -> float:
        """Distance from the centre of the car's lane, as a fraction of half a lane, in [0, 1]."""
        return abs(x - self.lane_centre(self.lane(x))) / (self.lane_width / 2)

    def sublane_arrays(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return np.abs(x - (self.lane_arrays(x) + 0.5) * self.lane_width) / (self.lane_width / 2)

    # --- actions and dynamics -------------------------------------------------------------------
    def allowed(self, car: CarState) -> list[Action]:
        return [a for a in Action if self.is_allowed(car, a)]

    def is_allowed(self, car: CarState, action: Action) -> bool:
        if action == Action.RIGHT:
            return car.x > self.x_min + 1e-9
        if action == Action.LEFT:
            return car.x < self.x_max - 1e-9
        return True

    def allowed_mask_arrays(self, x: np.ndarray) -> np.ndarray:
        """Boolean array of shape x.shape + (5,): which actions are allowed at lateral position x."""
        x = np.asarray(x, dtype=float)
        mask = np.ones(x.shape + (N_ACTIONS,), dtype=bool)
        mask[..., Action.RIGHT] = x > self.x_min + 1e-9
        mask[..., Action.LEFT] = x < self.x_max - 1e-9
        return mask

    def step(self, car: CarState, action: Action) -> CarState:
        """One simulation step of dt. The caller decides allowed-ness (at the action's start)."""
        y, x, v = car
        if action in (Action.RIGHT, Action.LEFT):
            vx = min(v, self.v_lat)
            vy = math.sqrt(max(v * v - vx * vx, 0.0))
            dx = -vx * self.dt if action == Action.RIGHT else vx * self.dt
            return CarState(y + vy * self.dt, min(max(x + dx, self.x_min), self.x_max), v)
        if action == Action.ACCELERATE:
            v2 = min(max(v + self.accel * self.dt, 0.0), self.v_max)
        elif action == Action.DECELERATE:
            v2 = min(max(v - self.accel * self.dt, 0.0), self.v_max)
        else:
            v2 = v
        return CarState(y + v * self.dt, x, v2)

    def step_arrays(self, y: np.ndarray, x: np.ndarray, v: np.ndarray, action: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`step` on arrays; `action` holds Action values and broadcasts against the state."""
        y, x, v, action = np.broadcast_arrays(*(np.asarray(a) for a in (y, x, v, action)))
        turning = (action == Action.RIGHT) | (action == Action.LEFT)
        vx = np.minimum(v, self.v_lat)
        vy = np.sqrt(np.maximum(v * v - vx * vx, 0.0))
        sign = np.where(action == Action.LEFT, 1.0, -1.0)
        y2 = y + np.where(turning, vy, v) * self.dt
        x2 = np.where(turning, np.clip(x + sign * vx * self.dt, self.x_min, self.x_max), x)
        dv = np.where(action == Action.ACCELERATE, self.accel * self.dt,
                      np.where(action == Action.DECELERATE, -self.accel * self.dt, 0.0))
        v2 = np.where(turning, v, np.clip(v + dv, 0.0, self.v_max))
        return y2, x2, v2

    # --- collisions and reward ------------------------------------------------------------------
    def collide(self, a: CarState, b: CarState) -> bool:
        """Footprints overlap: |dy| < L and |dx| < W."""
        return abs(a.y - b.y) < self.car_length and abs(a.x - b.x) < self.car_width

    def collide_arrays(self, ya, xa, yb, xb) -> np.ndarray:
        dy, dx = np.abs(np.asarray(ya) - yb), np.abs(np.asarray(xa) - xb)
        return (dy < self.car_length) & (dx < self.car_width)

    def lane_reward(self, x: float, goal_lane: int) -> float:
        """Reward of a car at lateral position x when there is no collision."""
        if self.lane(x) != goal_lane:
            return 0.0
        return self.gamma * math.exp(-self.sublane(x)) + (1.0 - self.gamma)

    def lane_reward_arrays(self, x: np.ndarray, goal_lane: int) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        r = self.gamma * np.exp(-self.sublane_arrays(x)) + (1.0 - self.gamma)
        return np.where(self.lane_arrays(x) == goal_lane, r, 0.0)

    def reward(self, car: CarState, other: CarState | None, goal_lane: int) -> float:
        """Reward of `car` at this state; `other` is None once the other car has left the road."""
        if other is not None and self.collide(car, other):
            return self.collision_reward
        return self.lane_reward(car.x, goal_lane)

    def planner_step(self, human: CarState, robot: CarState, u_h: Action, u_r: Action
                     ) -> tuple[CarState, CarState, bool]:
        """Both actions held for one planner step: end states, and whether the cars overlapped at any
        of its simulation states (not only the end state)."""
        collided = False
        for _ in range(self.sim_steps_per_planner_step):
            human = self.step(human, u_h)
            robot = self.step(robot, u_r)
            collided = collided or self.collide(human, robot)
        return human, robot, collided
