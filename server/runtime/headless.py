"""Run whole trials without a person: a driver model for the human, a controller for the robot."""

from __future__ import annotations

from server.sim.control import Controller
from server.sim.trial import Tick, Trial, TrialResult
from server.sim.world import HUMAN, ROBOT, World
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

# The robot's tie-break generator in a headless trial is seeded with the trial's seed + this (the
# human driver model takes the seed itself); `simulate --db` records it as trials.tiebreak_seed.
ROBOT_SEED_OFFSET = 1


def run_trial(protocol: Protocol, spec: TrialSpec, world: World, human: Controller,
              robot: Controller) -> tuple[TrialResult, list[Tick]]:
    """Run one trial to its end and return its result and every tick."""
    trial = Trial(protocol, spec, world)
    human.reset(spec.seed)
    robot.reset(spec.seed + ROBOT_SEED_OFFSET)
    trial.start()
    while not trial.done:
        ah = human.act(trial.observation(HUMAN)).action if trial.on_road(HUMAN) else None
        info = None
        ar = None
        if trial.on_road(ROBOT):
            decision = robot.act(trial.observation(ROBOT))
            ar, info = decision.action, decision.info
        trial.step(ah, ar, planner=info)
    return trial.result(), trial.ticks


def store_trial(db_url: str, protocol: Protocol, spec: TrialSpec, *, world: str, result: TrialResult,
                ticks: list[Tick], tiebreak_seed: int, label: str) -> int:
    """Store one headless trial (a closed study of its own with one simulated participant) so that
    `merge-study replay` and the export see it; returns the trial's id."""
    from server.db import Database, queries
    from server.runtime import flow

    db = Database(db_url)
    try:
        db.upgrade()
        with db.session() as s:
            study = queries.create_study(s, protocol, seed=spec.seed, status="closed", name=label)
            p = queries.create_participant(s, study, label=label, simulated=True)
            queries.record_consent(s, p)
            queries.set_step(s, p, flow.TRIAL)
            paper = protocol.planner.mode == "paper"
            trial = queries.start_trial(s, p, spec, planner_mode=protocol.planner.mode, world=world,
                                        safety=protocol.planner.safety, tiebreak_seed=tiebreak_seed,
                                        planner_budget_s=protocol.planner.budget_s if paper else None)
            queries.add_ticks(s, trial.id, ticks)
            queries.finish_trial(s, trial.id, result)
            queries.set_step(s, p, "done")
            return trial.id
    finally:
        db.dispose()


def simulate_one(protocol: Protocol, *, world: str, road: float, alpha: float, seed: int, human: str,
                 with_ticks: bool = False, human_params: dict | None = None, db_url: str | None = None) -> dict:
    """The `merge-study simulate` trial: start state drawn from `seed` as the schedule draws it; the
    human driven by the driver model `human` with `human_params` (server/bots/drivers.py). With
    `db_url` the trial is stored too (its id in the summary's `trial_id`), for `merge-study replay`."""
    import dataclasses

    import numpy as np

    from server.bots.drivers import make_driver
    from server.planning import make_robot
    from server.sim.model import TaskModel
    from server.sim.world import make_world
    from study_protocol.schedule import draw_trial
    from study_protocol.schema import Condition

    if road not in protocol.conditions.road_lengths_m:
        raise ValueError(f"--road {road:g} is not one of the protocol's road lengths "
                         f"{protocol.conditions.road_lengths_m}")
    if alpha not in protocol.conditions.alphas:
        raise ValueError(f"--alpha {alpha:g} is not one of the protocol's alphas {protocol.conditions.alphas}")
    spec = draw_trial(protocol, np.random.default_rng(seed), 0, False,
                      Condition(road_length_m=road, alpha=alpha))
    spec = dataclasses.replace(spec, seed=seed)  # the command's seed also seeds tie-breaking
    model = TaskModel.from_protocol(protocol)
    driver = make_driver(human, protocol, **(human_params or {}))
    with make_world(world, model, protocol) as w:
        result, ticks = run_trial(protocol, spec, w, driver, make_robot(protocol, alpha))
    out = {
        "world": world, "human_model": human, "human_params": driver.params(),
        "safety": protocol.planner.safety,
        "condition": {"road_length_m": road, "alpha": alpha},
        "start": {
            "human": {"lane": spec.human_lane, "speed_mps": spec.human_speed_mps, "goal_lane": spec.human_goal},
            "robot": {"lane": spec.robot_lane, "speed_mps": spec.robot_speed_mps, "goal_lane": spec.robot_goal},
        },
        **result.as_dict(),
    }
    if db_url is not None:
        out["trial_id"] = store_trial(db_url, protocol, spec, world=world, result=result, ticks=ticks,
                                      tiebreak_seed=spec.seed + ROBOT_SEED_OFFSET,
                                      label=f"simulate (seed {seed}, {human})")
    if with_ticks:
        out["tick_records"] = [t.as_dict() for t in ticks]
    return out
