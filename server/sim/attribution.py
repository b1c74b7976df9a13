"""Who caused a collision: the robot, the human, or both, by stated rules of responsibility.

The rules (docs/task_model.md, "Who caused a collision"), in the spirit of responsibility-sensitive
safety (RSS: Shalev-Shwartz, Shammah and Shashua, 2017), with the response time `rho` of the
protocol (`responsibility.response_time_s`) and the task model's one acceleration `a`
(`dynamics.accel_mps2`, braking and speeding up alike). Two cars are *in one band* when their
footprints overlap laterally (`|dx| < W`); then one follows the other, and the *gap* is the bumper to
bumper distance `|dy| - L`. The rear car's *distance is safe* when

    gap >= d_keep(v_rear, v_front) = dv * rho + dv^2 / (2 a),   dv = max(v_rear - v_front, 0),

the distance a rear car needs to stay behind a front car that keeps its speed when it keeps its own
speed for the response time and then brakes at `a`.

1. **Turns** (`turn`): a car must not turn into a car beside it. A contact that closes sideways
   (the cars laterally apart the tick before) breaks this rule for each car whose last step was a
   turn toward the other.
2. **Cut-ins leave room** (`cut-in`): a car that enters the other's band ahead of it must leave the
   rear car a safe distance.
3. **The rear car keeps its distance** (`distance`): in a band, the rear car keeps a safe distance.
   It breaks the rule at a tick its distance is unsafe while it speeds up, or while it neither brakes
   nor is within the response time of the front car's last cut-in or braking (which it is given
   `rho` to answer), and when it enters a band behind the front car at an unsafe distance.
4. **No braking in the way** (`braking`): in a band, the front car does not brake (`decelerate`)
   when after it the rear car's distance is unsafe.
5. **Avoid a collision someone else causes when you can** (`evade`): a car whose distance was made
   unsafe by the other, once the response time has passed, takes an action that avoids the contact
   if one exists that breaks no rule toward the other. This rule does not shift the cause (the other
   car broke a rule first); `avoidable` reports it, and the robot's safety layer keeps it
   (server/planning/safety.py).

The cause is found at the danger's onset, as RSS's blame time: the start of the last unbroken run of
unsafe ticks before the contact (for a sideways contact, the contact itself). It is the car that
first broke one of rules 1-4 from there on while the other had kept them; `both` when both first
broke one at the same tick.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from server.sim.model import Action, CarState, TaskModel

Cause = Literal["robot", "human", "both"]
CAUSES: tuple[str, ...] = ("robot", "human", "both")
RULES: tuple[str, ...] = ("turn", "cut-in", "distance", "braking")
_TURNS = ("left", "right")
# [s] the default response time (the protocol's responsibility.response_time_s)
REACTION_S = 1.0
_EPS = 1e-6  # [m] read-back rounding (SUMO) must not turn a just-safe distance unsafe


@dataclass(frozen=True)
class Breach:
    """One rule broken by one car at one tick."""

    tick: int
    car: str  # "robot" or "human"
    rule: str  # one of RULES


@dataclass(frozen=True)
class Judgement:
    cause: Cause
    breaches: tuple[Breach, ...]  # the first breaches at the danger's onset and after it, in time order
    onset: int  # the tick the danger began (the blame time)
    contact: int  # the first tick of contact


def keep_distance(model: TaskModel, v_rear: float, v_front: float, response_time_s: float) -> float:
    """d_keep [m]: the gap a rear car needs behind a front car that keeps its speed (module docstring)."""
    dv = max(v_rear - v_front, 0.0)
    return dv * response_time_s + dv * dv / (2.0 * model.accel)


def distance_safe(model: TaskModel, rear: CarState, front: CarState, response_time_s: float) -> bool:
    gap = abs(front.y - rear.y) - model.car_length
    return gap >= keep_distance(model, rear.v, front.v, response_time_s) - _EPS


def _turned_toward(me0: CarState, me1: CarState, action: str | None, other0: CarState) -> bool:
    if action not in _TURNS or me1.x == me0.x:
        return False
    return (me1.x - me0.x) * (other0.x - me0.x) > 0


def _apart_laterally(model: TaskModel, h: CarState, r: CarState) -> bool:
    return abs(h.x - r.x) >= model.car_width


def _cause(cars: set[str]) -> Cause:
    return "both" if len(cars) == 2 else next(iter(cars))  # type: ignore[return-value]


def judge(model: TaskModel, ticks: Sequence, response_time_s: float = REACTION_S) -> Judgement | None:
    """The rules applied to the ticks up to the first contact (objects with `human`, `robot` CarStates,
    `human_action`, `robot_action` labels and `collision`, as server.sim.trial.Tick); None without one."""
    k = next((i for i, t in enumerate(ticks) if t.collision and t.human is not None and t.robot is not None), None)
    if k is None:
        return None
    if k == 0 or ticks[k - 1].human is None or ticks[k - 1].robot is None:
        return Judgement("both", (), k, k)  # they started overlapping: nobody moved
    s0, s1 = ticks[k - 1], ticks[k]
    if _apart_laterally(model, s0.human, s0.robot):  # rule 1: the contact closed sideways
        who = {car for car in ("robot", "human")
               if _turned_toward(getattr(s0, car), getattr(s1, car), getattr(s1, f"{car}_action"),
                                 getattr(s0, "human" if car == "robot" else "robot"))}
        breaches = tuple(Breach(k, car, "turn") for car in sorted(who))
        # the danger's onset of a sideways contact: the start of the last run of ticks at which a turn
        # held for the response time could close the lateral gap while the cars overlap (or will,
        # within the response time) along the road
        onset = k
        while onset > 0 and _side_danger(model, ticks[onset - 1], response_time_s):
            onset -= 1
        return Judgement(_cause(who) if who else "both", breaches, onset, k)

    rear, front = ("robot", "human") if s0.robot.y < s0.human.y else ("human", "robot")
    # the band's entry: the first tick j of the run of in-band ticks that ends at the contact
    j = k - 1
    while j > 0 and not _apart_laterally(model, ticks[j - 1].human, ticks[j - 1].robot):
        j -= 1
    onset = k  # the danger's onset: the start of the last unbroken run of unsafe ticks (from j on)
    while onset > j and not _safe_at(model, ticks[onset - 1], rear, front, response_time_s):
        onset -= 1
    breaches = [b for b in _band_breaches(model, ticks, j, k, rear, front, response_time_s) if b.tick >= onset]
    if not breaches:  # the rear car braked all along and still touched: its speed closed the gap
        return Judgement(_cause({rear}), (), onset, k)
    first = breaches[0].tick
    return Judgement(_cause({b.car for b in breaches if b.tick == first}), tuple(breaches), onset, k)


def _side_danger(model: TaskModel, t, response_time_s: float) -> bool:
    if t.human is None or t.robot is None:
        return False
    lateral = abs(t.human.x - t.robot.x) - model.car_width < model.v_lat * response_time_s
    along = abs(t.human.y - t.robot.y) - model.car_length < abs(t.human.v - t.robot.v) * response_time_s
    return lateral and along


def _safe_at(model: TaskModel, t, rear: str, front: str, response_time_s: float) -> bool:
    return distance_safe(model, getattr(t, rear), getattr(t, front), response_time_s)


def _band_breaches(model: TaskModel, ticks: Sequence, j: int, end: int, rear: str, front: str,
                   response_time_s: float) -> list[Breach]:
    """Breaches of rules 2-4 over the in-band ticks j..end (j: the band's entry, or 0)."""
    grace = round(response_time_s / model.dt)
    front_event = 0 if j == 0 else -10 ** 9  # the last tick of the front car's cut-in or braking
    out: list[Breach] = []
    for i in range(j, end + 1):
        t = ticks[i]
        action_f, action_r = getattr(t, f"{front}_action"), getattr(t, f"{rear}_action")
        bad = not _safe_at(model, t, rear, front, response_time_s)
        if i == j and j > 0:  # the entry
            e0 = ticks[j - 1]
            if _turned_toward(getattr(e0, front), getattr(t, front), action_f, getattr(e0, rear)):
                front_event = i
                if bad:
                    out.append(Breach(i, front, "cut-in"))
            if bad and _turned_toward(getattr(e0, rear), getattr(t, rear), action_r, getattr(e0, front)):
                out.append(Breach(i, rear, "distance"))
            continue
        if action_f == Action.DECELERATE.label:
            front_event = i
            if bad:
                out.append(Breach(i, front, "braking"))
        if bad and (action_r == Action.ACCELERATE.label
                    or (action_r != Action.DECELERATE.label and i - front_event >= grace)):
            out.append(Breach(i, rear, "distance"))
    return out


def rule_breaches(model: TaskModel, ticks: Sequence, response_time_s: float = REACTION_S) -> list[Breach]:
    """Every breach of rules 1-4 by either car over a whole drive up to its first contact (not only
    those before a contact), in time order: what a careful driver never does, collision or not."""
    n = next((i for i, t in enumerate(ticks) if t.human is None or t.robot is None), len(ticks))
    last = next((i for i in range(n) if ticks[i].collision), n - 1)
    band = [not _apart_laterally(model, ticks[i].human, ticks[i].robot) for i in range(last + 1)]
    out: list[Breach] = []
    j = 0
    while j <= last:
        if not band[j]:
            j += 1
            continue
        end = j
        while end + 1 <= last and band[end + 1]:
            end += 1
        t0, t1 = ticks[j - 1] if j > 0 else None, ticks[j]
        if t0 is not None and t1.collision:  # a contact that closed sideways: rule 1
            out += [Breach(j, car, "turn") for car in ("human", "robot")
                    if _turned_toward(getattr(t0, car), getattr(t1, car), getattr(t1, f"{car}_action"),
                                      getattr(t0, "human" if car == "robot" else "robot"))]
        else:
            rear, front = ("robot", "human") if t1.robot.y < t1.human.y else ("human", "robot")
            out += _band_breaches(model, ticks, j, end, rear, front, response_time_s)
        j = end + 1
    return sorted(out, key=lambda b: b.tick)


def collision_cause(model: TaskModel, ticks: Sequence, response_time_s: float = REACTION_S) -> Cause | None:
    """The cause of the first collision among `ticks` (see `judge`), or None without one."""
    j = judge(model, ticks, response_time_s)
    return None if j is None else j.cause


def avoidable(model: TaskModel, ticks: Sequence, car: str, response_time_s: float = REACTION_S,
              reaction_s: float = 0.0) -> bool:
    """Rule 5 after the fact: whether `car`, from some tick after the danger's onset plus `reaction_s`
    (0 for the robot, which replans every step; a person's response time for a person), could have
    held one action (speeding up, braking, or a turn away from the other car; a turn
    stops at the road's edge) that keeps it apart from the other car's actual positions up to the
    contact without breaking a rule toward it (a turn toward the other, or braking in its way)."""
    jd = judge(model, ticks, response_time_s)
    if jd is None:
        return False
    other = "human" if car == "robot" else "robot"
    start = min(jd.onset + round(reaction_s / model.dt), jd.contact - 1)
    start = max(start, 0)
    path = [getattr(t, other) for t in ticks[start + 1:jd.contact + 1]]
    for i in range(start, jd.contact):
        me0, other0 = getattr(ticks[i], car), getattr(ticks[i], other)
        if me0 is None or other0 is None:
            continue
        for action in Action:
            if action == Action.STAY:
                continue
            me, ok = me0, True
            for o in path[i - start:]:
                a = action if model.is_allowed(me, action) else Action.STAY
                nxt = model.step(me, a)
                if a in (Action.LEFT, Action.RIGHT) and (nxt.x - me.x) * (o.x - me.x) > 0:
                    ok = False  # a turn toward the other car
                    break
                behind = o.y < me.y and abs(o.x - me.x) < model.car_width
                if a == Action.DECELERATE and behind and not distance_safe(model, o, nxt, response_time_s):
                    ok = False  # braking in its way
                    break
                me = nxt
                if model.collide(me, o):
                    ok = False
                    break
            if ok:
                return True
    return False
