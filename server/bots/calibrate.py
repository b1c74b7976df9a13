"""Fitting a population of simulated participants to target figures (`merge-study calibrate`).

Method (simulation-based, stated so that a fit can be judged):
- **Targets** come from a file (`load_targets`, TOML): figures per selfishness factor (and, where
  given, road length), each with its standard error or the trial count it was measured on. The
  paper's Table I (human and robot failure per alpha) ships as `study_protocol/targets/paper.toml`;
  `targets_from_study` takes them from a stored study instead. A target with `fit = false` is held
  out: the fit does not see it, and it is reported beside the fitted figures.
- **Free parameters** are places in a template population file (server/bots/population.py), each with
  a range: `collaborative.delay_s.median=0.1:1.0` (a distribution's field), `gap.noise=0:0.1` (a fixed
  value), `selfish.weight=0.1:5` (a component's weight), `collaborative.reflex.weights.1=0:3` (an
  entry of a list). Everything else stays as the template has it.
- **Simulation** (`Simulator`): for every study seed of `seeds` and every participant number below
  `participants`, the participant draws its driver from the candidate population (its own stream:
  `Population.draw`), and drives the analysed trials of its schedule (the protocol's, keyed by seed and
  number only) against the protocol's robot, on the kinematic world by default. The participants'
  schedules, trial seeds and random streams do not depend on the candidate, so two candidates are
  compared on the same trials and the same random draws (common random numbers): the objective is a
  deterministic function of the parameters, and a target made by the simulator itself is reached
  exactly by the parameters that made it.
- **Distance**: the sum over fitted targets of z^2, z = (simulated - target) / SE, where SE is the
  target's own `se`, else the binomial standard error of a rate at its `trials`
  (sqrt(max(p (1 - p), 0.01) / n): a rate of 0 % still has an error of about 10/sqrt(n) points).
- **Search**: `cma` (CMA-ES, the `cmaes` package, on the free parameters scaled to [0, 1], starting
  from the template's values, seeded) or `grid` (every combination of `points` evenly spaced values of
  each range). The template's own values are evaluated first, so a fit is never worse than its start.
  A candidate the population file refuses (e.g. a `low` above its `high`) scores infinity.

The robot is never tuned: only the simulated humans' parameters are free.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import multiprocessing as mp
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from server.bots.population import Population, PopulationError, parse_population
from study_protocol.schema import Protocol

MEASURES = ("human_failure", "robot_failure", "collision", "human_merge_s", "robot_merge_s")
RATES = ("human_failure", "robot_failure", "collision")
MIN_VARIANCE = 0.01  # the floor of p (1 - p) in a rate's binomial error (see the module docstring)


class CalibrationError(ValueError):
    """A calibration that cannot be run as asked (the message says why)."""


# --- targets ---------------------------------------------------------------------------------------

class Target(BaseModel):
    """One figure to fit: a rate (share of trials, 0-1) or a mean merge time [s] of one condition."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    measure: Literal["human_failure", "robot_failure", "collision", "human_merge_s", "robot_merge_s"]
    alpha: float | None = Field(default=None, ge=0, le=1)  # None: every fixed alpha
    road_length_m: float | None = Field(default=None, gt=0)  # None: both road lengths
    value: float = Field(allow_inf_nan=False)
    se: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    trials: int | None = Field(default=None, ge=1)  # what a rate was measured on (its SE when `se` is not given)
    fit: bool = True  # false: held out, reported but not fitted

    @model_validator(mode="after")
    def _check(self):
        if self.measure in RATES and not 0.0 <= self.value <= 1.0:
            raise ValueError(f"a rate is a share of trials in [0, 1], not {self.value:g}")
        if self.measure not in RATES and self.se is None:
            raise ValueError("a merge-time target needs its standard error (se)")
        return self

    @property
    def key(self) -> str:
        where = "all alphas" if self.alpha is None else f"alpha {self.alpha:g}"
        if self.road_length_m is not None:
            where += f", {self.road_length_m:g} m"
        return f"{self.measure} ({where})"

    def error(self, default_trials: int | None) -> float:
        """The standard error the distance divides by."""
        if self.se is not None:
            return self.se
        n = self.trials or default_trials
        if n is None:
            raise CalibrationError(f"{self.key}: give its se or trials (or the file's trials_per_alpha)")
        return math.sqrt(max(self.value * (1 - self.value), MIN_VARIANCE) / n)


class TargetSet(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(min_length=1, max_length=100)
    source: str = ""
    description: str = ""
    trials_per_alpha: int | None = Field(default=None, ge=1)  # a rate's trial count when a target has none
    target: list[Target] = Field(min_length=1)

    @model_validator(mode="after")
    def _check(self):
        keys = [t.key for t in self.target]
        twice = sorted({k for k in keys if keys.count(k) > 1})
        if twice:
            raise ValueError(f"a figure is given twice: {', '.join(twice)}")
        if not any(t.fit for t in self.target):
            raise ValueError("every target is held out (fit = false): nothing to fit")
        for t in self.target:
            t.error(self.trials_per_alpha)  # every target has an error to divide by
        return self

    @property
    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()

    @property
    def fitted(self) -> list[Target]:
        return [t for t in self.target if t.fit]


def parse_targets(data: dict, source: str = "targets") -> TargetSet:
    try:
        return TargetSet.model_validate(data)
    except ValidationError as exc:
        def where(loc):
            parts = [str(p) for p in loc]
            if len(parts) >= 2 and parts[0] == "target" and parts[1].isdigit():
                parts = [f"target {int(parts[1]) + 1}"] + parts[2:]
            return ": ".join(parts) or "the file"
        errors = "; ".join(f"{where(e['loc'])}: {e['msg'].removeprefix('Value error, ')}" for e in exc.errors())
        raise CalibrationError(f"{source}: {errors}") from None
    except CalibrationError as exc:
        raise CalibrationError(f"{source}: {exc}") from None


def load_targets(path: str | Path) -> TargetSet:
    """Read and check a targets file (TOML; `study_protocol/targets/paper.toml` shows the format)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from None
    return parse_targets(data, str(path))


def targets_from_trials(rows: list[dict], *, name: str, source: str, measures: Iterable[str] = RATES,
                        by_road: bool = False) -> TargetSet:
    """Targets measured on trials (rows as `Simulator.run` gives them, or a stored study's): each
    rate per alpha (and road length), with its trial count; merge times with their standard error."""
    out = []
    alphas = sorted({r["alpha"] for r in rows})
    roads = sorted({r["road"] for r in rows}) if by_road else [None]
    for measure in measures:
        for alpha in alphas:
            for road in roads:
                value, n, se = figure(rows, measure, alpha, road)
                if value is None or (measure not in RATES and not se):
                    continue
                out.append(Target(measure=measure, alpha=alpha, road_length_m=road, value=value,
                                  trials=n if measure in RATES else None, se=None if measure in RATES else se))
    return TargetSet(name=name, source=source, target=out)


# --- free parameters ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Free:
    """One free parameter: a place in the population (`model.param[.field[.index]]` or `model.weight`)
    and its range."""

    path: str
    low: float
    high: float

    @property
    def parts(self) -> list[str]:
        return self.path.split(".")


def parse_free(text: str) -> Free:
    """`PATH=LOW:HIGH`, e.g. `collaborative.delay_s.median=0.1:1.0`."""
    path, sep, bounds = text.partition("=")
    lo, sep2, hi = bounds.partition(":")
    try:
        if not (sep and sep2 and path.strip()):
            raise ValueError
        low, high = float(lo), float(hi)
    except ValueError:
        raise CalibrationError(
            f"--free {text!r}: expected PATH=LOW:HIGH, e.g. collaborative.delay_s.median=0.1:1.0") from None
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise CalibrationError(f"--free {text!r}: the range needs finite LOW < HIGH")
    return Free(path.strip(), low, high)


def _component(data: dict, name: str) -> dict:
    found = [c for c in data["model"] if c["name"] == name]
    if len(found) != 1:
        names = ", ".join(c["name"] for c in data["model"])
        raise CalibrationError(f"no single model {name!r} in the template (it has {names})")
    return found[0]


def place(data: dict, free: Free, value: float) -> None:
    """Set `free`'s place in a population's data (as `Population.model_dump` gives it) to `value`."""
    parts = free.parts
    comp = _component(data, parts[0])
    if parts[1:] == ["weight"]:
        comp["weight"] = value
        return
    if len(parts) < 2:
        raise CalibrationError(f"{free.path}: name a parameter or the weight after the model")
    params = comp.setdefault("params", {})
    name, rest = parts[1], parts[2:]
    if not rest:
        if isinstance(params.get(name), dict):
            raise CalibrationError(f"{free.path}: {name} is a distribution in the template; name its field, e.g. "
                                   f"{free.path}.{next(k for k in params[name] if k != 'dist')}")
        params[name] = value
        return
    if not isinstance(params.get(name), dict):
        raise CalibrationError(f"{free.path}: {name} is not a distribution in the template")
    node = params[name]
    for i, part in enumerate(rest):
        last = i == len(rest) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise CalibrationError(f"{free.path}: {part!r} is not an index of a list of {len(node)}")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
        elif isinstance(node, dict):
            if part == "dist" or (part not in node and not last):
                raise CalibrationError(f"{free.path}: the template's {name} has no field {part!r}")
            if last:
                if isinstance(node.get(part), list):
                    raise CalibrationError(f"{free.path}: {part} is a list; name one of its entries ({free.path}.0)")
                node[part] = value
            else:
                node = node[part]
        else:
            raise CalibrationError(f"{free.path}: {part!r} is below a single value")


def start_values(template: Population, frees: list[Free]) -> list[float]:
    """The template's own value of each free parameter (clipped to its range; the range's middle when
    the template does not set it)."""
    data = template.model_dump(mode="json")
    out = []
    for free in frees:
        parts = free.parts
        node = _component(data, parts[0])
        node = node if parts[1:] == ["weight"] else node.get("params", {})
        for part in parts[1:]:
            if isinstance(node, list) and part.isdigit() and int(part) < len(node):
                node = node[int(part)]
            elif isinstance(node, dict) and part in node:
                node = node[part]
            else:
                node = None
                break
        value = node if isinstance(node, (int, float)) and not isinstance(node, bool) else None
        out.append(min(max(float(value), free.low), free.high) if value is not None else (free.low + free.high) / 2)
    return out


def candidate(template: Population, frees: list[Free], values: list[float]) -> Population:
    """The template with each free parameter set (a PopulationError when the file would be refused)."""
    data = template.model_dump(mode="json")
    for free, value in zip(frees, values, strict=True):
        place(data, free, float(value))
    data.pop("calibration", None)
    return parse_population(data, "candidate")


def check_frees(template: Population, frees: list[Free]) -> None:
    """Every free parameter names a place the template has, and its range's ends are values the file takes."""
    if not frees:
        raise CalibrationError("name at least one free parameter (--free PATH=LOW:HIGH)")
    paths = [f.path for f in frees]
    if len(set(paths)) != len(paths):
        raise CalibrationError("a free parameter is named twice")
    data = template.model_dump(mode="json")
    for free in frees:
        place(copy.deepcopy(data), free, free.low)
    for free in frees:
        for value in (free.low, free.high):
            try:
                candidate(template, [free], [value])
            except PopulationError as exc:
                raise CalibrationError(f"--free {free.path}: {value:g} is refused: {exc}") from None


# --- simulation -------------------------------------------------------------------------------------

def participant_key(seed: int, number: int) -> str:
    """A calibration participant's schedule key: its seed and number only, never its driver."""
    return f"calibrate:{int(seed)}:{int(number)}"


_STATE: dict = {}


def _init(protocol: Protocol, world: str) -> None:
    from server.sim.model import TaskModel
    from server.sim.worlds import make_world

    model = TaskModel.from_protocol(protocol)
    _STATE.update(protocol=protocol, model=model, world=make_world(world, model, protocol))


def simulate_participant(population: Population, seed: int, number: int) -> list[dict]:
    """The analysed trials of one calibration participant (in a process `_init` prepared)."""
    from server.bots.participant import HumanSpec, play_trial
    from server.planning import make_robot
    from study_protocol.schedule import schedule_for

    protocol, model, world = _STATE["protocol"], _STATE["model"], _STATE["world"]
    name, params = population.draw(seed, number)
    human = HumanSpec(name, params)
    rows = []
    for spec in schedule_for(protocol, seed, participant_key(seed, number)):
        if spec.practice:
            continue
        robot = make_robot(protocol, spec.alpha, adaptive=spec.condition.adaptive, model=model)
        result, ticks = play_trial(protocol, model, spec, world, human.make(protocol, model), robot)
        rows.append({"seed": seed, "participant": number, "model": name, "alpha": spec.alpha,
                     "road": spec.road_length_m, "adaptive": spec.condition.adaptive is not None,
                     "collision": bool(result.collision), "human_success": bool(result.human.success),
                     "robot_success": bool(result.robot.success), "human_merge_s": result.human.merge_time_s,
                     "robot_merge_s": result.robot.merge_time_s, "robot_reversals": lateral_reversals(ticks)})
    return rows


def lateral_reversals(ticks) -> int:
    """The robot's lateral reversals in a trial's ticks: turns the other way than its previous turn (the
    paper's oscillating alpha-0 robot)."""
    last, n = None, 0
    for t in ticks:
        if t.robot_action in ("left", "right"):
            if last is not None and t.robot_action != last:
                n += 1
            last = t.robot_action
    return n


def _job(args: tuple[Population, int, int]) -> list[dict]:
    return simulate_participant(*args)


class Simulator:
    """Worker processes (spawned, one world each) that play calibration participants; a context manager."""

    def __init__(self, protocol: Protocol, *, participants: int, seeds: list[int], world: str = "kinematic",
                 jobs: int = 1):
        if participants < 1:
            raise CalibrationError("--participants must be at least 1")
        if not seeds:
            raise CalibrationError("give at least one seed")
        if world not in ("kinematic", "sumo"):
            raise CalibrationError("--world must be kinematic or sumo")
        self.protocol, self.participants, self.seeds = protocol, int(participants), [int(s) for s in seeds]
        self.world, self.jobs = world, max(1, int(jobs))
        self._pool = None

    def __enter__(self) -> Simulator:
        if self.jobs > 1:
            self._pool = mp.get_context("spawn").Pool(self.jobs, initializer=_init,
                                                      initargs=(self.protocol, self.world))
        else:
            _init(self.protocol, self.world)
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
        elif "world" in _STATE:
            _STATE.pop("world").close()

    def run(self, population: Population, seeds: list[int] | None = None) -> list[dict]:
        """Every participant's analysed trials, in order of seed and number."""
        work = [(population, s, n) for s in (seeds or self.seeds) for n in range(self.participants)]
        chunks = self._pool.map(_job, work, chunksize=1) if self._pool is not None else [_job(w) for w in work]
        return [row for chunk in chunks for row in chunk]


def figure(rows: list[dict], measure: str, alpha: float | None, road: float | None = None
           ) -> tuple[float | None, int, float | None]:
    """A figure of the trials (fixed-alpha trials only): (value, trials it is measured on, its standard
    error); a rate's SE is the binomial one, a merge time's that of the mean; None where no trial counts."""
    ts = [r for r in rows if not r.get("adaptive") and (alpha is None or math.isclose(r["alpha"], alpha))
          and (road is None or math.isclose(r["road"], road))]
    if measure in RATES:
        if not ts:
            return None, 0, None
        hits = {"human_failure": lambda r: not r["human_success"], "robot_failure": lambda r: not r["robot_success"],
                "collision": lambda r: r["collision"]}[measure]
        p = sum(bool(hits(r)) for r in ts) / len(ts)
        return p, len(ts), math.sqrt(p * (1 - p) / len(ts))
    values = [r[measure] for r in ts if r[measure] is not None]
    if not values:
        return None, 0, None
    a = np.asarray(values, float)
    return float(a.mean()), len(a), (float(a.std(ddof=1) / math.sqrt(len(a))) if len(a) > 1 else None)


@dataclass
class Evaluation:
    values: list[float]
    distance: float
    figures: dict[str, float | None] = field(default_factory=dict)  # target key -> simulated value
    refused: str | None = None


def distance(targets: TargetSet, rows: list[dict]) -> tuple[float, dict[str, float | None]]:
    """The fit's distance (sum of z^2 over fitted targets) and the simulated figure of every target."""
    total, figs = 0.0, {}
    for t in targets.target:
        value, _, _ = figure(rows, t.measure, t.alpha, t.road_length_m)
        figs[t.key] = value
        if t.fit:
            total += math.inf if value is None else ((value - t.value) / t.error(targets.trials_per_alpha)) ** 2
    return total, figs


# --- search -----------------------------------------------------------------------------------------

def grid_points(frees: list[Free], points: int) -> list[list[float]]:
    if points < 2:
        raise CalibrationError("--points must be at least 2")
    axes = [np.linspace(f.low, f.high, points).tolist() for f in frees]
    return [list(p) for p in itertools.product(*axes)]


def search(objective: Callable[[list[float]], float], frees: list[Free], start: list[float], *,
           method: str = "cma", budget: int = 40, points: int = 5, seed: int = 0, step: float = 0.3,
           on_eval: Callable[[list[float], float], None] | None = None) -> tuple[list[float], float, int]:
    """Minimise `objective` over the free parameters' box; (best values, best objective, evaluations).
    The start is evaluated first. `cma`: CMA-ES on the box scaled to [0, 1] until `budget` evaluations,
    its first step `step` (a share of each free range: 0.3 explores the box, 0.05-0.1 refines around a
    start that is already fitted); `grid`: every point of the grid (`budget` and `step` do not apply)."""
    seen: dict[tuple, float] = {}

    def f(values: list[float]) -> float:
        key = tuple(round(float(v), 12) for v in values)
        if key not in seen:
            seen[key] = float(objective([float(v) for v in values]))
            if on_eval is not None:
                on_eval(list(key), seen[key])
        return seen[key]

    best_x, best_f = list(start), f(start)
    if method == "grid":
        for x in grid_points(frees, points):
            fx = f(x)
            if fx < best_f:
                best_x, best_f = x, fx
        return best_x, best_f, len(seen)
    if method != "cma":
        raise CalibrationError(f"unknown method {method!r}; expected cma or grid")
    if budget < 2:
        raise CalibrationError("--budget must be at least 2 evaluations")
    if not 0.0 < step <= 1.0:
        raise CalibrationError(f"--step {step} must be in (0, 1]: a share of each free parameter's range")
    from cmaes import CMA

    lo = np.array([fr.low for fr in frees])
    span = np.array([fr.high - fr.low for fr in frees])
    unit = np.clip((np.array(start) - lo) / span, 0.0, 1.0)
    dims = len(frees)
    optimizer = CMA(mean=unit, sigma=float(step), bounds=np.tile([0.0, 1.0], (dims, 1)), seed=int(seed),
                    population_size=max(4, 4 + int(3 * math.log(dims))) if dims > 1 else 4)
    evaluations = 1
    while evaluations < budget:
        told = []
        for _ in range(optimizer.population_size):
            u = optimizer.ask()
            x = (lo + u * span).tolist()
            fx = f(x)
            evaluations += 1
            if fx < best_f:
                best_x, best_f = x, fx
            told.append((u, fx if math.isfinite(fx) else 1e12))
        optimizer.tell(told)
        if optimizer.should_stop():
            break
    return best_x, best_f, len(seen)


# --- the whole fit ----------------------------------------------------------------------------------

@dataclass
class Calibration:
    population: Population  # the fitted one
    values: dict[str, float]
    distance: float
    start_distance: float
    evaluations: int
    figures: dict[str, float | None]  # target key -> the fitted population's figure (fitting seeds)
    history: list[dict] = field(default_factory=list)


def calibrate(protocol: Protocol, template: Population, frees: list[Free], targets: TargetSet, *,
              participants: int = 21, seeds: list[int] = (1, 2), world: str = "kinematic", method: str = "cma",
              budget: int = 40, points: int = 5, seed: int = 0, step: float = 0.3, jobs: int = 1,
              progress: Callable[[int, list[float], float], None] | None = None) -> Calibration:
    """Fit the free parameters of `template` to `targets` (see the module docstring)."""
    check_frees(template, frees)
    history: list[dict] = []
    with Simulator(protocol, participants=participants, seeds=list(seeds), world=world, jobs=jobs) as sim:
        cache: dict[tuple, Evaluation] = {}

        def evaluate(values: list[float]) -> Evaluation:
            key = tuple(values)
            if key not in cache:
                try:
                    pop = candidate(template, frees, values)
                except PopulationError as exc:
                    cache[key] = Evaluation(values, math.inf, refused=str(exc))
                else:
                    d, figs = distance(targets, sim.run(pop))
                    cache[key] = Evaluation(values, d, figs)
            return cache[key]

        def on_eval(values, d):
            ev = evaluate(values)
            history.append({"values": dict(zip((f.path for f in frees), values, strict=True)), "distance": d,
                            **({"refused": ev.refused} if ev.refused else {})})
            if progress is not None:
                progress(len(history), values, d)

        start = start_values(template, frees)
        best, best_d, n = search(lambda v: evaluate(v).distance, frees, start, method=method, budget=budget,
                                 points=points, seed=seed, step=step, on_eval=on_eval)
    fitted = candidate(template, frees, best)
    return Calibration(population=fitted, values=dict(zip((f.path for f in frees), best, strict=True)),
                       distance=best_d, start_distance=history[0]["distance"], evaluations=n,
                       figures=evaluate(best).figures, history=history)


def check(protocol: Protocol, population: Population, targets: TargetSet, *, participants: int, seeds: list[int],
          world: str = "kinematic", jobs: int = 1) -> tuple[float, dict[str, tuple], list[dict]]:
    """The population on seeds of its own (e.g. seeds the fit did not use): its distance to the targets,
    per target (simulated value, its SE, trials), and the trials."""
    with Simulator(protocol, participants=participants, seeds=seeds, world=world, jobs=jobs) as sim:
        rows = sim.run(population)
    d, _ = distance(targets, rows)
    per = {}
    for t in targets.target:
        value, n, se = figure(rows, t.measure, t.alpha, t.road_length_m)
        per[t.key] = (value, se, n)
    return d, per, rows


def population_toml(population: Population, calibration: dict) -> str:
    """A fitted population as a population file, with what the fit was recorded in its `calibration` table."""
    import tomli_w

    data = population.model_dump(mode="json", exclude_none=True)
    data.pop("calibration", None)
    for comp in data["model"]:
        for name, spec in list(comp.get("params", {}).items()):
            if isinstance(spec, dict):
                comp["params"][name] = {k: v for k, v in spec.items() if v is not None}
    data["calibration"] = calibration
    head = ("# Fitted by `merge-study calibrate` (server/bots/calibrate.py); the fit's method, targets, seeds\n"
            "# and figures are in [calibration] below.\n")
    return head + tomli_w.dumps(data, multiline_strings=True)


def rows_from_trials(trials) -> list[dict]:
    """Rows as `Simulator.run` gives them, from a study's analysed trials (analysis/load.py's frame:
    practice and excluded trials already left out)."""
    def opt(x):
        return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)

    adaptive = trials["adaptive_rule"].notna() if "adaptive_rule" in trials.columns else None
    return [{"participant": r.participant_id, "alpha": float(r.alpha), "road": float(r.road_length_m),
             "adaptive": bool(adaptive.loc[i]) if adaptive is not None else False,
             "collision": bool(r.collision), "human_success": bool(r.human_success),
             "robot_success": bool(r.robot_success), "human_merge_s": opt(r.human_merge_time_s),
             "robot_merge_s": opt(r.robot_merge_time_s)}
            for i, r in trials.iterrows() if r.alpha == r.alpha]  # an adaptive trial without an alpha: left out


def rows_from_db(url: str, study_id: int, protocol: Protocol, include_simulated: bool = False) -> list[dict]:
    """A stored study's analysed trials (the report's: its protocol's exclusion rules applied), as rows."""
    import tempfile
    import warnings

    from analysis.exclusions import apply_exclusions
    from analysis.load import load_export
    from server.db.export import export

    with tempfile.TemporaryDirectory(prefix="merge-study-calibrate-") as tmp:
        export(url, Path(tmp) / "export", study_id=study_id)
        data = load_export(Path(tmp) / "export", study_id=str(study_id))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study = apply_exclusions(data, protocol, include_simulated=True if include_simulated else None)
    return rows_from_trials(study.trials)
