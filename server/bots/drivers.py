"""Human driver models. Each is a pure function of (observation, its own memory, a seeded random
generator) -> action, wrapped as a `Controller`: `reset(seed)` clears the memory and seeds the
generator, `act(obs)` gives the action for the current tick. The same objects drive the human car in
the virtual study, in the session bot (which rebuilds observations from the server's frames) and in
`merge-study simulate`.

Every model has two imperfections and a reflex, all parameters (on the command line of `bot`,
`virtual-study` and `simulate`):
- `delay_s` (default 0.3 s): the reaction delay. The model decides on the observation it had
  `delay_s` ago, rounded to whole simulation steps (half up: 0.3 s at dt = 0.2 s is 2 steps); until
  it has seen that many, on its first observation.
- `noise` (default 0): the probability that, at a tick, the decided action is replaced by an action
  drawn uniformly from those allowed at the current state. Noise has its own random stream, so the
  same seed gives the same decisions with and without it.
- `reflex` (default off here, on in the session bot and the virtual study: see `HumanSpec`) and
  `reflex_ttc_s` (default 1 s): brake or steer away when a collision is imminent. On the same
  delayed observation as the model (and the one a step before it, from which it reads the other
  car's longitudinal and lateral speed), it predicts the time to contact: its own car holding the
  model's action, by the task model's dynamics, against the other car's footprint moving on at the
  speeds it saw. If the footprints would touch within `reflex_ttc_s`, it takes whichever of braking
  (`decelerate`) and the turn away from the other car (both turns when level) keeps them apart
  longest over twice that time, ties in that order; the model's own action stays when neither does
  better. Without a car in sight, or with contact further off, the model's action stands. Noise
  applies after the reflex. With the reflex off, `keep` is the participant who holds still.
- `hesitate_s` (default 0: never): how long [s] the driver holds its lane after it sees the other car
  reverse its lateral motion (a turn one way after a turn the other way, with or without straight
  ticks between; read, like everything else, on the delayed observation from the other car's
  lateral speed against the observation before it). Until `hesitate_s` after the reversal it seemed
  to see, a turn the model decides becomes `stay`; its speed actions stand, the reflex still acts on
  the result, and noise still applies after. A person unsure what the other car will do next waits
  for it to make up its mind (the paper's participants failed most often against the alpha-0 robot,
  which keeps changing its mind); each new reversal starts the wait again.
Ties between equally good actions are broken by a fixed preference (stay, the turn toward the goal
lane, accelerate, decelerate, the turn away from it): a person does not touch the pedals without a
reason. The models:

`collaborative` (parameters `selfishness`, default 0.5; `min_speed_mps`, default 0): plans with the
collaborative planner (server.planning.plan, exact mode) as if it were the robot, with the roles
swapped: it maximises `selfishness * R_own + (1 - selfishness) * R_other` over joint plans of the
planner's horizon and drives the first own action of an optimal plan, replanning at every tick. 1 is
a person who only cares for themself but expects the other car to cooperate; 0 one who only cares
for the other car. The task's reward has no term for progress, so the planner may yield down to a
standstill and stay there (a timeout); `min_speed_mps` is the person who keeps moving: it does not
brake below that speed (a `decelerate` that would take it below becomes `stay`), and below it a
`stay` becomes `accelerate` (turns stand).

`selfish` (parameter `horizon`, planner steps, default the protocol's planner horizon): plans for its
own reward only, assuming the other car keeps its speed and lane. It enumerates all its own plans of
`horizon` planner steps (each action held for one planner step), scores each with the task model's
reward (a planner step whose simulation states overlap the other car's predicted footprint earns the
collision reward) and drives the first action of a best plan, replanning at every tick.

`gap` (parameters `min_gap_m`, default 8 m; `signal_s`, default 1 s; `min_speed_mps`, default 5 m/s;
`centre_tolerance_m`, default derived from the delay): a rule-based driver. It signals for `signal_s`
(it does not turn), then waits for a longitudinal gap of at least `min_gap_m` (bumper to bumper) to
the other car whenever that car's footprint reaches into the goal lane, accelerating when the other
car is behind and braking (not below `min_speed_mps`) when it is ahead or level and at least as
fast, to open the gap; then it turns, and stops turning whenever the gap closes again. In the goal
lane it steers to within `centre_tolerance_m` of the lane centre (by default wide enough that the
delay cannot make it oscillate) and keeps its speed.

`keep`: keeps its lane and speed: always `stay`.

`merge` (scripted, for tests and `merge-study simulate`; no delay by default): turns toward the goal
lane's centre from the first tick, then keeps lane and speed.
"""

from __future__ import annotations

import inspect
import math
from collections import deque
from functools import cache

import numpy as np

from server.sim.control import Controller, Decision
from server.sim.model import N_ACTIONS, Action, CarState, TaskModel
from server.sim.trial import Observation
from study_protocol.schema import Protocol

DEFAULT_DELAY_S = 0.3  # [s]
DEFAULT_REFLEX_TTC_S = 1.0  # [s] time to contact below which the reflex acts
TURNING_MPS = 0.05  # [m/s] lateral speed above which the other car is seen turning (hesitate_s)


@cache
def _paper_protocol() -> Protocol:
    from study_protocol import load_protocol

    return load_protocol()


def delay_steps(delay_s: float, dt: float) -> int:
    """A reaction delay in whole simulation steps, rounded half up (0.3 s at 0.2 s: 2 steps)."""
    return int(math.floor(delay_s / dt + 0.5 + 1e-9))


def preference(obs: Observation, model: TaskModel) -> tuple[Action, ...]:
    """The order in which tied actions are preferred (see the module docstring)."""
    toward = Action.LEFT if model.lane_centre(obs.my_goal) > obs.me.x else Action.RIGHT
    away = Action.RIGHT if toward == Action.LEFT else Action.LEFT
    return (Action.STAY, toward, Action.ACCELERATE, Action.DECELERATE, away)


def prefer(optimal, obs: Observation, model: TaskModel) -> Action:
    """The preferred one of several equally good actions."""
    optimal = set(optimal)
    return next(a for a in preference(obs, model) if a in optimal)


def on_road(model: TaskModel, car: CarState) -> CarState:
    """A car read back from a world (or a frame rounded to 0.1 mm) can stray from the road by
    rounding; the planner's model keeps the centre on the road."""
    return CarState(car.y, min(max(car.x, model.x_min), model.x_max), min(max(car.v, 0.0), model.v_max))


class HumanDriver(Controller):
    """A driver model: `decide` on the delayed observation, the reflex on the same observation, then
    noise on the decided action."""

    name = "human"

    def __init__(self, model: TaskModel, *, delay_s: float = DEFAULT_DELAY_S, noise: float = 0.0,
                 reflex: bool = False, reflex_ttc_s: float = DEFAULT_REFLEX_TTC_S, hesitate_s: float = 0.0):
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError(f"delay_s {delay_s!r} must be a non-negative number of seconds")
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise {noise!r} must be a probability in [0, 1]")
        if not isinstance(reflex, bool):
            raise ValueError(f"reflex {reflex!r} must be true or false")
        if not (math.isfinite(reflex_ttc_s) and reflex_ttc_s > 0):
            raise ValueError(f"reflex_ttc_s {reflex_ttc_s!r} must be a positive number of seconds")
        if not (math.isfinite(hesitate_s) and hesitate_s >= 0):
            raise ValueError(f"hesitate_s {hesitate_s!r} must be a non-negative number of seconds")
        self.model = model
        self.delay_s = float(delay_s)
        self.noise = float(noise)
        self.reflex = reflex
        self.reflex_ttc_s = float(reflex_ttc_s)
        self.hesitate_s = float(hesitate_s)
        self.delay_ticks = delay_steps(self.delay_s, model.dt)
        self.reset(0)

    def reset(self, seed: int) -> None:
        decide_seq, noise_seq = np.random.SeedSequence(int(seed)).spawn(2)
        self.rng = np.random.default_rng(decide_seq)
        self._noise_rng = np.random.default_rng(noise_seq)
        # the delayed observation and the one before it (the reflex reads speeds from the two)
        self._seen: deque[Observation] = deque(maxlen=self.delay_ticks + 2)
        self.memory: dict = {}
        self._other_turn = 0  # the direction of the other car's last turn seen (+1 left, -1 right)
        self._hold_until = -math.inf  # [s] of observation time: hesitating before it (hesitate_s)
        self._read_t = -math.inf  # [s] the latest observation read for reversals

    def act(self, obs: Observation) -> Decision:
        self._seen.append(obs)
        i = max(len(self._seen) - 1 - self.delay_ticks, 0)
        seen = self._seen[i]
        before = self._seen[i - 1] if i > 0 else None
        action, info = self.decide(seen)
        if self.hesitate_s > 0.0 and self._hesitates(seen, before) and action in (Action.LEFT, Action.RIGHT):
            action, info = Action.STAY, {**(info or {}), "hesitate": True}
        if self.reflex:
            reaction = reflex_action(self.model, seen, before, action, self.reflex_ttc_s)
            if reaction is not None:
                action, ttc = reaction
                info = {**(info or {}), "reflex": action.label, "ttc_s": ttc}
        if self.noise > 0.0 and self._noise_rng.random() < self.noise:
            allowed = self.model.allowed(obs.me)
            action = allowed[int(self._noise_rng.integers(len(allowed)))]
            info = {**(info or {}), "noise": True}
        return Decision(action, info)

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        """The model's action for what it sees (the observation `delay_s` ago)."""
        raise NotImplementedError

    def _hesitates(self, seen: Observation, before: Observation | None) -> bool:
        """Whether the driver is still waiting after a reversal of the other car's lateral motion
        (see `hesitate_s` in the module docstring); a seen observation is read once."""
        if seen.t > self._read_t:
            self._read_t = seen.t
            if seen.other is not None:
                vx = other_velocity(self.model, seen, before)[1]
                turn = 1 if vx > TURNING_MPS else -1 if vx < -TURNING_MPS else 0
                if turn:
                    if self._other_turn and turn != self._other_turn:
                        self._hold_until = seen.t + self.hesitate_s
                    self._other_turn = turn
        return seen.t < self._hold_until - 1e-9

    def params(self) -> dict:
        """The model's parameters, as make_driver takes them."""
        return {name: getattr(self, name) for name in parameter_names(type(self))}


def other_velocity(model: TaskModel, obs: Observation, before: Observation | None) -> tuple[float, float]:
    """The other car's longitudinal and lateral speed [m/s] as seen from two successive observations
    (from one: its speed, no lateral motion)."""
    o = obs.other
    if before is None or before.other is None or obs.t <= before.t:
        return o.v, 0.0
    dt = obs.t - before.t
    return (o.y - before.other.y) / dt, (o.x - before.other.x) / dt


def margin(model: TaskModel, a: CarState, b: CarState) -> float:
    """How far [m] the two footprints are apart along the axis that separates them most; below 0
    they overlap (as `TaskModel.collide` counts it)."""
    return max(abs(a.y - b.y) - model.car_length, abs(a.x - b.x) - model.car_width)


def time_to_contact(model: TaskModel, me: CarState, action: Action, other: CarState, other_vy: float,
                    other_vx: float, horizon_s: float) -> float:
    """When [s] the two footprints first touch, this car holding `action` (the task model's dynamics;
    an action not allowed is `stay`, as a trial replaces it) and the other moving on at
    (other_vy, other_vx) within the road; interpolated linearly between simulation steps. inf when
    they do not touch within `horizon_s`."""
    gap = margin(model, me, other)
    if gap < 0:
        return 0.0
    oy, ox = other.y, other.x
    for k in range(1, int(math.floor(horizon_s / model.dt + 1e-9)) + 1):
        me = model.step(me, action if model.is_allowed(me, action) else Action.STAY)
        oy += other_vy * model.dt
        ox = min(max(ox + other_vx * model.dt, model.x_min), model.x_max)
        new_gap = margin(model, me, CarState(oy, ox, other.v))
        if new_gap < 0:
            return (k - 1 + gap / (gap - new_gap)) * model.dt
        gap = new_gap
    return math.inf


def reflex_action(model: TaskModel, obs: Observation, before: Observation | None, action: Action,
                  ttc_s: float) -> tuple[Action, float] | None:
    """The reflex (see the module docstring): the action that replaces `action` with the time to
    contact it leaves [s] (inf: none within twice `ttc_s`), or None when contact is not imminent or
    no reflex does better."""
    if obs.other is None:
        return None
    me = on_road(model, obs.me)
    vy, vx = other_velocity(model, obs, before)
    now = time_to_contact(model, me, action, obs.other, vy, vx, ttc_s)
    if now > ttc_s + 1e-9:
        return None
    if obs.other.x > me.x:
        away = (Action.RIGHT,)
    elif obs.other.x < me.x:
        away = (Action.LEFT,)
    else:
        away = (Action.RIGHT, Action.LEFT)
    look = 2 * ttc_s
    best, best_ttc = action, time_to_contact(model, me, action, obs.other, vy, vx, look)
    for candidate in (Action.DECELERATE, *away):
        if candidate == action or not model.is_allowed(me, candidate):
            continue
        t = time_to_contact(model, me, candidate, obs.other, vy, vx, look)
        if t > best_ttc + 1e-9:
            best, best_ttc = candidate, t
    return None if best == action else (best, best_ttc)


class KeepDriver(HumanDriver):
    """Keeps its lane and speed."""

    name = "keep"

    def __init__(self, model: TaskModel | None = None, **common):
        super().__init__(model or TaskModel.from_protocol(_paper_protocol()), **common)

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        return Action.STAY, None


def steer(model: TaskModel, x: float, target: float, tolerance: float) -> Action | None:
    """The turn that brings lateral position x toward target, or None when within tolerance [m]."""
    if abs(x - target) < tolerance:
        return None
    return Action.LEFT if target > x else Action.RIGHT


class MergeDriver(HumanDriver):
    """Turns toward the goal lane's centre from the first tick, then keeps lane and speed."""

    name = "merge"

    def __init__(self, model: TaskModel, *, delay_s: float = 0.0, **common):
        super().__init__(model, delay_s=delay_s, **common)

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        step = min(obs.me.v, self.model.v_lat) * self.model.dt
        turn = steer(self.model, obs.me.x, self.model.lane_centre(obs.my_goal), step / 2 + 1e-9)
        return (turn or Action.STAY), None


class CollaborativeDriver(HumanDriver):
    """The collaborative planner from the human's seat, with its own selfishness factor."""

    name = "collaborative"

    def __init__(self, protocol: Protocol, task_model: TaskModel | None = None, *, selfishness: float = 0.5,
                 min_speed_mps: float = 0.0, **common):
        """`task_model`: the protocol's task model when the caller has built it (one per trial); default:
        built here from the protocol."""
        from server.planning import PlannerParams

        if not 0.0 <= selfishness <= 1.0:
            raise ValueError(f"selfishness {selfishness!r} must be in [0, 1]")
        if not (math.isfinite(min_speed_mps) and min_speed_mps >= 0):
            raise ValueError(f"min_speed_mps {min_speed_mps!r} must be a non-negative number")
        self.selfishness = float(selfishness)
        self.min_speed_mps = float(min_speed_mps)
        self.planner = PlannerParams.from_protocol(protocol, model=task_model)
        super().__init__(self.planner.model, **common)

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        from server.planning import plan

        m = self.model
        other = None if obs.other is None else on_road(m, obs.other)
        # roles swapped: the planner's "robot" is this driver, its "human" the other car
        result = plan(self.planner, other, on_road(m, obs.me), obs.other_goal, obs.my_goal, self.selfishness,
                      mode="exact")
        action = prefer(result.optimal_robot_actions, obs, m)
        info = {"value": result.value, "predicted_other": result.human_action.label}
        if self.min_speed_mps > 0.0:
            kept = keep_moving(m, obs.me.v, action, self.min_speed_mps)
            if kept != action:
                action, info = kept, {**info, "keep_moving": True}
        return action, info


def keep_moving(model: TaskModel, v: float, action: Action, min_speed_mps: float) -> Action:
    """`action` for a driver who keeps moving at `min_speed_mps` at least (see `collaborative`; 0: as is)."""
    if min_speed_mps <= 0.0:
        return action
    if action == Action.DECELERATE and v - model.accel * model.dt < min_speed_mps - 1e-9:
        return Action.STAY if v >= min_speed_mps - 1e-9 else Action.ACCELERATE
    if action == Action.STAY and v < min_speed_mps - 1e-9:
        return Action.ACCELERATE
    return action


def own_plan_values(model: TaskModel, me: CarState, goal: int, other: CarState | None, horizon: int
                    ) -> np.ndarray:
    """Best own reward over `horizon` planner steps per first action (-inf: not allowed), with the
    other car assumed to keep its speed and lane (None: it has left the road)."""
    steps = model.sim_steps_per_planner_step
    y, x, v = np.array([me.y]), np.array([me.x]), np.array([me.v])
    value, first = np.zeros(1), np.zeros(1, dtype=np.int64)
    oy = None if other is None else float(other.y)
    for k in range(horizon):
        src, act = np.nonzero(model.allowed_mask_arrays(x))
        y, x, v, value = y[src], x[src], v[src], value[src]
        first = act if k == 0 else first[src]
        collided = np.zeros(len(src), dtype=bool)
        for _ in range(steps):
            y, x, v = model.step_arrays(y, x, v, act)
            if oy is not None:
                oy = oy + other.v * model.dt  # as the model steps a car that stays
                collided |= model.collide_arrays(y, x, oy, other.x)
        value = value + np.where(collided, model.collision_reward, model.lane_reward_arrays(x, goal))
    best = np.full(N_ACTIONS, -np.inf)
    np.maximum.at(best, first, value)
    return best


class SelfishDriver(HumanDriver):
    """Best plan for its own reward, predicting that the other car keeps its speed and lane."""

    name = "selfish"

    def __init__(self, protocol: Protocol, task_model: TaskModel | None = None, *, horizon: int | None = None,
                 **common):
        """`task_model`: the protocol's task model when the caller has built it (one per trial)."""
        self.horizon = int(protocol.planner.horizon_steps if horizon is None else horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon {horizon!r} must be at least 1 planner step")
        self.tie_tolerance = protocol.planner.tie_tolerance
        super().__init__(task_model or TaskModel.from_protocol(protocol), **common)

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        m = self.model
        other = None if obs.other is None else on_road(m, obs.other)
        values = own_plan_values(m, on_road(m, obs.me), obs.my_goal, other, self.horizon)
        best = float(values.max())
        optimal = [Action(a) for a in np.nonzero(values >= best - self.tie_tolerance)[0]]
        return prefer(optimal, obs, m), {"value": best}


class GapDriver(HumanDriver):
    """Signals, waits for a gap of at least `min_gap_m` in the goal lane (opening it), then turns."""

    name = "gap"

    def __init__(self, model: TaskModel, *, min_gap_m: float = 8.0, signal_s: float = 1.0,
                 min_speed_mps: float = 5.0, centre_tolerance_m: float | None = None, **common):
        for name, value in (("min_gap_m", min_gap_m), ("signal_s", signal_s), ("min_speed_mps", min_speed_mps)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} {value!r} must be a non-negative number")
        self.min_gap_m, self.signal_s, self.min_speed_mps = float(min_gap_m), float(signal_s), float(min_speed_mps)
        super().__init__(model, **common)
        if centre_tolerance_m is None:
            # wider than the lateral travel during the delay plus one step: settles without oscillating
            centre_tolerance_m = (self.delay_ticks + 1) * model.v_lat * model.dt / 2 + 0.05
        self.centre_tolerance_m = float(centre_tolerance_m)

    def gap(self, obs: Observation) -> float:
        """Bumper-to-bumper distance [m] to the other car when its footprint reaches into the goal
        lane; infinite when it does not (or it has left the road)."""
        o, m = obs.other, self.model
        if o is None:
            return math.inf
        lo, hi = obs.my_goal * m.lane_width, (obs.my_goal + 1) * m.lane_width
        if o.x + m.car_width / 2 <= lo or o.x - m.car_width / 2 >= hi:
            return math.inf
        return abs(o.y - obs.me.y) - m.car_length

    def _open_gap(self, obs: Observation) -> Action:
        me, o = obs.me, obs.other
        behind = o.y < me.y or (o.y == me.y and o.v < me.v)
        if behind:
            return Action.ACCELERATE
        return Action.DECELERATE if me.v - self.model.accel * self.model.dt >= self.min_speed_mps else Action.STAY

    def decide(self, obs: Observation) -> tuple[Action, dict | None]:
        m = self.model
        signal_since = self.memory.setdefault("signal_since", obs.t)
        in_goal = m.lane(obs.me.x) == obs.my_goal
        gap = self.gap(obs)
        gap_ok = gap >= self.min_gap_m
        info = {"gap_m": gap, "signal": not in_goal}
        if in_goal:
            turn = steer(m, obs.me.x, m.lane_centre(obs.my_goal), self.centre_tolerance_m)
            return (turn if turn is not None and gap_ok else Action.STAY), info
        if not gap_ok:
            return self._open_gap(obs), info
        if obs.t - signal_since < self.signal_s - 1e-9:
            return Action.STAY, info
        return (Action.LEFT if m.lane_centre(obs.my_goal) > obs.me.x else Action.RIGHT), info


_CLASSES: dict[str, type[HumanDriver]] = {
    "collaborative": CollaborativeDriver,
    "selfish": SelfishDriver,
    "gap": GapDriver,
    "keep": KeepDriver,
    "merge": MergeDriver,
}
HUMAN_MODELS: tuple[str, ...] = ("collaborative", "selfish", "gap", "keep")  # the simulated people
DRIVERS: tuple[str, ...] = tuple(_CLASSES)
_NEEDS_PROTOCOL = (CollaborativeDriver, SelfishDriver)


def parameter_names(cls: type[HumanDriver]) -> tuple[str, ...]:
    """The keyword parameters a driver class takes (its model parameters): its own, then those of
    every model (delay, noise, reflex) that it passes on to HumanDriver."""
    names: list[str] = []
    for c in (cls, HumanDriver):
        params = inspect.signature(c.__init__).parameters.values()
        names += [p.name for p in params if p.kind == inspect.Parameter.KEYWORD_ONLY and p.name not in names]
        if not any(p.kind == inspect.Parameter.VAR_KEYWORD for p in params):
            break
    return tuple(names)


def parameters_of(name: str) -> tuple[str, ...]:
    """The parameters of the driver model `name`."""
    if name not in _CLASSES:
        raise ValueError(f"unknown human model {name!r}; expected one of {', '.join(DRIVERS)}")
    return parameter_names(_CLASSES[name])


def make_driver(name: str, model_or_protocol: TaskModel | Protocol, *, task_model: TaskModel | None = None,
                **params) -> HumanDriver:
    """The driver model `name` with these parameters (unknown parameters are refused).

    The planning models need the protocol (planner settings); given only a task model they use the
    paper protocol's planner settings with that task model's dynamics. `task_model`, with a protocol:
    its task model (`TaskModel.from_protocol`) when the caller has built it, as a trial does once for
    its world, its robot and its driver; default: built here.
    """
    cls = _CLASSES.get(name)
    if cls is None:
        raise ValueError(f"unknown human model {name!r}; expected one of {', '.join(DRIVERS)}")
    allowed = parameter_names(cls)
    unknown = sorted(set(params) - set(allowed))
    if unknown:
        raise ValueError(f"the {name!r} model has no parameter {', '.join(unknown)}; "
                         f"its parameters: {', '.join(allowed)}")
    params = {k: v for k, v in params.items() if v is not None}
    if isinstance(model_or_protocol, Protocol):
        protocol, model = model_or_protocol, task_model or TaskModel.from_protocol(model_or_protocol)
    elif task_model is not None:
        raise ValueError("task_model goes with a protocol: given a task model, pass it alone")
    else:
        protocol, model = None, model_or_protocol
    if cls in _NEEDS_PROTOCOL:
        if protocol is None:
            return cls(_with_model(_paper_protocol(), model), **params)
        return cls(protocol, model, **params)
    return cls(model, **params)


def _with_model(protocol: Protocol, model: TaskModel) -> Protocol:
    """`protocol` with the dynamics, geometry and reward of `model`."""
    return protocol.model_copy(update={
        "road": protocol.road.model_copy(update={"lanes": model.lanes, "lane_width_m": model.lane_width}),
        "car": protocol.car.model_copy(update={"length_m": model.car_length, "width_m": model.car_width}),
        "dynamics": protocol.dynamics.model_copy(update={"dt_s": model.dt, "v_max_mps": model.v_max,
                                                         "v_lat_mps": model.v_lat, "accel_mps2": model.accel}),
        "reward": protocol.reward.model_copy(update={"gamma": model.gamma, "collision": model.collision_reward}),
        "planner": protocol.planner.model_copy(update={
            "step_s": model.sim_steps_per_planner_step * model.dt}),
    })
