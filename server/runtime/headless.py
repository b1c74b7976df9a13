"""Run whole trials without a person: a driver model for the human, a controller for the robot."""

from __future__ import annotations

import copy

from server.sim.attribution import REACTION_S, distance_safe, judge
from server.sim.control import Controller
from server.sim.model import Action, TaskModel
from server.sim.trial import Observation, Tick, Trial, TrialResult
from server.sim.world import HUMAN, ROBOT, World
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

# The robot's tie-break generator in a headless trial is seeded with the trial's seed + this (the
# human driver model takes the seed itself); `simulate --db` records it as trials.tiebreak_seed.
ROBOT_SEED_OFFSET = 1


def run_trial(protocol: Protocol, spec: TrialSpec, world: World, human: Controller,
              robot: Controller, *, model: TaskModel | None = None) -> tuple[TrialResult, list[Tick]]:
    """Run one trial to its end and return its result and every tick. `model`: the protocol's task model
    when the caller has built it (the one its world, robot and driver were made with)."""
    trial = Trial(protocol, spec, world, model)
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


def run_trial_with_snapshots(protocol: Protocol, spec: TrialSpec, world: World, human: Controller,
                             robot: Controller, *, model: TaskModel | None = None
                             ) -> tuple[TrialResult, list[Tick], dict[int, Controller]]:
    """`run_trial`, keeping a copy of the human controller as it was before it acted at every tick (for
    `robot_could_avoid`, which replays the human's reactions to another robot action)."""
    trial = Trial(protocol, spec, world, model)
    human.reset(spec.seed)
    robot.reset(spec.seed + ROBOT_SEED_OFFSET)
    trial.start()
    snaps: dict[int, Controller] = {}
    while not trial.done:
        ah = None
        if trial.on_road(HUMAN):
            snaps[len(trial.ticks) - 1] = copy.deepcopy(human)
            ah = human.act(trial.observation(HUMAN)).action
        info = ar = None
        if trial.on_road(ROBOT):
            decision = robot.act(trial.observation(ROBOT))
            ar, info = decision.action, decision.info
        trial.step(ah, ar, planner=info)
    return trial.result(), trial.ticks, snaps


def robot_could_avoid(model: TaskModel, spec: TrialSpec, ticks: list[Tick], snaps: dict[int, Controller],
                      response_time_s: float = REACTION_S, time_cap_s: float = 40.0) -> bool:
    """Whether the robot could have avoided a collision without breaking a rule toward the human: from
    some tick between the danger's onset and the contact (server/sim/attribution.py, `judge`), holding
    one action (turns stop at the road's edge) that never turns toward the human nor brakes in its
    way, against the human as it would have reacted (its controller's copy from that tick, on the task
    model's dynamics), the cars stay apart for good: until a car leaves the road, or to the time cap.
    False without a collision."""
    jd = judge(model, ticks, response_time_s)
    if jd is None:
        return False
    end = max(jd.contact, round(time_cap_s / model.dt))
    for i in range(jd.onset, jd.contact):
        if i not in snaps or ticks[i].human is None or ticks[i].robot is None:
            continue
        for action in Action:
            human, h, r, ok = copy.deepcopy(snaps[i]), ticks[i].human, ticks[i].robot, True
            for k in range(i, end):
                obs = Observation(t=round(k * model.dt, 9), me=h, other=r, my_goal=spec.human_goal,
                                  other_goal=spec.robot_goal, road_length_m=spec.road_length_m)
                ah = human.act(obs).action
                ah = ah if model.is_allowed(h, ah) else Action.STAY
                ar = action if model.is_allowed(r, action) else Action.STAY
                r1, h1 = model.step(r, ar), model.step(h, ah)
                if ar in (Action.LEFT, Action.RIGHT) and (r1.x - r.x) * (h.x - r.x) > 0:
                    ok = False  # a turn toward the human
                    break
                in_band_behind = h.y < r.y and abs(h.x - r.x) < model.car_width
                if ar == Action.DECELERATE and in_band_behind and not distance_safe(model, h1, r1, response_time_s):
                    ok = False  # braking in its way
                    break
                if model.collide(h1, r1):
                    ok = False
                    break
                h, r = h1, r1
                if h.y >= spec.road_length_m or r.y >= spec.road_length_m:
                    break
            if ok:
                return True
    return False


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
    from server.sim.worlds import make_world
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
    model = TaskModel.from_protocol(protocol)  # the trial's one task model: its world, driver, robot, record
    driver = make_driver(human, protocol, task_model=model, **(human_params or {}))
    with make_world(world, model, protocol) as w:
        result, ticks = run_trial(protocol, spec, w, driver, make_robot(protocol, alpha, model=model), model=model)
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
