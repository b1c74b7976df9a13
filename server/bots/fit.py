"""Fitting the collaborative driver model to one participant's own drives, by likelihood.

A participant's trials give, at every tick the human car was on the road, what it saw (both cars'
states, as stored) and what it did (the action its keys gave, stored with the next tick). Under the
collaborative driver model (server/bots/drivers.py) with selfishness s, reaction delay d (whole
simulation steps) and noise e, with its reflex as the virtual study sets it, the action at tick k is:
the model's own decision on the observation of tick max(k - d, 0) (the first one until it has seen
d), the reflex on that observation and the one before it, and then, with probability e, an action
drawn uniformly from those allowed at the current state. So

    P(action_k | s, d, e) = (1 - e) [decision_k(s, d) moves the car as action_k did]
                            + e * (allowed actions moving the car as action_k did) / (allowed actions)

(actions that move the car alike, e.g. accelerate at top speed and stay, are one observation). The
fit maximises the log-likelihood over a grid of s (`selfishness_grid`) and every d up to
`max_delay_s`, with e at its maximum-likelihood value for each (s, d) (one-dimensional, bounded). The
decision for every grid value of s comes from one search per observation
(server/planning/estimator.py's `grid_q_values`: Q per first action and per grid value, exactly as the
planner values them), and the model's tie-breaking among equally good actions. Several grid values
of s can explain a participant equally well (a plateau): the estimate is the middle of the best
values, and their range is reported with it.

`population_from_fits` turns the participants' estimates into a population file's distribution per
parameter (method of moments: beta for s and e, log-normal for the delay).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from server.bots.drivers import DEFAULT_REFLEX_TTC_S, on_road, preference, reflex_action
from server.planning.estimator import observed_actions
from server.sim.model import N_ACTIONS, Action, CarState, TaskModel
from server.sim.trial import Observation
from study_protocol.schema import Protocol

DEFAULT_GRID = tuple(round(x, 10) for x in np.linspace(0.0, 1.0, 21))
DEFAULT_MAX_DELAY_S = 1.2


@dataclass(frozen=True)
class Track:
    """One trial as the fit reads it: per tick, the time and both cars' states (None: off the road),
    and the human's action taken at that tick (None where it did not act: its last tick on the road,
    or after it left)."""

    road_length_m: float
    human_goal: int
    robot_goal: int
    t: tuple[float, ...]
    human: tuple[CarState | None, ...]
    robot: tuple[CarState | None, ...]
    action: tuple[Action | None, ...]


def track_of_ticks(ticks, road_length_m: float, human_goal: int, robot_goal: int) -> Track:
    """A Track from a trial's ticks (server/sim/trial.py's Tick: tick k+1 records the action taken at k)."""
    acts = [None if t.human_action is None else Action.parse(t.human_action) for t in ticks[1:]] + [None]
    return Track(float(road_length_m), int(human_goal), int(robot_goal), tuple(t.t for t in ticks),
                 tuple(t.human for t in ticks), tuple(t.robot for t in ticks), tuple(acts))


@dataclass
class ParticipantFit:
    participant: str
    selfishness: float  # the middle of the best grid values
    selfishness_range: tuple[float, float]  # the best grid values' range (a plateau of equal likelihood)
    delay_s: float  # d * dt
    noise: float
    log_likelihood: float
    actions: int  # ticks that counted
    matched: float  # share of them the fitted model's decision explains without noise
    table: dict = field(default_factory=dict, repr=False)  # (s, d) -> log-likelihood

    def as_dict(self) -> dict:
        return {"participant": self.participant, "selfishness": self.selfishness,
                "selfishness_low": self.selfishness_range[0], "selfishness_high": self.selfishness_range[1],
                "delay_s": self.delay_s, "noise": self.noise, "log_likelihood": self.log_likelihood,
                "actions": self.actions, "matched": self.matched}


def _effective(model: TaskModel, car: CarState, a: Action) -> Action:
    return a if model.is_allowed(car, a) else Action.STAY


def _decisions(planner, obs: Observation, grid: np.ndarray) -> list[Action]:
    """The collaborative model's decision on `obs` for every grid value of its selfishness."""
    from server.planning import plan
    from server.planning.estimator import grid_q_values

    m = planner.model
    order = preference(obs, m)
    me = on_road(m, obs.me)
    if obs.other is None:  # alone on the road: the planner's own answer, per grid value
        out = []
        for s in grid:
            res = plan(planner, None, me, obs.other_goal, obs.my_goal, float(s), mode="exact")
            best = set(res.optimal_robot_actions)
            out.append(next(a for a in order if a in best))
        return out
    q = grid_q_values(m, me, obs.my_goal, on_road(m, obs.other), obs.other_goal, planner.horizon, grid)
    out = []
    for row in q:
        top = row.max()
        best = {Action(a) for a in range(N_ACTIONS) if np.isfinite(row[a]) and row[a] >= top - planner.tie_tolerance}
        out.append(next(a for a in order if a in best))
    return out


def _noise_mle(matched: np.ndarray, chance: np.ndarray) -> tuple[float, float]:
    """The noise e maximising sum log((1 - e) matched + e chance), and that maximum."""
    from scipy.optimize import minimize_scalar

    def ll(e: float) -> float:
        with np.errstate(divide="ignore"):
            return float(np.log((1 - e) * matched + e * chance).sum())

    if matched.all():
        return 0.0, 0.0
    res = minimize_scalar(lambda e: -ll(e), bounds=(1e-9, 1.0), method="bounded", options={"xatol": 1e-6})
    e = float(res.x)
    return e, ll(e)


def fit_participant(protocol: Protocol, tracks: Iterable[Track], *, participant: str = "",
                    grid: Iterable[float] = DEFAULT_GRID, max_delay_s: float = DEFAULT_MAX_DELAY_S,
                    reflex: bool = True, reflex_ttc_s: float = DEFAULT_REFLEX_TTC_S) -> ParticipantFit:
    """Selfishness, delay and noise of the collaborative model that best explain these drives."""
    from server.planning import PlannerParams

    planner = PlannerParams.from_protocol(protocol)
    m = planner.model
    grid = np.asarray(sorted(set(float(g) for g in grid)), float)
    if len(grid) == 0 or grid.min() < 0 or grid.max() > 1:
        raise ValueError("the selfishness grid must hold values in [0, 1]")
    delays = range(int(math.floor(max_delay_s / m.dt + 1e-9)) + 1)
    matched = {(g, d): [] for g in range(len(grid)) for d in delays}
    chance: list[float] = []
    for tr in tracks:
        obs = [None if h is None else Observation(t, h, r, tr.human_goal, tr.robot_goal, tr.road_length_m)
               for t, h, r in zip(tr.t, tr.human, tr.robot, strict=True)]
        acting = [k for k, a in enumerate(tr.action) if a is not None and obs[k] is not None]
        if not acting:
            continue
        decided: dict[int, list[Action]] = {}
        reacted: dict[tuple[int, Action], Action] = {}
        for k in acting:
            now = obs[k].me
            # the actions that move the car as the one taken did (the estimator's reading of motion)
            alike = observed_actions(m, now, m.step(now, _effective(m, now, tr.action[k])))
            allowed = m.allowed(now)
            chance.append(sum(bool(alike[a]) for a in allowed) / len(allowed))
            for d in delays:
                j = max(k - d, 0)
                if obs[j] is None:
                    j = k
                if j not in decided:
                    decided[j] = _decisions(planner, obs[j], grid)
                for g, action in enumerate(decided[j]):
                    if reflex:
                        key = (j, action)
                        if key not in reacted:
                            before = obs[j - 1] if j > 0 else None
                            r = reflex_action(m, obs[j], before, action, reflex_ttc_s)
                            reacted[key] = action if r is None else r[0]
                        action = reacted[key]
                    matched[(g, d)].append(bool(alike[_effective(m, now, action)]))
    if not chance:
        raise ValueError(f"participant {participant or '?'}: no tick at which the human car acted")
    chance_a = np.asarray(chance)
    table = {}
    for (g, d), hits in matched.items():
        e, ll = _noise_mle(np.asarray(hits, float), chance_a)
        table[(float(grid[g]), d)] = (ll, e, float(np.mean(hits)))
    best_ll = max(v[0] for v in table.values())
    best = [key for key, v in table.items() if v[0] >= best_ll - 1e-9]
    # the delay: the most frequent among the best (ties: the smaller); s: the middle of its best values
    d_counts = {}
    for _, d in best:
        d_counts[d] = d_counts.get(d, 0) + 1
    d_hat = min(d_counts, key=lambda d: (-d_counts[d], d))
    s_best = sorted(s for s, d in best if d == d_hat)
    s_hat = (s_best[0] + s_best[-1]) / 2
    ll, e, share = table[(s_best[len(s_best) // 2], d_hat)]
    return ParticipantFit(participant, s_hat, (s_best[0], s_best[-1]), round(d_hat * m.dt, 9), e, ll, len(chance),
                          share, {k: v[0] for k, v in table.items()})


def _beta_moments(values: np.ndarray) -> dict | float:
    """A beta distribution with the values' mean and variance (a fixed value when they do not vary)."""
    x = np.clip(np.asarray(values, float), 0.005, 0.995)
    mean, var = float(x.mean()), float(x.var(ddof=1)) if len(x) > 1 else 0.0
    if var <= 1e-6:
        return round(float(np.asarray(values).mean()), 6)
    common = mean * (1 - mean) / var - 1
    if common <= 0:  # more spread than a beta of that mean allows: the flattest U shape
        common = 0.2
    return {"dist": "beta", "a": round(mean * common, 6), "b": round((1 - mean) * common, 6)}


def population_from_fits(fits: list[ParticipantFit], *, name: str, description: str, dt: float,
                         max_delay_s: float = DEFAULT_MAX_DELAY_S, reflex: bool = True) -> dict:
    """A population file's data (server/bots/population.py): one collaborative model whose selfishness,
    delay and noise are distributed as the participants' estimates are."""
    if not fits:
        raise ValueError("no participant was fitted")
    s = np.array([f.selfishness for f in fits])
    delay = np.array([f.delay_s for f in fits])
    noise = np.array([f.noise for f in fits])
    logs = np.log(np.maximum(delay, dt / 2))  # a delay of 0 steps: half a step on the log scale
    sigma = float(logs.std(ddof=1)) if len(fits) > 1 else 0.0
    delay_spec = (round(float(np.exp(np.median(logs))), 6) if sigma <= 1e-6 else
                  {"dist": "lognormal", "median": round(float(np.exp(np.median(logs))), 6),
                   "sigma": round(sigma, 6), "low": 0.0, "high": float(max_delay_s)})
    noise_spec = _beta_moments(noise) if noise.max() > 0 else 0.0
    return {"name": name, "description": description,
            "model": [{"name": "collaborative", "weight": 1.0,
                       "params": {"selfishness": _beta_moments(s), "delay_s": delay_spec, "noise": noise_spec,
                                  "reflex": bool(reflex)}}]}


def tracks_from_database(url: str, study_id: int, *, include_simulated: bool = False
                         ) -> dict[str, list[Track]]:
    """Every finished drive (practice included, aborted drives not) of a stored study's participants,
    as Tracks, by participant public id (simulated participants only with `include_simulated`)."""
    from sqlalchemy import select

    from server.db import Database
    from server.db.models import Participant, Tick, Trial

    db = Database(url, pool_size=1)
    out: dict[str, list[Track]] = {}
    try:
        with db.session() as s:
            people = s.scalars(select(Participant).where(Participant.study_id == study_id)
                               .order_by(Participant.id)).all()
            for p in people:
                if p.simulated and not include_simulated:
                    continue
                trials = s.scalars(select(Trial).where(Trial.participant_id == p.id, Trial.outcome.is_not(None),
                                                       Trial.outcome != "aborted").order_by(Trial.index)).all()
                tracks = []
                for tr in trials:
                    ticks = s.scalars(select(Tick).where(Tick.trial_id == tr.id).order_by(Tick.tick)).all()
                    if len(ticks) < 2:
                        continue

                    def car(t, who):
                        y = getattr(t, f"{who}_y")
                        return None if y is None else CarState(y, getattr(t, f"{who}_x"), getattr(t, f"{who}_v"))

                    acts = [None if t.human_action is None else Action.parse(t.human_action) for t in ticks[1:]]
                    tracks.append(Track(float(tr.road_length_m), int(tr.robot_lane), int(tr.human_lane),
                                        tuple(float(t.t) for t in ticks), tuple(car(t, "human") for t in ticks),
                                        tuple(car(t, "robot") for t in ticks), tuple(acts) + (None,)))
                if tracks:
                    out[p.public_id] = tracks
    finally:
        db.dispose()
    return out
