"""A participant's schedule: a pure function of (protocol, study seed, participant key).

Everything random about a participant's trials (condition order, start lanes, robot start speed,
robot colour, the planner's tie-breaking seed) is drawn here, so the schedule can be regenerated
and audited after the study from the stored seed and key alone.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np

from study_protocol.schema import Condition, Protocol


@dataclass(frozen=True)
class TrialSpec:
    index: int  # 0 = first practice trial; analysed trials follow
    practice: bool
    road_length_m: float
    alpha: float
    seed: int  # seeds the planner's tie-breaking and any bot drawing in this trial
    human_lane: int
    robot_lane: int
    human_speed_mps: float
    robot_speed_mps: float
    robot_colour: str
    # An adaptive condition's rule (complement, match, fixed; None: a fixed alpha). `alpha` is then the
    # robot's alpha at the start of the drive: the rule applied to the prior mean (fixed: its alpha).
    adaptive: str | None = None

    @property
    def human_goal(self) -> int:
        return self.robot_lane

    @property
    def robot_goal(self) -> int:
        return self.human_lane

    @property
    def condition(self) -> Condition:
        if self.adaptive is None:
            return Condition(road_length_m=self.road_length_m, alpha=self.alpha)
        return Condition(road_length_m=self.road_length_m, alpha="adaptive", rule=self.adaptive,
                         fixed_alpha=self.alpha if self.adaptive == "fixed" else None)

    @property
    def level(self) -> float | str:
        """The condition's alpha level: the alpha, or the adaptive label (e.g. adaptive-complement)."""
        return self.condition.level

    def as_dict(self) -> dict:
        return asdict(self)


def _rng(study_seed: int, participant_key: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{int(study_seed)}:{participant_key}".encode()).digest()
    return np.random.default_rng(np.random.SeedSequence(int.from_bytes(digest[:16], "big")))


def _conditions(protocol: Protocol, rng: np.random.Generator) -> list[Condition]:
    design = protocol.conditions.all()
    n = protocol.schedule.trials
    if protocol.schedule.assignment == "uniform":
        picks = rng.integers(0, len(design), size=n)
        return [design[i] for i in picks]
    # balanced: whole replications of the design, then a random subset for the remainder
    reps, rest = divmod(n, len(design))
    chosen = list(range(len(design))) * reps + list(rng.choice(len(design), size=rest, replace=False))
    order = rng.permutation(len(chosen))
    return [design[chosen[i]] for i in order]


def start_alpha(protocol: Protocol, cond: Condition) -> float:
    """The robot's alpha at the start of a drive: the condition's, or its adaptive rule applied to the
    prior mean of the estimate (server/planning/estimator.py)."""
    a = cond.adaptive
    if a is None:
        return float(cond.alpha)
    e = protocol.estimator
    prior = np.full(len(e.grid), 1.0) if e.prior is None else np.asarray(e.prior, dtype=float)
    mean = float(prior @ np.asarray(e.grid) / prior.sum())
    return round(a.robot_alpha(mean), 9)


def draw_trial(protocol: Protocol, rng: np.random.Generator, index: int, practice: bool,
               cond: Condition) -> TrialSpec:
    """One trial's start state (lanes, robot speed, colour, seed) drawn from the protocol's
    distributions: the one place they are drawn, for schedules and for single headless trials."""
    s = protocol.start
    human_lane = int(rng.integers(0, protocol.road.lanes))
    robot_lane = 1 - human_lane if protocol.road.lanes == 2 else int(rng.integers(0, protocol.road.lanes))
    speed = float(np.clip(rng.normal(s.robot_speed_mean_mps, s.robot_speed_sd_mps),
                          s.robot_speed_min_mps, s.robot_speed_max_mps))
    colour = s.robot_palette[int(rng.integers(0, len(s.robot_palette)))]
    return TrialSpec(
        index=index, practice=practice, road_length_m=cond.road_length_m, alpha=start_alpha(protocol, cond),
        adaptive=cond.rule,
        seed=int(rng.integers(0, 2**31 - 1)), human_lane=human_lane, robot_lane=robot_lane,
        human_speed_mps=s.human_speed_mps, robot_speed_mps=round(speed, 6), robot_colour=colour,
    )


def schedule_for(protocol: Protocol, study_seed: int, participant_key: str) -> list[TrialSpec]:
    """Practice trials first (index 0..), then the analysed trials, in the order they are run."""
    rng = _rng(study_seed, participant_key)
    conds = _conditions(protocol, rng)
    trials: list[TrialSpec] = []
    for i in range(protocol.schedule.practice_trials):
        trials.append(draw_trial(protocol, rng, i, True, protocol.schedule.practice_condition))
    for cond in conds:
        trials.append(draw_trial(protocol, rng, len(trials), False, cond))
    return trials
