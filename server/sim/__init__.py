"""The task model of docs/task_model.md and the worlds that run it (SUMO and kinematic)."""

from server.sim.model import ACTIONS, Action, CarState, TaskModel

__all__ = ["ACTIONS", "Action", "CarState", "TaskModel"]
