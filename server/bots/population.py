"""A population of simulated participants: each draws its own driver model and parameters.

A virtual study with `--human` drives every participant of a model with one parameter set; people
differ. A population file (TOML) gives a mixture of driver models, each with a weight and, for each of
its parameters (server/bots/drivers.py), either a fixed value or a distribution. Virtual participant
`number` of a study with seed `seed` draws its model and parameters from its own random stream
(`SeedSequence([seed, POPULATION_STREAM, number])`): the same seed gives the same participants,
whatever the engine or the number of jobs, and participant k's draw does not depend on how many others
there are. Each participant's drawn parameters are stored with it (`participants.human_params`).

    name = "example"
    description = "what it is and where its numbers come from"

    [[model]]
    name = "collaborative"
    weight = 3
    [model.params]
    selfishness = { dist = "beta", a = 2.0, b = 2.0 }
    delay_s = { dist = "lognormal", median = 0.3, sigma = 0.35, low = 0.1, high = 1.0 }
    noise = { dist = "uniform", low = 0.0, high = 0.05 }
    reflex = true

    [[model]]
    name = "gap"
    weight = 1
    [model.params]
    min_gap_m = { dist = "normal", mean = 8.0, sd = 2.0, low = 3.0 }
    horizon = { dist = "choice", values = [4, 6] }       # whole numbers or booleans: a choice

Distributions (`low`/`high`, where allowed, truncate: a draw outside is drawn again, at most 1000
times, then refused):
- `uniform`: `low`, `high` (required);
- `normal`: `mean`, `sd` (> 0), optional `low`, `high`;
- `lognormal`: `median` (> 0), `sigma` (> 0, of the log), optional `low`, `high`;
- `beta`: `a`, `b` (> 0), on [0, 1], optionally scaled to [`low`, `high`];
- `choice`: `values` (a list), optional `weights` (same length, >= 0, not all 0).
A parameter not named takes the model's default; `reflex` defaults to on, as in every virtual study.
A fitted file (`merge-study calibrate`, server/bots/calibrate.py) also carries a `[calibration]` table:
the record of its fit, not drawn from and not part of the population's hash.
A value the driver model refuses (e.g. a noise above 1) is refused when the file is read, by checking
the bounds the distribution can reach, and again at the draw.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator, model_validator

POPULATION_STREAM = 4  # the participant's draw (server/bots/virtual.py: 1-3 are the trial's streams)
_MAX_REDRAWS = 1000


class PopulationError(ValueError):
    """A population file that cannot be used (the message says why and where)."""


class _Dist(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _bounds(self):
        for name in ("low", "high"):
            value = getattr(self, name)
            if value is not None and not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"low ({self.low:g}) must be below high ({self.high:g})")
        return self

    def _raw(self, rng: np.random.Generator) -> float:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def draw(self, rng: np.random.Generator) -> float:
        for _ in range(_MAX_REDRAWS):
            x = float(self._raw(rng))
            if (self.low is None or x >= self.low) and (self.high is None or x <= self.high):
                return x
        raise PopulationError(f"{_MAX_REDRAWS} draws of {self.describe()} all fell outside its bounds")

    def reach(self) -> tuple[float, float]:
        """The least and greatest value a draw can take."""
        return (-math.inf if self.low is None else self.low, math.inf if self.high is None else self.high)

    def describe(self) -> str:
        return json.dumps(self.model_dump(exclude_none=True))


class Uniform(_Dist):
    dist: Literal["uniform"]
    low: float
    high: float

    def _raw(self, rng):
        return rng.uniform(self.low, self.high)


class Normal(_Dist):
    dist: Literal["normal"]
    mean: float
    sd: float = Field(gt=0)

    def _raw(self, rng):
        return rng.normal(self.mean, self.sd)


class LogNormal(_Dist):
    dist: Literal["lognormal"]
    median: float = Field(gt=0)
    sigma: float = Field(gt=0)

    def _raw(self, rng):
        return rng.lognormal(math.log(self.median), self.sigma)

    def reach(self):
        lo, hi = super().reach()
        return max(lo, 0.0), hi


class Beta(_Dist):
    """On [0, 1], or scaled to [low, high] when both are given (not a truncation)."""

    dist: Literal["beta"]
    a: float = Field(gt=0)
    b: float = Field(gt=0)

    @model_validator(mode="after")
    def _scale(self):
        if (self.low is None) != (self.high is None):
            raise ValueError("a beta distribution is scaled to [low, high]: give both or neither")
        return self

    def draw(self, rng):
        x = float(rng.beta(self.a, self.b))
        return x if self.low is None else self.low + (self.high - self.low) * x

    def reach(self):
        return (0.0, 1.0) if self.low is None else (self.low, self.high)


class Choice(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    dist: Literal["choice"]
    values: list[bool | int | float | str] = Field(min_length=1)
    weights: list[float] | None = None

    @model_validator(mode="after")
    def _weights(self):
        if self.weights is not None:
            if len(self.weights) != len(self.values):
                raise ValueError(f"weights has {len(self.weights)} entries for {len(self.values)} values")
            if any(not math.isfinite(w) or w < 0 for w in self.weights) or sum(self.weights) <= 0:
                raise ValueError("weights must be non-negative numbers, not all 0")
        return self

    def draw(self, rng: np.random.Generator):
        p = None if self.weights is None else np.asarray(self.weights, float) / sum(self.weights)
        return self.values[int(rng.choice(len(self.values), p=p))]


Dist = Annotated[Uniform | Normal | LogNormal | Beta | Choice, Field(discriminator="dist")]
_DIST = TypeAdapter(Dist)


class Component(BaseModel):
    """One driver model of the mixture: its weight and its parameters (fixed or drawn)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    weight: float = Field(default=1.0, gt=0, allow_inf_nan=False)
    params: dict[str, Any] = Field(default_factory=dict)

    @field_validator("params", mode="before")
    @classmethod
    def _params(cls, raw):
        if not isinstance(raw, dict):
            raise ValueError("params must be a table of parameter = value or distribution")
        out = {}
        for name, value in raw.items():
            if isinstance(value, dict):
                try:
                    out[name] = _DIST.validate_python(value)
                except ValidationError as exc:
                    why = "; ".join(": ".join([str(x) for x in e["loc"][1:]] + [e["msg"].removeprefix("Value error, ")])
                                    for e in exc.errors())
                    raise ValueError(f"{name}: {why}") from None
            elif isinstance(value, (bool, int, float, str)):
                out[name] = value
            else:
                raise ValueError(f"{name}: a value (number, true/false, text) or a distribution table")
        return out


class Population(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(min_length=1, max_length=100)
    description: str = ""
    model: list[Component] = Field(min_length=1)
    # what `merge-study calibrate` recorded of the fit that made this file (server/bots/calibrate.py);
    # not part of what is drawn, nor of the hash
    calibration: dict[str, Any] | None = None

    @property
    def hash(self) -> str:
        """SHA-256 of the population's canonical JSON (without its calibration record): what a run records
        to say which one it drew from."""
        data = self.model_dump(mode="json", exclude={"calibration"})
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()

    def draw(self, seed: int, number: int) -> tuple[str, dict[str, Any]]:
        """Virtual participant `number`'s driver model and parameters (only those the file names,
        `reflex` always), from its own stream of the study seed `seed`."""
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), POPULATION_STREAM, int(number)]))
        weights = np.array([c.weight for c in self.model], float)
        component = self.model[int(rng.choice(len(self.model), p=weights / weights.sum()))]
        params: dict[str, Any] = {}
        for name in sorted(component.params):  # a fixed order: the draw does not depend on the file's
            spec = component.params[name]
            params[name] = spec.draw(rng) if isinstance(spec, (_Dist, Choice)) else spec
        params.setdefault("reflex", True)
        return component.name, params


def _check_against_models(pop: Population) -> None:
    """Every model exists, every parameter is one of its own, and what a distribution can reach is a
    value the model takes (checked at both ends of its reach; an open end is tried far out, at 1e9)."""
    from server.bots.drivers import DRIVERS, make_driver, parameters_of
    from server.sim.model import TaskModel
    from study_protocol import load_protocol

    model = TaskModel.from_protocol(load_protocol())
    for i, comp in enumerate(pop.model, start=1):
        where = f"model {i} ({comp.name})"
        if comp.name not in DRIVERS:
            raise PopulationError(f"{where}: unknown driver model; expected one of {', '.join(DRIVERS)}")
        names = parameters_of(comp.name)
        unknown = sorted(set(comp.params) - set(names))
        if unknown:
            raise PopulationError(f"{where}: no parameter {', '.join(unknown)}; it takes {', '.join(names)}")
        defaults = make_driver(comp.name, model).params()
        for name, spec in comp.params.items():
            if isinstance(spec, _Dist) and isinstance(defaults.get(name), int):  # bool is an int too
                raise PopulationError(f"{where}: {name} is a whole number or true/false: give a value or a "
                                      f"choice, not a {spec.dist} distribution")
            if isinstance(spec, Choice):
                candidates = list(spec.values)
            elif isinstance(spec, _Dist):
                lo, hi = spec.reach()  # an open side is tried far out: a model that refuses it needs a bound
                candidates = [lo if math.isfinite(lo) else -1e9, hi if math.isfinite(hi) else 1e9]
            else:
                candidates = [spec]
            for value in candidates:
                try:
                    make_driver(comp.name, model, **{name: value})
                except (ValueError, TypeError) as exc:
                    raise PopulationError(f"{where}: {name} = {value!r} can be drawn, and the model refuses it "
                                          f"({exc}); bound the distribution (low, high)") from None


def _where(loc) -> str:
    """A validation error's place in the file's words: `model 2: weight` for ('model', 1, 'weight')."""
    parts = [str(p) for p in loc]
    if len(parts) >= 2 and parts[0] == "model" and parts[1].isdigit():
        parts = [f"model {int(parts[1]) + 1}"] + parts[2:]
    return ": ".join(parts) or "the file"


def parse_population(data: dict, source: str = "population") -> Population:
    try:
        pop = Population.model_validate(data)
    except ValidationError as exc:
        errors = "; ".join(f"{_where(e['loc'])}: {e['msg'].removeprefix('Value error, ')}" for e in exc.errors())
        raise PopulationError(f"{source}: {errors}") from None
    try:
        _check_against_models(pop)
    except PopulationError as exc:
        raise PopulationError(f"{source}: {exc}") from None
    return pop


def load_population(path: str | Path) -> Population:
    """Read and check a population file (TOML); a PopulationError says what is wrong and where."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PopulationError(f"{path}: cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PopulationError(f"{path}: not valid TOML: {exc}") from None
    return parse_population(data, str(path))
