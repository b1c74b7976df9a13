"""The safety layer over the collaborative planner: the robot never drives into a participant.

The collaborative optimum assumes the human will edge aside (in its non-goal lane the human earns 0,
so dodging costs the joint plan nothing), and replanning every simulation step keeps assuming it.
The layer filters the robot's first action; the planner's optimiser is unchanged. Modes
(the protocol's `planner.safety`):

- `none`: the planner as published.
- `one-step`: a robot action passes when, held for one planner step, it keeps the footprints apart at
  every simulation state for every allowed human action held over that step. It does not see a
  human who switches actions within the step, and it rejects every action when the human alone
  could drive into the robot.
- `viable` (default): a robot action passes when, for every allowed human action this simulation
  step, (1) the step causes no collision the robot is responsible for, and (2) the next state lies in
  the robot's safe set, from which holding its lateral position and braking when it follows keeps it
  free of blame whatever the human does, switching at every simulation step. Responsibility is the
  rule of `server/sim/attribution.py` (the car whose own move closed the gap; the rear car on a
  longitudinal closure, unless the front car cut in too close to escape). The safe set:
  * laterally apart (`|dx| >= W`): safe; only a lateral move can close the gap, and the robot holds;
  * in the same lateral band (`|dx| < W`, one behind the other), the robot behind: it must be able to
    stop behind the human braking at most `a`, whatever the human does (`brake_safe`);
  * in the band with the robot ahead: the robot, accelerating, must stay ahead of a human who keeps
    its speed (`coast_safe`: it never brakes in the way of a participant who holds no key); and when
    the robot entered the band by its own move in this step, the human behind must also be able to
    stop behind the robot braking (`brake_safe`: no cut-in too close).
  The set is invariant: from any state in it, braking (behind), accelerating (ahead) or any
  non-lateral action (apart) keeps the next state in it for every human action, so a safe action
  always exists, except where the human's own move put the robot in danger (a human cutting in too
  close).

Choosing (`choose`): among the planner's optimal first actions take a safe one (ties broken as the
planner breaks them); if none is optimal and safe, the safe action of highest plan value (the exact
planner is re-run over the safe first actions only); if no action is safe, the one that keeps the
cars apart longest against every held human action (ties: the planner's choice, then its other
optimal actions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.sim.attribution import REACTION_S
from server.sim.model import N_ACTIONS, Action, CarState, TaskModel

SAFETY_MODES: tuple[str, ...] = ("none", "one-step", "viable")
# [m] added to the footprint in the layer's own tests: read-back rounding in SUMO (< 1e-6 m) must not
# turn a just-safe prediction into a touch.
MARGIN_M = 0.01
_LATERAL = (Action.RIGHT, Action.LEFT)


@dataclass(frozen=True)
class SafetyCheck:
    mode: str
    safe: np.ndarray  # (N_ACTIONS,) bool: allowed robot actions that pass
    allowed: np.ndarray  # (N_ACTIONS,) bool: robot actions allowed at the state

    @property
    def rejected(self) -> tuple[Action, ...]:
        return tuple(Action(a) for a in np.nonzero(self.allowed & ~self.safe)[0])


def _allowed(model: TaskModel, car: CarState) -> np.ndarray:
    return model.allowed_mask_arrays(np.float64(car.x))


def _step(model: TaskModel, car: CarState, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return model.step_arrays(np.float64(car.y), np.float64(car.x), np.float64(car.v), actions)


def _grid(car: CarState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The car's state on a (robot action, human action) grid, to step every action pair at once."""
    return tuple(np.full((N_ACTIONS, N_ACTIONS), c, dtype=float) for c in car)


def one_step_safe(model: TaskModel, human: CarState, robot: CarState) -> SafetyCheck:
    """Robot actions that, held one planner step, stay apart from every held allowed human action."""
    ha, ra = _allowed(model, human), _allowed(model, robot)
    acts = np.arange(N_ACTIONS)
    hy, hx, hv = _grid(human)
    ry, rx, rv = _grid(robot)
    h_act, r_act = acts[None, :], acts[:, None]  # (robot action, human action)
    hit = np.zeros((N_ACTIONS, N_ACTIONS), dtype=bool)
    for _ in range(model.sim_steps_per_planner_step):
        hy, hx, hv = model.step_arrays(hy, hx, hv, h_act)
        ry, rx, rv = model.step_arrays(ry, rx, rv, r_act)
        hit |= (np.abs(hy - ry) < model.car_length + MARGIN_M) & (np.abs(hx - rx) < model.car_width + MARGIN_M)
    safe = ra & ~(hit & ha[None, :]).any(axis=1)
    return SafetyCheck("one-step", safe, ra)


def _lateral_speed_bound(model: TaskModel, v: np.ndarray) -> np.ndarray:
    """The least longitudinal speed a car at speed v can have in one step (turning) [m/s]."""
    vx = np.minimum(v, model.v_lat)
    return np.sqrt(np.maximum(v * v - vx * vx, 0.0))


def _ramp(v0: np.ndarray, dv: float, steps: int, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(car, k) the speed before step k = 0..steps-1 of a car that changes its speed by `dv` a step from
    `v0`, clamped to [lo, hi]: the same float operations as a loop of `v = clip(v + dv)` (an
    accumulated sum is sequential, and a clamp that holds once holds after), so the same bits."""
    out = np.empty((v0.size, steps))
    out[:, 0] = v0.ravel()
    out[:, 1:] = dv
    np.add.accumulate(out, axis=1, out=out)
    if lo is not None:  # the first speed is the car's own, as the loop's first step takes it
        np.maximum(out[:, 1:], lo, out=out[:, 1:])
    if hi is not None:
        np.minimum(out[:, 1:], hi, out=out[:, 1:])
    return out


def _travel(y0: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """(car, k) the position after step k = 1..steps from `y0`, adding each step's increment in turn."""
    out = np.empty((y0.size, increments.shape[1] + 1))
    out[:, 0] = y0.ravel()
    out[:, 1:] = increments
    np.add.accumulate(out, axis=1, out=out)
    return out[:, 1:]


def brake_safe(model: TaskModel, rear_y, rear_v, front_y, front_v) -> np.ndarray:
    """The rear car, braking at `a` from now on, stays at least a car length behind the front car
    whatever the front car does (its least progress: braking at `a` and turning at once), until the
    rear car stops. Arrays broadcast.

    Computed over all steps at once (`_ramp`, `_travel`): the values of the step-by-step recurrence
    (y += v dt, then v = max(v - a dt, 0), each car), bit for bit (tests/planning/test_safety.py)."""
    ry, rv, fy, fv = (np.array(a, dtype=float) for a in np.broadcast_arrays(rear_y, rear_v, front_y, front_v))
    L = model.car_length + MARGIN_M
    ok = fy - ry >= L
    dv = model.accel * model.dt
    steps = int(np.ceil(float(rv.max(initial=0.0)) / dv)) + 1 if rv.size else 0
    if steps == 0:
        return ok
    rear = _travel(ry, _ramp(rv, -dv, steps, lo=0.0) * model.dt)
    front = _travel(fy, _lateral_speed_bound(model, _ramp(fv, -dv, steps, lo=0.0)) * model.dt)
    return ok & (front - rear >= L).all(axis=1).reshape(ok.shape)


def coast_safe(model: TaskModel, front_y, front_v, rear_y, rear_v) -> np.ndarray:
    """The front car, accelerating at `a` from now on (up to v_max), stays at least a car length ahead
    of a rear car that keeps its speed (a participant who holds no key). Arrays broadcast; all steps
    at once, bit for bit the step-by-step recurrence (as `brake_safe`)."""
    fy, fv, ry, rv = (np.array(a, dtype=float) for a in np.broadcast_arrays(front_y, front_v, rear_y, rear_v))
    L = model.car_length + MARGIN_M
    ok = fy - ry >= L
    dv = model.accel * model.dt
    closing = rv > fv
    steps = int(np.ceil(float((rv - fv)[closing].max(initial=0.0)) / dv)) + 1 if closing.any() else 0
    if steps == 0:
        return ok
    front = _travel(fy, _ramp(fv, dv, steps, hi=model.v_max) * model.dt)
    rear = _travel(ry, np.repeat((rv * model.dt).reshape(-1, 1), steps, axis=1))
    return ok & (front - rear >= L).all(axis=1).reshape(ok.shape)


def viable_safe(model: TaskModel, human: CarState, robot: CarState, response_time_s: float = REACTION_S
                ) -> SafetyCheck:
    """Robot actions that keep it blameless this step and leave it in its safe set (module docstring)."""
    ha, ra = _allowed(model, human), _allowed(model, robot)
    acts = np.arange(N_ACTIONS)
    W, L = model.car_width + MARGIN_M, model.car_length + MARGIN_M
    # (robot action, human action)
    ry1, rx1, rv1 = (a[:, None] for a in _step(model, robot, acts))
    hy1, hx1, hv1 = (a[None, :] for a in _step(model, human, acts))
    side = np.sign(human.x - robot.x)  # where the human is, laterally, from the robot
    r_toward = (acts[:, None] == _LATERAL[0]) | (acts[:, None] == _LATERAL[1])
    r_toward = r_toward & (np.sign(rx1 - robot.x) == side) & (side != 0)
    h_toward = ((acts[None, :] == _LATERAL[0]) | (acts[None, :] == _LATERAL[1])) & (np.sign(hx1 - human.x) == -side) \
        & (side != 0)
    was_apart = abs(human.x - robot.x) >= W
    dx1, dy1 = np.abs(hx1 - rx1), np.abs(hy1 - ry1)
    touch = (dx1 < W) & (dy1 < L)
    robot_behind = ry1 < hy1
    if was_apart:  # a touch closes laterally: the robot is to blame when it moved toward the human
        blamed = touch & r_toward
    else:  # a touch closes longitudinally: the rear car is to blame
        blamed = touch & robot_behind
    in_band = (dx1 < W) & ~touch
    entered_by_robot = in_band & was_apart & r_toward  # the robot's move put the cars in one band
    # A band the human entered alone (it cut in) cannot be held against the robot.
    entered_by_human_only = in_band & was_apart & h_toward & ~r_toward
    shape = (N_ACTIONS, N_ACTIONS)
    ry1, rv1, hy1, hv1 = (np.broadcast_to(a, shape) for a in (ry1, rv1, hy1, hv1))
    unsafe_state = np.zeros(shape, dtype=bool)
    follow = in_band & ~entered_by_human_only & robot_behind & ha[None, :] & ra[:, None]
    if follow.any():  # the robot must be able to stop behind the human
        unsafe_state[follow] = ~brake_safe(model, ry1[follow], rv1[follow], hy1[follow], hv1[follow])
    cut_in = in_band & entered_by_robot & ~robot_behind & ha[None, :] & ra[:, None]
    if cut_in.any():  # the human must be able to stop behind the robot
        unsafe_state[cut_in] = ~brake_safe(model, hy1[cut_in], hv1[cut_in], ry1[cut_in], rv1[cut_in])
    lead = in_band & ~entered_by_human_only & ~robot_behind & ha[None, :] & ra[:, None]
    if lead.any():  # and a human who keeps its speed must never reach the robot (no braking in its way)
        unsafe_state[lead] |= ~coast_safe(model, ry1[lead], rv1[lead], hy1[lead], hv1[lead])
    # The rules of responsibility (server/sim/attribution.py) toward the human, at the next state: the
    # robot behind keeps its distance unless it brakes; the robot ahead does not brake in the way; a
    # robot that enters the band leaves the rear car room.
    gap1 = np.abs(hy1 - ry1) - model.car_length
    braking = np.broadcast_to(acts[:, None] == Action.DECELERATE, shape)
    robot_rear_short = gap1 < _keep(model, rv1 - hv1, response_time_s) + MARGIN_M
    human_rear_short = gap1 < _keep(model, hv1 - rv1, response_time_s) + MARGIN_M
    same_band = dx1 < W  # touching included: braking into a human about to hit the robot is braking in its way
    breaks_rule = (in_band & ((robot_behind & robot_rear_short & ~braking) | (~robot_behind & human_rear_short
                                                                            & entered_by_robot))) \
        | (same_band & ~robot_behind & human_rear_short & braking)
    bad = (blamed | unsafe_state | breaks_rule) & ha[None, :]
    safe = ra & ~bad.any(axis=1)
    return SafetyCheck("viable", safe, ra)


def brakes_in_the_way(model: TaskModel, human: CarState, robot: CarState, response_time_s: float = REACTION_S
                      ) -> np.ndarray:
    """(N_ACTIONS,) bool: robot actions that brake in the way of a human behind it in its band (the
    human's distance unsafe after the step, the human keeping its speed)."""
    out = np.zeros(N_ACTIONS, dtype=bool)
    if abs(human.x - robot.x) < model.car_width and human.y < robot.y:
        r1, h1 = model.step(robot, Action.DECELERATE), model.step(human, Action.STAY)
        out[Action.DECELERATE] = h1.y < r1.y and (r1.y - h1.y - model.car_length
                                                  < _keep(model, np.array(h1.v - r1.v), response_time_s))
    return out


def _keep(model: TaskModel, dv: np.ndarray, response_time_s: float) -> np.ndarray:
    """d_keep of server/sim/attribution.py on arrays of closing speeds (rear minus front)."""
    dv = np.maximum(dv, 0.0)
    return dv * response_time_s + dv * dv / (2.0 * model.accel)


def check(mode: str, model: TaskModel, human: CarState, robot: CarState, response_time_s: float = REACTION_S
          ) -> SafetyCheck:
    if mode == "one-step":
        return one_step_safe(model, human, robot)
    if mode == "viable":
        return viable_safe(model, human, robot, response_time_s)
    raise ValueError(f"unknown safety mode {mode!r}; expected one of {', '.join(SAFETY_MODES)}")


def _allowed_here(model: TaskModel, x: np.ndarray, action: np.ndarray) -> np.ndarray:
    return np.take_along_axis(model.allowed_mask_arrays(x), action[..., None], axis=-1)[..., 0]


def apart_steps(model: TaskModel, human: CarState, robot: CarState, steps: int) -> np.ndarray:
    """Per robot action held (turns stop at the road's edge), the fewest simulation steps until the
    footprints touch against every allowed held human action (`steps + 1`: they stay apart)."""
    ha = _allowed(model, human)
    acts = np.arange(N_ACTIONS)
    hy, hx, hv = _grid(human)
    ry, rx, rv = _grid(robot)
    h_act, r_act = np.broadcast_to(acts[None, :], hy.shape), np.broadcast_to(acts[:, None], ry.shape)
    first = np.full((N_ACTIONS, N_ACTIONS), steps + 1)
    for k in range(1, steps + 1):
        h_now = np.where(_allowed_here(model, hx, h_act), h_act, Action.STAY)
        r_now = np.where(_allowed_here(model, rx, r_act), r_act, Action.STAY)
        hy, hx, hv = model.step_arrays(hy, hx, hv, h_now)
        ry, rx, rv = model.step_arrays(ry, rx, rv, r_now)
        hit = (np.abs(hy - ry) < model.car_length) & (np.abs(hx - rx) < model.car_width)
        first = np.where(hit & (first > steps), k, first)
    first = np.where(ha[None, :], first, steps + 1)
    return first.min(axis=1)


# --- the proper response: a human closing on the robot ------------------------------------------

RESPONSE_LABELS = {Action.ACCELERATE: "speed-away", Action.DECELERATE: "brake", Action.LEFT: "steer-away",
                   Action.RIGHT: "steer-away", Action.STAY: "hold"}


def observed_action(model: TaskModel, before: CarState, now: CarState) -> Action:
    """The human's action as the robot sees it: the allowed action whose one step from `before` comes
    nearest `now` (the robot sees motion, not keys)."""
    best, err = Action.STAY, float("inf")
    for a in model.allowed(before):
        nxt = model.step(before, a)
        e = abs(nxt.y - now.y) + abs(nxt.x - now.x) + abs(nxt.v - now.v)
        if e < err - 1e-12:
            best, err = a, e
    return best


def contact_steps(model: TaskModel, human: CarState, human_action: Action, robot: CarState, steps: int,
                  road_length_m: float = float("inf"), robot_actions=tuple(Action)) -> np.ndarray:
    """Per robot action held (turns stop at the road's edge), the first simulation step at which the
    footprints touch while the human holds `human_action` (`steps + 1`: they stay apart; a car that
    has passed the road's end has left it and touches nothing). Scalar steps: for one human path and
    five robot paths of a few steps they are several times faster than numpy's. `robot_actions`: the
    robot actions to follow (the others are left at `steps + 1`)."""
    path, h = [], human
    for _ in range(steps):
        h = model.step(h, human_action if model.is_allowed(h, human_action) else Action.STAY)
        path.append(h)
    L, W = model.car_length + MARGIN_M, model.car_width + MARGIN_M
    first = np.full(N_ACTIONS, steps + 1)
    for a in robot_actions:
        r = robot
        for k, h in enumerate(path, start=1):
            r = model.step(r, a if model.is_allowed(r, a) else Action.STAY)
            if h.y >= road_length_m or r.y >= road_length_m:
                break
            if abs(h.y - r.y) < L and abs(h.x - r.x) < W:
                first[a] = k
                break
    return first


@dataclass(frozen=True)
class Response:
    """The proper response to a human closing on the robot (`proper_response`)."""

    threat: Action  # the human's observed action, held, that reaches the robot
    avoiding: np.ndarray  # (N_ACTIONS,) bool: safe robot actions that keep apart over the look-ahead
    best_apart: np.ndarray  # (N_ACTIONS,) bool: safe robot actions that stay apart longest (none avoids)


def proper_response(model: TaskModel, human_before: CarState | None, human: CarState, robot: CarState,
                    chosen: Action, safe: np.ndarray, lookahead_s: float, road_length_m: float = float("inf")
                    ) -> Response | None:
    """A human closing on the robot: holding the action the robot saw it take (or, behind the robot in
    its band, speeding up), it would reach the robot within `lookahead_s` though the robot kept its lane
    and speed. None when it would not, or when the robot's chosen action already keeps apart from it;
    else the safe actions that keep apart from it (`avoiding`; those that also keep apart from a human
    who keeps its speed first, and of those the ones that stay apart longest against every human
    action held, so that a human who reacts is escaped too), or, when none does, those that stay apart
    longest against it."""
    steps = max(1, round(lookahead_s / model.dt))
    seen = Action.STAY if human_before is None else observed_action(model, human_before, human)
    threats = [seen]
    if human.y < robot.y and abs(human.x - robot.x) < model.car_width and seen != Action.ACCELERATE:
        threats.append(Action.ACCELERATE)  # a human behind in the band may speed up at any tick
    # Whether a threat reaches a robot that keeps its lane and speed decides whether there is one: that
    # one robot path first (most ticks end here), every robot action only when one does.
    if all(contact_steps(model, human, a, robot, steps, road_length_m, (Action.STAY,))[Action.STAY] > steps
           for a in threats):
        return None
    per = {a: contact_steps(model, human, a, robot, steps, road_length_m) for a in threats}
    closing = [a for a in threats if per[a][Action.STAY] <= steps]
    if not closing or all(per[a][chosen] > steps for a in closing):
        return None
    apart = np.logical_and.reduce([per[a] > steps for a in closing]) & safe
    if not apart.any():
        apart = (per[closing[0]] > steps) & safe
    still = per[Action.STAY] if Action.STAY in per else contact_steps(model, human, Action.STAY, robot, steps,
                                                                      road_length_m)
    apart_both = apart & (still > steps)
    avoiding = apart_both if apart_both.any() else apart
    if avoiding.sum() > 1:  # the most robust of them: apart longest against every human action held
        worst = np.where(avoiding, apart_steps(model, human, robot, steps), -1)
        avoiding = worst == worst.max()
    best_apart = np.zeros(N_ACTIONS, dtype=bool)
    if not avoiding.any() and safe.any():
        soonest = np.minimum.reduce([per[a] for a in closing])
        longest = np.where(safe, soonest, -1)
        if longest.max() > soonest[chosen]:
            best_apart = longest == longest.max()
    return Response(closing[0], avoiding, best_apart)
