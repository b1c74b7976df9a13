"""One simulated participant of the virtual study, in the parts the local workers
(server/bots/virtual.py) and the Ray tasks (server/bots/virtual_ray.py) share: its driver (`HumanSpec`),
its public id, one trial played without real time (`play_trial`, `simulate_trial`), its demographics,
the flow steps that store what it did (`store_start`, `begin_next`, `store_trial`), and the whole
participant away from the database (`simulate_participant`, a `Shard`) with its store (`store_shard`).
Both engines import this module; it imports neither."""

from __future__ import annotations

import copy
import hashlib
import json
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from sqlalchemy.orm import Session

from server.bots.drivers import HumanDriver, make_driver
from server.bots.keys import keys_for
from server.bots.response import Answers, ResponseModel, TrackPoint, demographics
from server.db import Database, queries
from server.db.models import Participant
from server.runtime import flow
from server.runtime.keys import action_from_keys, keys_label
from server.sim.control import Controller
from server.sim.model import TaskModel
from server.sim.trial import Tick, Trial, TrialResult
from server.sim.world import HUMAN, ROBOT, World
from server.sim.worlds import make_world
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

if TYPE_CHECKING:
    from server.bots.population import Population


class VirtualStudyError(ValueError):
    """A virtual study that cannot be run as asked (the message says why)."""


@dataclass(frozen=True)
class HumanSpec:
    """A driver model and its parameters (None: the model's default). A simulated participant
    reacts as a driver does: the reflex is on unless `params` turns it off (`reflex=False`)."""

    model: str
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.params.get("reflex") is None:
            object.__setattr__(self, "params", {**self.params, "reflex": True})

    def make(self, protocol: Protocol, task_model: TaskModel | None = None) -> HumanDriver:
        """The driver, on the protocol's task model `task_model` when the caller has built it."""
        return make_driver(self.model, protocol, task_model=task_model, **self.params)

    @property
    def alpha(self) -> float | None:
        """The simulated human's own selfishness (the collaborative model's, default included); None for
        the models that have none."""
        if self.model != "collaborative":
            return None
        value = self.params.get("selfishness")
        return float(value) if value is not None else float(_default_selfishness())

    @property
    def key(self) -> str:
        """Canonical text of the model and its set parameters."""
        return json.dumps({"model": self.model, **{k: v for k, v in sorted(self.params.items()) if v is not None}},
                          sort_keys=True)


def _default_selfishness() -> float:
    import inspect

    from server.bots.drivers import CollaborativeDriver

    return inspect.signature(CollaborativeDriver.__init__).parameters["selfishness"].default


def sub_seed(seed: int, stream: int) -> int:
    """An independent seed for one use (`stream`) of a trial's seed."""
    return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


HUMAN_STREAM, RESPONSE_STREAM, DEMOGRAPHICS_STREAM = 1, 2, 3
# a human-partner trial (issue 29): the partner's driver drawn (PARTNER_STREAM) and seeded (PARTNER_DRIVE_STREAM)
PARTNER_STREAM, PARTNER_DRIVE_STREAM = 4, 5


@dataclass(frozen=True)
class Partners:
    """Where a simulated participant's human partner comes from (issue 29): a second simulated human
    drawn for each human-partner trial from the run's own drivers, seeded from the trial's seed: from
    `population` (the run's population file, its draw on the trial's partner stream), else one of
    `humans` (the run's `--human` models, chosen on that stream; one model: that model). Nobody else
    of the study: the partner is not a participant, has no row and answers no question."""

    humans: tuple[HumanSpec, ...] = ()
    population: Population | None = None

    def draw(self, trial_seed: int) -> HumanSpec:
        seed = sub_seed(trial_seed, PARTNER_STREAM)
        if self.population is not None:
            return HumanSpec(*self.population.draw(seed, 0))
        if not self.humans:
            raise VirtualStudyError("a human-partner trial needs the run's human models or population")
        return self.humans[seed % len(self.humans)]


def participant_public_id(seed: int, human: HumanSpec, world: str, number: int) -> str:
    """The deterministic public id (schedule key) of virtual participant `number`."""
    text = f"virtual-study:{int(seed)}:{human.key}:{world}:{int(number)}"
    return hashlib.sha256(text.encode()).hexdigest()[:32]


# --- one trial, as the server's worker runs it, without real time --------------------------------

def play_trial(protocol: Protocol, model: TaskModel, spec: TrialSpec, world: World, human: Controller,
               robot: Controller | None, snapshots: dict | None = None, partner: Controller | None = None
               ) -> tuple[TrialResult, list[Tick]]:
    """Run one trial to its end. The human's action comes from the keys the driver model holds.
    `snapshots`, when given, receives a copy of the human driver before each of its decisions, by tick
    (for server/runtime/headless.py, `robot_could_avoid`). `partner`: a human-partner trial (issue 29),
    `play_pair`."""
    if partner is not None:
        return play_pair(protocol, model, spec, world, human, partner)
    trial = Trial(protocol, spec, world, model)
    robot.reset(spec.seed)
    human.reset(sub_seed(spec.seed, HUMAN_STREAM))
    trial.start()
    while not trial.done:
        human_action, keys = None, ""
        if trial.on_road(HUMAN):
            if snapshots is not None:
                snapshots[len(trial.ticks) - 1] = copy.deepcopy(human)
            held = keys_for(human.act(trial.observation(HUMAN)).action)
            human_action, keys = action_from_keys(**held), keys_label(held)
        robot_action, info = None, None
        if trial.on_road(ROBOT):
            decision = robot.act(trial.observation(ROBOT))
            robot_action, info = decision.action, decision.info
        trial.step(human_action, robot_action, keys=keys, planner=info)
    return trial.result(), trial.ticks


def _held(driver: Controller, trial: Trial, car: str) -> tuple:
    """The action and keys label of the keys `driver` holds for `car`, from `car`'s own point of view."""
    held = keys_for(driver.act(trial.observation(car)).action)
    return action_from_keys(**held), keys_label(held)


def play_pair(protocol: Protocol, model: TaskModel, spec: TrialSpec, world: World, human: Controller,
              partner: Controller) -> tuple[TrialResult, list[Tick]]:
    """A human-partner trial as the live worker runs a pair's drive (server/runtime/worker.py,
    `_run_pair`), without real time: the participant's driver holds keys for the "human" car, the
    partner's for the "robot" car, both through the server's key rule; no planner runs. The partner
    sees the drive from its own car, as the live server's mirrored frames show it to the second
    participant: `Trial.observation(ROBOT)` is that car's view (it is `me`, its goal is `my_goal`, the
    participant's car is `other`). Each tick records the partner's keys (`partner_keys`; '' once its
    car has left the road), as the live drive records the second participant's."""
    trial = Trial(protocol, spec, world, model)
    human.reset(sub_seed(spec.seed, HUMAN_STREAM))
    partner.reset(sub_seed(spec.seed, PARTNER_DRIVE_STREAM))
    trial.start().partner_keys = ""
    while not trial.done:
        human_action, keys = _held(human, trial, HUMAN) if trial.on_road(HUMAN) else (None, "")
        robot_action, partner_keys = _held(partner, trial, ROBOT) if trial.on_road(ROBOT) else (None, "")
        trial.step(human_action, robot_action, keys=keys, planner=None).partner_keys = partner_keys
    return trial.result(), trial.ticks


def track_of(ticks: list[Tick]) -> list[TrackPoint]:
    return [TrackPoint(t.t, t.human, t.robot) for t in ticks]


# --- one participant, in parts the local workers and the Ray tasks share -------------------------

def person_of(public_id: str) -> dict:
    """The demographics answers of the virtual participant with this public id."""
    rng = np.random.default_rng(sub_seed(int(public_id[:15], 16), DEMOGRAPHICS_STREAM))
    return demographics(rng, [g for g, _ in flow.GENDERS], flow.AGE_MIN, flow.AGE_MAX)


@dataclass
class TrialRecord:
    """One simulated trial: everything stored for it (the trial's row, its ticks, its answers)."""

    index: int
    result: TrialResult
    ticks: list[Tick]
    answers: Answers


def simulate_trial(protocol: Protocol, model: TaskModel, spec: TrialSpec, world: World, driver: Controller,
                   response: ResponseModel, partners: Partners | None = None) -> TrialRecord:
    """Drive one trial and answer its questions; touches no database. A human-partner trial (the
    schedule's `partner` "human") is driven with a simulated partner drawn from `partners` for it."""
    from server.planning import make_robot

    if spec.partner == "human":
        if partners is None:
            raise VirtualStudyError(f"trial {spec.index} has a human partner, but no partners were given")
        partner = partners.draw(spec.seed).make(protocol, model)
        result, ticks = play_pair(protocol, model, spec, world, driver, partner)
    else:
        robot = make_robot(protocol, spec.alpha, adaptive=spec.condition.adaptive, model=model)
        result, ticks = play_trial(protocol, model, spec, world, driver, robot)
    answers = response.answer(model, protocol.questionnaire, track_of(ticks), spec.human_goal, spec.robot_goal,
                              result.collision, np.random.default_rng(sub_seed(spec.seed, RESPONSE_STREAM)))
    return TrialRecord(spec.index, result, ticks, answers)


def _intro_step(s: Session, participant_id: int, person: dict, step: str) -> None:
    """Take one of the steps before the trials, if the participant is at it (a participant added to
    an existing study goes on; a step already taken is skipped)."""
    p = s.get(Participant, participant_id)
    if p.step != step:
        return
    if step == flow.CONSENT:
        flow.consent(s, p, True)
    elif step == flow.DEMOGRAPHICS:
        flow.demographics(s, p, **person)
    else:
        flow.instructions_read(s, p)


INTRO = (flow.CONSENT, flow.DEMOGRAPHICS, flow.INSTRUCTIONS)


def _begin_next(s: Session, participant_id: int, protocol: Protocol, world_kind: str) -> tuple[TrialSpec, int] | None:
    p = s.get(Participant, participant_id)
    if p.step != flow.TRIAL:
        return None
    spec = flow.current_spec(p)
    paper = protocol.planner.mode == "paper"
    return spec, flow.begin_trial(s, p, planner_mode=protocol.planner.mode, world=world_kind,
                                  safety=protocol.planner.safety, tiebreak_seed=spec.seed,
                                  planner_budget_s=protocol.planner.budget_s if paper else None).id


def _end(s: Session, participant_id: int, trial_id: int, record: TrialRecord) -> None:
    queries.add_ticks(s, trial_id, record.ticks)
    queries.finish_trial(s, trial_id, record.result)


def _over(s: Session, participant_id: int, trial_id: int, record: TrialRecord) -> None:
    flow.trial_over(s, s.get(Participant, participant_id), record.index, record.result.outcome)


def _answer(s: Session, participant_id: int, trial_id: int, record: TrialRecord) -> None:
    a = record.answers
    flow.answer(s, s.get(Participant, participant_id), trial_index=record.index, q1=a.q1, q2=a.q2,
                response_time_s=a.response_time_s)


# after a trial, as the session worker (its end) and the questions page (trial_over, the answers) store it
AFTER_TRIAL = (_end, _over, _answer)


def store_start(db: Database, participant_id: int, person: dict) -> None:
    """Consent, demographics and instructions, each in its own transaction as the server's routes do."""
    for step in INTRO:
        with db.session() as s:
            _intro_step(s, participant_id, person, step)


def begin_next(db: Database, participant_id: int, protocol: Protocol, world_kind: str) -> tuple[TrialSpec, int] | None:
    """The participant's next trial and the id of its row, begun; None when the participant drives no more."""
    with db.session() as s:
        return _begin_next(s, participant_id, protocol, world_kind)


def store_trial(db: Database, participant_id: int, trial_id: int, record: TrialRecord) -> None:
    """A begun trial's ticks, end and answers, each part in its own transaction as the server stores them."""
    for part in AFTER_TRIAL:
        with db.session() as s:
            part(s, participant_id, trial_id, record)


@dataclass
class Shard:
    """A participant simulated away from the database (a Ray task): its answers and trials, in order,
    for the main process to store through the same flow (`store_shard`)."""

    participant_id: int
    public_id: str
    person: dict
    trials: list[TrialRecord]
    cpu_s: float  # CPU time of the simulation [s]


def simulate_participant(protocol: Protocol, participant_id: int, public_id: str, specs: list[TrialSpec],
                         world_kind: str, human: HumanSpec, response: ResponseModel,
                         report: Callable[[], None] | None = None, partners: Partners | None = None) -> Shard:
    """Every trial of `specs` for one participant, in a world of its own, without a database.

    The same parts as a local worker's, in the same order, so the stored rows are the same. A
    participant the protocol's eligibility screens out (as `flow.demographics` will) drives nothing."""
    cpu_start = time.process_time()
    model = TaskModel.from_protocol(protocol)  # the participant's one task model: world, driver, robots, trials
    person = person_of(public_id)
    records: list[TrialRecord] = []
    if protocol.eligibility.unmet(age=person["age"], driving_licence=person["driving_licence"]) is None:
        world = make_world(world_kind, model, protocol)
        try:
            driver = human.make(protocol, model)
            for spec in specs:
                records.append(simulate_trial(protocol, model, spec, world, driver, response,
                                              partners or Partners((human,))))
                if report is not None:
                    report()
        finally:
            world.close()
    return Shard(participant_id, public_id, person, records, time.process_time() - cpu_start)


def store_shard(db: Database, shard: Shard, protocol: Protocol, world_kind: str) -> Counter:
    """Store a simulated participant through the same flow steps, in the same order, as a local
    worker does, but in one transaction: a shard is stored whole or not at all, and one commit
    instead of four per trial keeps the one process storing every shard fast. The outcomes stored."""
    outcomes: Counter = Counter()
    with db.session() as s:
        for step in INTRO:
            _intro_step(s, shard.participant_id, shard.person, step)
        for record in shard.trials:
            begun = _begin_next(s, shard.participant_id, protocol, world_kind)
            if begun is None:
                break
            spec, trial_id = begun
            if spec.index != record.index:
                raise VirtualStudyError(f"participant {shard.participant_id} is at trial {spec.index}, "
                                        f"but its shard holds trial {record.index}")
            for part in AFTER_TRIAL:
                part(s, shard.participant_id, trial_id, record)
            outcomes[record.result.outcome] += 1
    return outcomes
