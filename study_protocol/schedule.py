"""A participant's schedule: a pure function of (protocol, study seed, participant key).

Everything random about a participant's trials (condition order, start lanes, robot start speed,
robot colour, the planner's tie-breaking seed, the view) is drawn here, so the schedule can be
regenerated and audited after the study from the stored seed and key alone (and, in a design with
the view between participants, the participant's stored view: `between_view` of their join order).

The view (`[view]`) is drawn from a stream of its own (`_rng(seed, key + ":view")`), so a protocol
with a fixed view gets exactly the trials it had before views existed, and adding a view factor
leaves every participant's conditions and start states as they were. The partner factor
(`[conditions] partners`, issue 29) likewise: drawn on `_rng(seed, key + ":partner")` after the rest, so a
protocol with the robot only (the paper) gets exactly its trials, and one with human partners keeps each
participant's conditions, start states and views as the same protocol without them.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, replace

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
    view: str = "top-down"  # "top-down" or "first-person" (study_protocol.schema.VIEWS)
    # who drives the other car: "robot" (the paper), or "human": another participant, paired in the lobby
    # (server/runtime/lobby.py); the condition's alpha is then the robot's should the trial fall back to it
    partner: str = "robot"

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


def _conditions(protocol: Protocol, rng: np.random.Generator, n: int | None = None) -> list[Condition]:
    design = protocol.conditions.all()
    n = protocol.schedule.trials if n is None else n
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


def between_view(protocol: Protocol, study_seed: int, ordinal: int) -> str:
    """The view of the study's participant number ``ordinal`` (0 = the first to join) in a design with
    the view between participants: permuted blocks, so every block of len(views) participants in join
    order holds each view once (the counts never differ by more than one), the order within a block
    drawn from the study seed. For other designs: views[0]."""
    views = protocol.view.views
    if protocol.view.design != "between":
        return views[0]
    return _permuted_block(views, study_seed, ordinal, "view-block")


def _views(protocol: Protocol, rng: np.random.Generator, n: int) -> list[str]:
    """The views of n trials within a participant: each view n // len(views) times, the remainder
    views drawn without replacement, order shuffled."""
    views = protocol.view.views
    reps, rest = divmod(n, len(views))
    chosen = list(range(len(views))) * reps + [int(i) for i in rng.choice(len(views), size=rest, replace=False)]
    return [views[chosen[i]] for i in rng.permutation(len(chosen))]


def _with_views(protocol: Protocol, study_seed: int, participant_key: str, rng: np.random.Generator,
                participant_view: str | None) -> tuple[list[Condition], list[str], list[str]]:
    """(conditions of the analysed trials, their views, the practice trials' views)."""
    v = protocol.view
    n, n_practice = protocol.schedule.trials, protocol.schedule.practice_trials
    if v.design == "fixed":
        return _conditions(protocol, rng), [v.views[0]] * n, [v.views[0]] * n_practice
    vrng = _rng(study_seed, participant_key + ":view")
    if v.design == "between":
        if participant_view is None:  # no stored view (a headless tool): drawn from the key alone
            participant_view = v.views[int(vrng.integers(0, len(v.views)))]
        if participant_view not in v.views:
            raise ValueError(f"view {participant_view!r} is not one of the protocol's views {v.views}")
        return _conditions(protocol, rng), [participant_view] * n, [participant_view] * n_practice
    # within: the views balanced over the analysed trials; with balanced assignment the conditions are
    # balanced within each view too. Practice trials go through the views in the order first met.
    views = _views(protocol, vrng, n)
    if protocol.schedule.assignment == "uniform":
        conds = _conditions(protocol, rng)
    else:
        per_view = {name: iter(_conditions(protocol, rng, views.count(name))) for name in v.views}
        conds = [next(per_view[name]) for name in views]
    first_met = list(dict.fromkeys(views + list(v.views)))
    return conds, views, [first_met[i % len(first_met)] for i in range(n_practice)]


def between_partner(protocol: Protocol, study_seed: int, ordinal: int) -> str:
    """The partner kind of the study's participant number ``ordinal`` (0 = the first to join) with
    [pairing] design "between": permuted blocks over conditions.partners in join order, as
    `between_view` (a stream of its own). For other designs (and robot-only protocols): None's stand-in,
    partners[0]."""
    partners = protocol.conditions.partners
    if not protocol.human_partners or protocol.pairing_settings.design != "between":
        return partners[0]
    return _permuted_block(partners, study_seed, ordinal, "partner-block")


def _permuted_block(levels: list[str], study_seed: int, ordinal: int, stream: str) -> str:
    """The level of participant number ``ordinal`` in permuted blocks of len(levels) in join order,
    each block's order drawn from the study seed on its own stream (``stream:block``)."""
    if ordinal < 0:
        raise ValueError(f"participant ordinal {ordinal} is negative")
    block, position = divmod(int(ordinal), len(levels))
    order = _rng(study_seed, f"{stream}:{block}").permutation(len(levels))
    return levels[int(order[position])]


def _partners(protocol: Protocol, study_seed: int, participant_key: str, n: int,
              participant_partner: str | None) -> list[str]:
    """The partner kinds of the n analysed trials. Within: each kind n // len(partners) times, the
    remainder drawn without replacement, order shuffled (as the views); between: the participant's own
    kind for all (stored at join; drawn from the key when not given, for headless tools)."""
    partners = protocol.conditions.partners
    if partners == ["robot"]:
        return ["robot"] * n
    prng = _rng(study_seed, participant_key + ":partner")
    if protocol.pairing_settings.design == "between":
        if participant_partner is None:
            participant_partner = partners[int(prng.integers(0, len(partners)))]
        if participant_partner not in partners:
            raise ValueError(f"partner {participant_partner!r} is not one of the protocol's partners {partners}")
        return [participant_partner] * n
    reps, rest = divmod(n, len(partners))
    chosen = list(range(len(partners))) * reps + [int(i) for i in prng.choice(len(partners), size=rest,
                                                                             replace=False)]
    return [partners[chosen[i]] for i in prng.permutation(len(chosen))]


def schedule_for(protocol: Protocol, study_seed: int, participant_key: str, *,
                 participant_view: str | None = None, participant_partner: str | None = None) -> list[TrialSpec]:
    """Practice trials first (index 0..), then the analysed trials, in the order they are run.
    ``participant_view``: the participant's stored view in a design with the view between participants;
    ``participant_partner``: their stored partner kind with [pairing] design "between"."""
    trials = _schedule_for(protocol, study_seed, participant_key, participant_view)
    if protocol.conditions.partners == ["robot"]:
        return trials
    n_practice = protocol.schedule.practice_trials
    kinds = _partners(protocol, study_seed, participant_key, len(trials) - n_practice, participant_partner)
    return trials[:n_practice] + [replace(spec, partner=kind) for spec, kind in zip(trials[n_practice:], kinds,
                                                                                    strict=True)]


def _schedule_for(protocol: Protocol, study_seed: int, participant_key: str,
                  participant_view: str | None) -> list[TrialSpec]:
    rng = _rng(study_seed, participant_key)
    conds, views, practice_views = _with_views(protocol, study_seed, participant_key, rng, participant_view)
    trials: list[TrialSpec] = []
    for i in range(protocol.schedule.practice_trials):
        spec = draw_trial(protocol, rng, i, True, protocol.schedule.practice_condition)
        trials.append(replace(spec, view=practice_views[i]))
    for cond, view in zip(conds, views, strict=True):
        trials.append(replace(draw_trial(protocol, rng, len(trials), False, cond), view=view))
    return trials
