"""`plan`: one call of the collaborative planner, in either mode, with its report.

The planner maximises R_J = alpha * R_R + (1 - alpha) * R_H over joint (human, robot) plans under
the task model (docs/task_model.md) and returns the first robot action of an optimal plan.

Planning for the human instead (a collaborative human driver model): the function is symmetric in
the two cars except that it returns the first action of the car passed as `robot` and weights that
car's reward by `alpha`. So pass the human's car as `robot` and the robot's car as `human`, with
their goals swapped accordingly, and `alpha` = the weight the human puts on its own reward; the
`robot_action` of the result is then the human's action and `human_action` the predicted robot's.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from server.planning import exact, paper
from server.planning.tree import CarTree
from server.sim.model import Action, CarState, TaskModel
from study_protocol.schema import Protocol

MODES = ("exact", "paper")


@dataclass(frozen=True)
class PlannerParams:
    """What a planner call needs from the protocol: the task model and the planner's settings."""

    model: TaskModel
    horizon: int  # planner steps
    budget_s: float  # time budget of one call in `paper` mode, as the authors ran it [s]
    tie_tolerance: float  # values within this are equal
    tie_breaking: str  # "random" or "first"
    mode: str  # "exact" or "paper"

    @classmethod
    def from_protocol(cls, protocol: Protocol, *, model: TaskModel | None = None) -> PlannerParams:
        """The protocol's planner settings; `model`: the protocol's task model when the caller has built
        it (`TaskModel.from_protocol(protocol)`, once per trial), else built here."""
        p = protocol.planner
        return cls(model=model or TaskModel.from_protocol(protocol), horizon=p.horizon_steps, budget_s=p.budget_s,
                   tie_tolerance=p.tie_tolerance, tie_breaking=p.tie_breaking, mode=p.mode)


@dataclass(frozen=True)
class PlanResult:
    robot_action: Action  # the chosen first robot action
    human_action: Action  # first human action of the optimal joint plan the robot follows (stay: no human)
    value: float  # R_J of that plan over the horizon
    optimal_robot_actions: tuple[Action, ...]  # sorted; every first robot action of an optimal plan
    exact: bool  # the value is proven optimal (False: `paper` mode ran out of its budget)
    nodes: int  # joint nodes (exact: node pairs and completions) examined
    elapsed_ms: float

    def as_dict(self) -> dict:
        return {
            "robot_action": self.robot_action.label,
            "human_action": self.human_action.label,
            "value": self.value,
            "optimal_robot_actions": sorted(a.label for a in self.optimal_robot_actions),
            "exact": self.exact,
            "nodes": self.nodes,
            "elapsed_ms": self.elapsed_ms,
        }


def _params(protocol_or_params: Protocol | PlannerParams) -> PlannerParams:
    if isinstance(protocol_or_params, PlannerParams):
        return protocol_or_params
    return PlannerParams.from_protocol(protocol_or_params)


_ROAD_SLACK = 1e-6  # [m], [m/s]: read-back rounding tolerated and clamped; more is an error


def _on_road(model: TaskModel, car: CarState, name: str) -> CarState:
    """The car as the planner's model holds it: centre on the road, speed in [0, v_max]."""
    y, x, v = (float(c) for c in car)
    if not all(np.isfinite((y, x, v))):
        raise ValueError(f"{name} state {tuple(car)} is not finite")
    if not model.x_min - _ROAD_SLACK <= x <= model.x_max + _ROAD_SLACK:
        raise ValueError(f"{name} x = {x} m is off the road: the centre is kept in "
                         f"[{model.x_min:g}, {model.x_max:g}] m")
    if not -_ROAD_SLACK <= v <= model.v_max + _ROAD_SLACK:
        raise ValueError(f"{name} v = {v} m/s is outside [0, {model.v_max:g}] m/s")
    return CarState(y, min(max(x, model.x_min), model.x_max), min(max(v, 0.0), model.v_max))


def _choose(optimal: tuple[Action, ...], tie_breaking: str, rng: np.random.Generator | None) -> Action:
    if len(optimal) == 1 or tie_breaking == "first" or rng is None:
        return optimal[0]
    return optimal[int(rng.integers(len(optimal)))]


def plan(protocol_or_params: Protocol | PlannerParams, human: CarState | None, robot: CarState,
         human_goal: int, robot_goal: int, alpha: float, horizon: int | None = None, mode: str = "exact",
         rng: np.random.Generator | None = None, budget_s: float | None = None,
         first_mask: np.ndarray | None = None) -> PlanResult:
    """Plan the robot's next action from this state.

    `human` is None once the human has left the road: the robot then plans alone, maximising its own
    reward (the value reported is R_J = alpha * R_R). `rng` breaks ties between optimal first robot
    actions (None: the first in action order). `budget_s` limits `paper` mode (None: no budget,
    the search runs to its end); `exact` mode always runs to its end. `first_mask` (N_ACTIONS bools)
    restricts the first robot action (the safety layer's safe set, server/planning/safety.py); the
    optimum and the optimal first actions are then those of the restricted problem.
    """
    params = _params(protocol_or_params)
    if mode not in MODES:
        raise ValueError(f"unknown planner mode {mode!r}; expected one of {', '.join(MODES)}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha {alpha} is outside [0, 1]")
    n = params.horizon if horizon is None else int(horizon)
    if n < 1:
        raise ValueError(f"horizon {n} must be at least 1 planner step")
    model, tol = params.model, params.tie_tolerance
    for goal, name in ((robot_goal, "robot_goal"), (human_goal, "human_goal")):
        if not 0 <= goal < model.lanes:
            raise ValueError(f"{name} {goal} is not a lane index 0..{model.lanes - 1}")
    start = time.perf_counter()
    robot = _on_road(model, robot, "robot")
    human = None if human is None else _on_road(model, human, "human")
    if human is None:
        tr = CarTree(model, robot, robot_goal, n)
        values, nodes = exact.search_alone(tr)
        if first_mask is not None:
            values = np.where(np.asarray(first_mask, dtype=bool), values, -np.inf)
        best = float(values.max())
        optimal = tuple(Action(a) for a in np.nonzero((values >= best - tol) & np.isfinite(values))[0])
        chosen = _choose(optimal, params.tie_breaking, rng)
        return PlanResult(robot_action=chosen, human_action=Action.STAY, value=alpha * best,
                          optimal_robot_actions=optimal, exact=True, nodes=int(nodes),
                          elapsed_ms=(time.perf_counter() - start) * 1e3)
    th, tr = CarTree.pair(model, human, human_goal, robot, robot_goal, n)
    if mode == "exact":
        out = exact.search(model, th, tr, alpha, tol, first_mask)
        proven = True
    else:
        deadline = None if budget_s is None else start + budget_s
        out = paper.search(model, th, tr, alpha, tol, deadline, first_mask)
        proven = out.proven
    values = out.action_values
    optimal = tuple(Action(a) for a in np.nonzero((values >= out.value - tol) & np.isfinite(values))[0])
    if not optimal and first_mask is not None:  # paper mode ran out of time before a permitted plan
        optimal = tuple(Action(a) for a in np.nonzero(first_mask)[0])
    chosen = _choose(optimal, params.tie_breaking, rng)
    first_h = int(out.human_first[chosen])
    return PlanResult(robot_action=chosen, human_action=Action(first_h) if first_h >= 0 else Action.STAY,
                      value=float(out.value), optimal_robot_actions=optimal, exact=proven, nodes=int(out.nodes),
                      elapsed_ms=(time.perf_counter() - start) * 1e3)
