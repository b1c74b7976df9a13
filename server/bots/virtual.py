"""The virtual study: simulated participants through the same protocol, schedule, flow and storage as
real ones, without the server and without real time.

The main process creates the study (or takes an existing one) and its participants, flagged
simulated; worker processes (spawned, one world each: libsumo holds one simulation per process) each
walk participants through `server.runtime.flow` exactly as the server's routes and session worker do:
consent, demographics, instructions, then for every trial of the participant's schedule
`begin_trial`, the trial stepped to its end (the driver model holds keys, the keys give the human's
action as the server maps them, the planner drives the robot), `add_ticks`, `finish_trial`,
`trial_over` and the answers of the response model. With the Ray engine (server/bots/virtual_ray.py)
Ray tasks run the same parts away from the database (`simulate_participant`) and this process stores
what they return through the same flow (`store_shard`).

Several human models (`--human gap,keep`): participant k of the run drives with model k mod n, in the
order given (the command's list), and its row records its model (the label `virtual:MODEL` and, for
the collaborative model, its `human_alpha`); both engines assign them alike.

Reproducible: the study seed is `--seed`, every participant's public id (the key of its schedule) is
derived from the seed, the human model with its parameters, the world and the participant's number,
and every trial seeds the robot (as the server does) and the driver and response model from the
trial's seed. So the same seed gives the same trials, whatever the number of jobs. (The planner's
`paper` mode has a time budget and is not reproducible; the protocol's default `exact` mode is. Each
trial records its tie-break seed and budget, so `merge-study replay` checks it either way:
server/runtime/replay.py.)
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue as queue_module
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from sqlalchemy import func, select

from server.bots.drivers import DRIVERS

# one participant's shared parts (server/bots/participant.py); HumanSpec, VirtualStudyError, play_trial,
# participant_public_id, sub_seed, Shard, simulate_participant and store_shard also for this module's callers
from server.bots.participant import (  # noqa: F401
    HumanSpec,
    Partners,
    Shard,
    VirtualStudyError,
    begin_next,
    participant_public_id,
    person_of,
    play_trial,
    simulate_participant,
    simulate_trial,
    store_shard,
    store_start,
    store_trial,
    sub_seed,
)
from server.bots.population import Population
from server.bots.response import ResponseModel
from server.db import Database, queries
from server.db.models import Participant
from server.runtime import flow
from server.sim.model import TaskModel
from server.sim.world import World
from server.sim.worlds import make_world
from study_protocol.loader import protocol_hash
from study_protocol.schema import Protocol

WORLDS = ("sumo", "kinematic")


# --- the main process: the study and its participants ----------------------------------------

def humans_list(human: HumanSpec | list[HumanSpec] | tuple[HumanSpec, ...]) -> list[HumanSpec]:
    """The human models of a run, in order (one model: a list of one)."""
    humans = [human] if isinstance(human, HumanSpec) else list(human)
    if not humans:
        raise VirtualStudyError("--human names no model")
    return humans


def assign(humans: list[HumanSpec], participants: int) -> list[HumanSpec]:
    """The human model of each participant of a run: participant k gets `humans[k % len(humans)]`."""
    return [humans[k % len(humans)] for k in range(participants)]


def population_humans(population: Population, seed: int, numbers) -> list[HumanSpec]:
    """The driver of each virtual participant `number` of a study with seed `seed`, drawn from `population`
    (its own stream per participant: server/bots/population.py)."""
    return [HumanSpec(*population.draw(seed, number)) for number in numbers]


def recorded_params(human: HumanSpec) -> dict:
    """What a virtual participant's row records of its driver: the model and the parameters set or drawn."""
    return {"model": human.model, **{k: v for k, v in sorted(human.params.items()) if v is not None}}


def prepare(db: Database, protocol: Protocol | None, *, participants: int,
            human: HumanSpec | list[HumanSpec] | None, world: str, seed: int,
            study_id: int | None = None, population: Population | None = None) -> tuple[int, list[int]]:
    """Create the study (or take `study_id`) and its virtual participants; their ids, in order.
    With several human models, participant k of this run gets model k mod n (`assign`); with a
    `population`, participant number k of the study draws its own model and parameters from it (the
    numbers go on where an existing study's participants end). Each row records its driver
    (`human_params`); `humans_of` reads them back."""
    if (population is None) == (human is None):
        raise VirtualStudyError("give either human models or a population")
    if participants < 1:
        raise VirtualStudyError("--participants must be at least 1")
    if world not in WORLDS:
        raise VirtualStudyError(f"--world must be one of {', '.join(WORLDS)}")
    humans = humans_list(human) if population is None else []
    for h in humans:
        if h.model not in DRIVERS:
            raise VirtualStudyError(f"unknown human model {h.model!r}; expected one of {', '.join(DRIVERS)}")
    with db.session() as s:
        if study_id is None:
            if protocol is None:
                raise VirtualStudyError("a new study needs a protocol")
            # closed: a virtual study takes no people through its link
            if population is None:
                reflexes = {bool(h.params.get("reflex")) for h in humans}
                reflex = "reflex mixed" if len(reflexes) > 1 else ("reflex on" if reflexes.pop() else "reflex off")
                models = ",".join(dict.fromkeys(h.model for h in humans))
                name = f"virtual study (seed {seed}, {models}, {reflex})"
            else:
                name = f"virtual study (seed {seed}, population {population.name})"
            study = queries.create_study(s, protocol, seed=seed, status="closed", name=name[:200])
            first = 0
        else:
            study = queries.study_by_id(s, study_id)
            if study is None:
                raise VirtualStudyError(f"no study with id {study_id}")
            first = s.scalar(select(func.count()).select_from(Participant)
                             .where(Participant.study_id == study.id)) or 0
        numbers = range(first, first + participants)
        drivers = assign(humans, participants) if population is None else population_humans(population, seed, numbers)
        ids = []
        for number, human in zip(numbers, drivers, strict=True):
            public_id = participant_public_id(seed, human, world, number)
            if queries.participant_by_public_id(s, public_id) is not None:
                raise VirtualStudyError(
                    f"this database already holds virtual participant {number} of seed {seed} with this human "
                    f"model and world; use another --seed or --db")
            p = queries.create_participant(s, study, label=f"virtual:{human.model}", simulated=True,
                                           human_alpha=human.alpha, human_params=recorded_params(human))
            p.public_id = public_id
            s.flush()
            ids.append(p.id)
        return study.id, ids


def humans_of(db: Database, participant_ids: list[int]) -> list[HumanSpec]:
    """The driver each virtual participant's row records (`prepare`), in the order of `participant_ids`."""
    with db.session() as s:
        rows = {p.id: p for p in s.scalars(select(Participant).where(Participant.id.in_(participant_ids)))}
        out = []
        for pid in participant_ids:
            recorded = json.loads(rows[pid].human_params)
            out.append(HumanSpec(recorded.pop("model"), recorded))
        return out


# --- the local worker processes --------------------------------------------------------------------

class _Worker:
    """The state of one worker process: its database, its world (each participant brings its human)."""

    def __init__(self, db_url: str, world: str, response: ResponseModel, progress, partners: Partners | None = None):
        self.db = Database(db_url, pool_size=1)
        self.world_kind = world
        self.response = response
        self.progress = progress
        self.partners = partners  # where human-partner trials draw their simulated partner (issue 29)
        self._world: World | None = None
        self._world_key: str | None = None

    def world_for(self, protocol: Protocol, model: TaskModel) -> World:
        """The worker's world for this protocol (`model`: its task model), kept while the protocol is."""
        key = protocol_hash(protocol)
        if self._world is None or self._world_key != key:
            if self._world is not None:
                self._world.close()
            self._world = make_world(self.world_kind, model, protocol)
            self._world_key = key
        return self._world

    def _report(self, *msg) -> None:
        if self.progress is not None:
            self.progress.put(msg)

    def run_participant(self, participant_id: int, human: HumanSpec) -> dict:
        """Walk one participant, driven by `human`, through the flow, storing each step as it is taken."""
        cpu_start = time.process_time()
        with self.db.session() as s:
            p = s.get(Participant, participant_id)
            protocol = flow.protocol_of(p)
            public_id = p.public_id
        model = TaskModel.from_protocol(protocol)  # the participant's one task model
        world = self.world_for(protocol, model)
        driver = human.make(protocol, model)
        partners = self.partners or Partners((human,))
        store_start(self.db, participant_id, person_of(public_id))
        outcomes: Counter = Counter()
        while (begun := begin_next(self.db, participant_id, protocol, self.world_kind)) is not None:
            spec, trial_id = begun
            record = simulate_trial(protocol, model, spec, world, driver, self.response, partners)
            store_trial(self.db, participant_id, trial_id, record)
            outcomes[record.result.outcome] += 1
            self._report("trial", participant_id)
        return {"participant_id": participant_id, "public_id": public_id, "outcomes": dict(outcomes),
                "cpu_s": time.process_time() - cpu_start}


_worker: _Worker | None = None


def _init_worker(db_url: str, world: str, response: ResponseModel, progress, partners: Partners | None = None) -> None:
    global _worker
    _worker = _Worker(db_url, world, response, progress, partners)


def _run_participant(job: tuple[int, HumanSpec]) -> dict:
    assert _worker is not None, "the worker was not initialised"
    return _worker.run_participant(*job)


@dataclass
class VirtualStudyResult:
    study_id: int
    participant_ids: list[int]
    trials: int
    outcomes: dict[str, int]
    seconds: float  # wall-clock time of the runs [s]
    jobs: int
    cpu_seconds: float = 0.0  # CPU time of the workers running participants [s]
    human_params: dict = field(default_factory=dict)  # every parameter of the (first) driver model, defaults too
    # every model of the run, in order, with all its parameters: {"model", "params"}
    humans: list[dict] = field(default_factory=list)
    # the model of each participant, in the order of participant_ids
    participant_models: list[str] = field(default_factory=list)
    engine: str = "local"
    store_seconds: float = 0.0  # ray: the main process's time storing the shards [s]
    population: dict | None = None  # the population drawn from: {"name", "hash"} (None: --human)

    @property
    def trials_per_s(self) -> float:
        return self.trials / self.seconds if self.seconds > 0 else float("inf")

    def as_dict(self) -> dict:
        return {"study_id": self.study_id, "participants": len(self.participant_ids), "trials": self.trials,
                "outcomes": self.outcomes, "seconds": round(self.seconds, 3), "jobs": self.jobs,
                "trials_per_s": round(self.trials_per_s, 3), "cpu_seconds": round(self.cpu_seconds, 3),
                "engine": self.engine, "store_seconds": round(self.store_seconds, 3)}


ENGINES = ("local", "ray")
RAY_MISSING = "--engine ray needs Ray, an optional extra that is not installed: pip install -e .[ray]"


def ray_engine():
    """The Ray engine's module (server/bots/virtual_ray.py), or a VirtualStudyError saying how to install Ray."""
    try:
        from server.bots import virtual_ray
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] == "ray":
            raise VirtualStudyError(RAY_MISSING) from None
        raise
    return virtual_ray


def run_virtual_study(db_url: str, protocol: Protocol | None, *, participants: int,
                      human: HumanSpec | list[HumanSpec] | None = None, population: Population | None = None,
                      world: str = "sumo", seed: int = 0, jobs: int | None = None, study_id: int | None = None,
                      response: ResponseModel | None = None,
                      on_progress: Callable[[int, int], None] | None = None,
                      engine: str = "local", address: str | None = None) -> VirtualStudyResult:
    """Run the virtual study into the database at `db_url` (migrated first).

    `engine`: `local` (spawned worker processes writing to the database) or `ray` (Ray tasks
    returning shards that this process stores; server/bots/virtual_ray.py), on a local Ray with
    `jobs` CPUs, the cluster at `address`, or the Ray this process is already connected to.
    `on_progress(done, total)` is called in this process after every trial (total counts trials).
    `human`: one model, or a list: participant k of the run gets model k mod n (`assign`); or
    `population`: each participant draws its own model and parameters from it (`prepare`).
    """
    if engine not in ENGINES:
        raise VirtualStudyError(f"--engine must be one of {', '.join(ENGINES)}")
    if address is not None and engine != "ray":
        raise VirtualStudyError("--address is the address of a Ray cluster: it needs --engine ray")
    jobs = max(1, min(int(jobs or os.cpu_count() or 1), participants))
    if (population is None) == (human is None):
        raise VirtualStudyError("give either --human (with its parameters) or --population")
    humans = humans_list(human) if population is None else []
    proto_for_params = protocol or _study_protocol(db_url, study_id)
    params = [h.make(proto_for_params).params() for h in humans]  # refuses bad ones early
    # Ray is reached before the database is touched: a Ray that cannot be had leaves no participant behind
    ray_run = ray_engine().RayRun(address, jobs) if engine == "ray" else None
    try:
        db = Database(db_url)
        try:
            db.upgrade()
            sid, ids = prepare(db, protocol, participants=participants, human=humans or None, world=world,
                               seed=seed, study_id=study_id, population=population)
            assigned = humans_of(db, ids)  # what each row records: the assigned model or its draw
            with db.session() as s:
                per_participant = len(flow.schedule(s.get(Participant, ids[0])))
        finally:
            db.dispose()
        total = per_participant * len(ids)
        # a human-partner trial's simulated partner: drawn from the run's population, else its human models
        # (an existing study run on with --human: those); the participant's own model when none is known
        partners = Partners(tuple(humans), population) if (humans or population is not None) else None
        start = time.perf_counter()
        store_seconds = 0.0
        if ray_run is None:
            summaries = _run_local(db_url, ids, jobs, world, assigned, response or ResponseModel(), total,
                                   on_progress, partners)
        else:
            summaries, store_seconds = ray_run.run(db_url, ids, world, assigned, response or ResponseModel(), total,
                                                   on_progress, partners)
            jobs = max(1, min(ray_run.cpus, len(ids)))
        seconds = time.perf_counter() - start
    finally:
        if ray_run is not None:
            ray_run.close()
    outcomes: Counter = Counter()
    for summary in summaries:
        outcomes.update(summary["outcomes"])
    return VirtualStudyResult(study_id=sid, participant_ids=ids, trials=sum(outcomes.values()),
                              outcomes=dict(outcomes), seconds=seconds, jobs=jobs,
                              cpu_seconds=sum(x["cpu_s"] for x in summaries), human_params=params[0] if params else {},
                              humans=[{"model": h.model, "params": p} for h, p in zip(humans, params, strict=True)],
                              population=None if population is None else {"name": population.name,
                                                                          "hash": population.hash},
                              participant_models=[h.model for h in assigned],
                              engine=engine, store_seconds=store_seconds)


def _run_local(db_url: str, ids: list[int], jobs: int, world: str, humans: list[HumanSpec],
               response: ResponseModel, total: int, on_progress: Callable[[int, int], None] | None,
               partners: Partners | None = None) -> list[dict]:
    """The participants in `jobs` spawned worker processes, each writing to the database itself;
    participant `ids[k]` driven by `humans[k]`; human-partner trials' partners from `partners`."""
    ctx = mp.get_context("spawn")
    progress = ctx.Queue()
    done = 0
    with ctx.Pool(jobs, initializer=_init_worker, initargs=(db_url, world, response, progress, partners)) as pool:
        pending = pool.map_async(_run_participant, list(zip(ids, humans, strict=True)), chunksize=1)
        while True:
            try:
                progress.get(timeout=0.2)
                done += 1
                if on_progress is not None:
                    on_progress(done, total)
            except queue_module.Empty:
                if pending.ready():
                    break
        summaries = pending.get()
    while done < total:  # messages still in flight when the last result came back
        try:
            progress.get(timeout=1.0)
        except queue_module.Empty:
            break
        done += 1
        if on_progress is not None:
            on_progress(done, total)
    return summaries


def _study_protocol(db_url: str, study_id: int | None) -> Protocol:
    if study_id is None:
        raise VirtualStudyError("a new study needs a protocol")
    db = Database(db_url)
    try:
        db.upgrade()
        with db.session() as s:
            study = queries.study_by_id(s, study_id)
            if study is None:
                raise VirtualStudyError(f"no study with id {study_id}")
            return queries.get_protocol(study)
    finally:
        db.dispose()
