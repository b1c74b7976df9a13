"""The collaborative planner: the robot maximises R_J = alpha * R_R + (1 - alpha) * R_H.

- `plan(...)`: one planner call (modes `exact`, the default, and `paper`, the published Algorithm 1);
  see server/planning/planner.py, also for planning from the human's point of view.
- `make_robot(protocol, alpha, model=...)`: the robot's `Controller`, replanning at every simulation step,
  on the trial's task model.
"""

from __future__ import annotations

from server.planning.planner import MODES, PlannerParams, PlanResult, plan
from server.planning.robot import PlannerRobot
from server.sim.control import Controller
from server.sim.model import TaskModel
from study_protocol.schema import Adaptive, Protocol

__all__ = ["MODES", "PlanResult", "PlannerParams", "PlannerRobot", "make_robot", "plan"]


def make_robot(protocol: Protocol, alpha: float, mode: str | None = None, seed: int = 0,
               budget_s: float | None = None, adaptive: Adaptive | None = None,
               model: TaskModel | None = None) -> Controller:
    """The planner-driven robot; `mode` defaults to the protocol's (`planner.mode`), `budget_s`
    (paper mode's time budget per call) to the protocol's `planner.budget_s`; `adaptive` (an adaptive
    condition's rule) makes its alpha follow the estimate of the human's selfishness, from `alpha`;
    `model`: the protocol's task model as the trial built it (`TaskModel.from_protocol`; default: built
    here), shared by the planner and the estimator."""
    return PlannerRobot(protocol, alpha, mode=mode, seed=seed, budget_s=budget_s, adaptive=adaptive, model=model)
