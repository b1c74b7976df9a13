"""Who caused a collision: the robot, the human, or both.

The rule (docs/task_model.md, "Who caused a collision"): the car whose own move closed the last gap
that the other could not have escaped. At the first tick k where the footprints overlap, from the
tick before (k - 1), when they did not:

- If the cars were laterally apart at k - 1 (`|dx| >= W`), the gap closed sideways: to blame is each
  car whose action of step k was a turn toward the other car (both turned toward each other: both).
- Otherwise they were in one lateral band, one behind the other, and the gap closed along the road:
  to blame is the rear car, whose speed closed it, unless the front car entered the band (turned
  into it) at the band's last entry and the rear car could not have escaped from there: then the
  front car cut in too close. The rear car "could have escaped" when, after a driver's reaction time
  (`REACTION_S`, keeping its speed and lane meanwhile, as a participant who has not yet reacted),
  holding one action (braking, or turning either way; a turn stops at the road's edge) keeps it apart
  from the front car's actual positions up to tick k. A rear car that turned into the band behind the
  front car is to blame itself (both cars entering at once: both).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from server.sim.model import Action, CarState, TaskModel

Cause = Literal["robot", "human", "both"]
CAUSES: tuple[str, ...] = ("robot", "human", "both")
_TURNS = ("left", "right")
# [s] a driver's reaction time when judging whether the rear car could have escaped a cut-in (the
# response time of responsibility-sensitive safety); a judgement of the rule, not of the task model
REACTION_S = 1.0


def _turned_toward(me0: CarState, me1: CarState, action: str | None, other0: CarState) -> bool:
    if action not in _TURNS or me1.x == me0.x:
        return False
    return (me1.x - me0.x) * (other0.x - me0.x) > 0


def _apart_laterally(model: TaskModel, h: CarState, r: CarState) -> bool:
    return abs(h.x - r.x) >= model.car_width


def _could_escape(model: TaskModel, rear: CarState, front_path: Sequence[CarState]) -> bool:
    """After the reaction time at its speed, some held action of the rear car keeps it apart from the
    front car along `front_path`."""
    react = round(REACTION_S / model.dt)
    for action in (Action.DECELERATE, Action.LEFT, Action.RIGHT):
        car, ok = rear, True
        for k, front in enumerate(front_path):
            a = Action.STAY if k < react else action
            a = a if model.is_allowed(car, a) else Action.STAY
            car = model.step(car, a)
            if model.collide(car, front):
                ok = False
                break
        if ok:
            return True
    return False


def _blame(robot: bool, human: bool) -> Cause:
    if robot and human:
        return "both"
    return "robot" if robot else "human" if human else "both"


def collision_cause(model: TaskModel, ticks: Sequence) -> Cause | None:
    """The cause of the first collision among `ticks` (objects with `human`, `robot` CarStates and
    `human_action`, `robot_action` labels, as server.sim.trial.Tick), or None without one."""
    k = next((i for i, t in enumerate(ticks) if t.collision and t.human is not None and t.robot is not None), None)
    if k is None:
        return None
    if k == 0:
        return "both"  # they started overlapping: nobody moved
    s0, s1 = ticks[k - 1], ticks[k]
    h0, r0 = s0.human, s0.robot
    if h0 is None or r0 is None:
        return "both"
    if _apart_laterally(model, h0, r0):
        return _blame(_turned_toward(r0, s1.robot, s1.robot_action, h0),
                      _turned_toward(h0, s1.human, s1.human_action, r0))
    robot_rear = r0.y < h0.y
    # The band's last entry: the last tick j <= k - 1 in the band whose tick before was apart.
    j = k - 1
    while j > 0 and not _apart_laterally(model, ticks[j - 1].human, ticks[j - 1].robot):
        j -= 1
    if j == 0:
        return "robot" if robot_rear else "human"
    e0, e1 = ticks[j - 1], ticks[j]
    robot_entered = _turned_toward(e0.robot, e1.robot, e1.robot_action, e0.human)
    human_entered = _turned_toward(e0.human, e1.human, e1.human_action, e0.robot)
    rear_entered, front_entered = (robot_entered, human_entered) if robot_rear else (human_entered, robot_entered)
    if rear_entered:
        return _blame(robot_rear or front_entered, not robot_rear or front_entered)
    if front_entered:
        rear = e1.robot if robot_rear else e1.human
        front_path = [t.human if robot_rear else t.robot for t in ticks[j + 1:k + 1]]
        if not _could_escape(model, rear, front_path):
            return "human" if robot_rear else "robot"
    return "robot" if robot_rear else "human"
