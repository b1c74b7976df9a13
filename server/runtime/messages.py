"""Messages between the server process and a session worker (sent over a multiprocessing Pipe).

Plain picklable dataclasses: the pipe is internal to one machine and one release, so these are not
part of the public protocol (docs/protocol.md is).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from study_protocol.schedule import TrialSpec

# --- server -> worker ---------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTrial:
    trial_id: int
    protocol_json: str
    spec: TrialSpec
    planner_mode: str
    world: str = "sumo"
    # where in each tick this drive's ticks fall [s, 0 <= phase < dt] on the machine's monotonic clock:
    # the node spreads its drives over the tick so that their planner calls do not all start at once
    phase_s: float = 0.0
    # a pair's drive (issue 29): the second participant's keys (Keys with partner=True) drive the "robot"
    # car instead of the planner, until a TakeOver hands a car to the robot planner
    pair: bool = False


@dataclass(frozen=True)
class Keys:
    up: bool = False
    down: bool = False
    left: bool = False
    right: bool = False
    partner: bool = False  # a pair's drive: the keys of the participant who drives the "robot" car

    def as_dict(self) -> dict[str, bool]:
        return {"up": self.up, "down": self.down, "left": self.left, "right": self.right}


@dataclass(frozen=True)
class Pause:
    reason: str = "connection lost"


@dataclass(frozen=True)
class Resume:
    pass


@dataclass(frozen=True)
class Abort:
    reason: str = "grace period over"


@dataclass(frozen=True)
class Stop:
    pass


@dataclass(frozen=True)
class TakeOver:
    """A pair's drive: the participant of `car` ("human" or "robot") left; the robot planner drives that
    car from the next tick on."""

    car: str


# --- worker -> server ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Ready:
    pid: int


@dataclass(frozen=True)
class Frame:
    trial_id: int
    data: dict  # the `frame` message of docs/protocol.md, without "type"
    lateness_ms: float  # actual minus scheduled start of this tick
    # the robot's estimate of the participant's selfishness (mean, posterior, grid): for spectators only
    estimate: dict | None = None
    store_backlog: int = 0  # the worker's ticks not stored yet (its writer's backlog), for the node's load
    # a pair's drive (issue 29): the keys that drove each car at this tick, as stored (ticks.keys for
    # "human", ticks.partner_keys for "robot"; None: the robot planner drove that car), for spectators only
    keys: dict | None = None


@dataclass(frozen=True)
class Countdown:
    trial_id: int
    seconds: int


@dataclass(frozen=True)
class TrialEnded:
    trial_id: int
    outcome: str  # completed / collision / timeout / aborted
    result: dict | None = None
    stats: dict = field(default_factory=dict)  # tick lateness and planner timing of the trial


@dataclass(frozen=True)
class TookOver:
    """A pair's drive: the robot planner drove `car` from tick `tick` on (the answer to TakeOver)."""

    trial_id: int
    car: str
    tick: int


@dataclass(frozen=True)
class Failed:
    trial_id: int | None
    message: str
