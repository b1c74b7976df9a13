"""One trial of the double lane merge, stepped one simulation step at a time.

The caller supplies both actions each step (the runtime reads the participant's keys and asks the
planner; the headless runner asks driver models), so the same class runs a trial in the server's
worker, in the virtual study and on the command line. Tick k is the state at t = k * dt after the
actions of step k; tick 0 is the start state and has no actions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

from server.sim.attribution import Cause, collision_cause
from server.sim.criticality import Criticality, criticality
from server.sim.measures import agent_merge_time, success
from server.sim.model import Action, CarState, TaskModel
from server.sim.world import HUMAN, ROBOT, World, WorldState
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol

Outcome = Literal["completed", "collision", "timeout", "aborted"]
OUTCOMES: tuple[str, ...] = ("completed", "collision", "timeout", "aborted")


@dataclass(frozen=True)
class Observation:
    """What a driver (or the planner) sees at one tick, from one agent's point of view."""

    t: float  # [s]
    me: CarState
    other: CarState | None  # None once the other car has left the road
    my_goal: int
    other_goal: int
    road_length_m: float


@dataclass
class Tick:
    tick: int
    t: float  # [s]
    human: CarState | None
    robot: CarState | None
    human_lane: int | None
    robot_lane: int | None
    human_action: str | None
    robot_action: str | None
    human_reward: float
    robot_reward: float
    collision: bool
    world_collision: bool
    keys: str = ""  # keys the participant held (runtime only), e.g. "up+left"
    planner: dict | None = None  # value, exact, elapsed_ms, nodes of the robot's planner call
    # a pair's drive (issue 29): the keys the second participant held for the "robot" car (runtime only);
    # None while the robot planner drove it
    partner_keys: str | None = None

    def as_dict(self) -> dict:
        d = asdict(self)
        for agent in (HUMAN, ROBOT):
            car = getattr(self, agent)
            d[agent] = None if car is None else [car.y, car.x, car.v]
        return d


@dataclass
class AgentResult:
    success: bool
    merge_time_s: float | None
    reward: float
    exit_time_s: float | None  # when it reached the end of the road


@dataclass
class TrialResult:
    outcome: Outcome
    collision: bool
    duration_s: float
    human: AgentResult
    robot: AgentResult
    ticks: int
    collision_cause: Cause | None = None  # robot, human or both (server/sim/attribution.py)
    criticality: Criticality | None = None  # surrogate safety measures (server/sim/criticality.py)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Agent:
    goal: int
    times: list[float] = field(default_factory=list)
    lanes: list[int | None] = field(default_factory=list)
    reward: float = 0.0
    exit_time: float | None = None
    exit_lane: int | None = None

    @property
    def on_road(self) -> bool:
        return self.exit_time is None


class Trial:
    def __init__(self, protocol: Protocol, spec: TrialSpec, world: World, model: TaskModel | None = None):
        self.protocol = protocol
        self.spec = spec
        self.world = world
        self.model = model or TaskModel.from_protocol(protocol)
        self.ticks: list[Tick] = []
        self._agents = {HUMAN: _Agent(goal=spec.human_goal), ROBOT: _Agent(goal=spec.robot_goal)}
        self._state: WorldState | None = None
        self._outcome: Outcome | None = None

    # --- state --------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._state is not None

    @property
    def done(self) -> bool:
        return self._outcome is not None

    @property
    def t(self) -> float:
        return self.ticks[-1].t if self.ticks else 0.0

    @property
    def state(self) -> WorldState:
        if self._state is None:
            raise RuntimeError("the trial has not started")
        return self._state

    def start_states(self) -> tuple[CarState, CarState]:
        m, s = self.model, self.spec
        return (CarState(0.0, m.lane_centre(s.human_lane), s.human_speed_mps),
                CarState(0.0, m.lane_centre(s.robot_lane), s.robot_speed_mps))

    def observation(self, agent: str) -> Observation:
        st = self.state
        me, other = (st.human, st.robot) if agent == HUMAN else (st.robot, st.human)
        if me is None:
            raise RuntimeError(f"the {agent} car has left the road")
        other_agent = ROBOT if agent == HUMAN else HUMAN
        return Observation(t=self.t, me=me, other=other, my_goal=self._agents[agent].goal,
                           other_goal=self._agents[other_agent].goal,
                           road_length_m=self.spec.road_length_m)

    def on_road(self, agent: str) -> bool:
        return self._agents[agent].on_road and not self.done

    # --- stepping -----------------------------------------------------------------------------
    def start(self) -> Tick:
        human, robot = self.start_states()
        self._state = self.world.reset(self.spec.road_length_m, human, robot)
        return self._record(0, None, None, keys="", planner=None)

    def step(self, human_action: Action | None, robot_action: Action | None, *, keys: str = "",
             planner: dict | None = None) -> Tick:
        """Advance one simulation step. Actions of cars that have left the road are ignored;
        an action not allowed at the current state is replaced by `stay`."""
        if self.done:
            raise RuntimeError("the trial is over")
        st = self.state
        acts: dict[str, Action | None] = {}
        for agent, action, car in ((HUMAN, human_action, st.human), (ROBOT, robot_action, st.robot)):
            if car is None or not self._agents[agent].on_road:
                acts[agent] = None
            elif action is None or not self.model.is_allowed(car, action):
                acts[agent] = Action.STAY
            else:
                acts[agent] = action
        self._state = self.world.step(acts[HUMAN], acts[ROBOT])
        return self._record(len(self.ticks), acts[HUMAN], acts[ROBOT], keys=keys, planner=planner)

    def abort(self) -> None:
        """Mark the trial aborted (the participant did not come back in time)."""
        if not self.done:
            self._outcome = "aborted"

    def _record(self, k: int, ah: Action | None, ar: Action | None, *, keys: str,
                planner: dict | None) -> Tick:
        st = self.state
        t = round(k * self.model.dt, 9)
        rewards = {HUMAN: 0.0, ROBOT: 0.0}
        for agent, car, lane, other in ((HUMAN, st.human, st.human_lane, st.robot),
                                        (ROBOT, st.robot, st.robot_lane, st.human)):
            a = self._agents[agent]
            if car is None or not a.on_road:
                continue
            a.times.append(t)
            a.lanes.append(lane)
            if k > 0:  # rewards are earned by steps; the start state earns none
                rewards[agent] = self.model.reward(car, other, a.goal)
                a.reward += rewards[agent]
            if car.y >= self.spec.road_length_m:
                a.exit_time, a.exit_lane = t, lane
        tick = Tick(tick=k, t=t, human=st.human, robot=st.robot, human_lane=st.human_lane,
                    robot_lane=st.robot_lane, human_action=None if ah is None else ah.label,
                    robot_action=None if ar is None else ar.label, human_reward=rewards[HUMAN],
                    robot_reward=rewards[ROBOT], collision=st.collision,
                    world_collision=st.world_collision, keys=keys, planner=planner)
        self.ticks.append(tick)
        if st.collision:
            self._outcome = "collision"
        elif not self._agents[HUMAN].on_road and not self._agents[ROBOT].on_road:
            self._outcome = "completed"
        elif t >= self.protocol.trial.time_cap_s - 1e-9:
            self._outcome = "timeout"
        return tick

    def result(self) -> TrialResult:
        if self._outcome is None:
            raise RuntimeError("the trial is still running")

        def agent(name: str) -> AgentResult:
            a = self._agents[name]
            exited = a.exit_time is not None
            return AgentResult(
                success=success(exited, a.exit_lane, a.goal),
                merge_time_s=agent_merge_time(a.times, a.lanes, a.goal, exited, a.exit_lane),
                reward=round(a.reward, 9), exit_time_s=a.exit_time,
            )

        collided = self._outcome == "collision"
        return TrialResult(outcome=self._outcome, collision=collided,
                           duration_s=self.t, human=agent(HUMAN), robot=agent(ROBOT),
                           ticks=len(self.ticks),
                           collision_cause=collision_cause(self.model, self.ticks,
                                                           self.protocol.responsibility.response_time_s)
                           if collided else None,
                           criticality=criticality(self.model, self.ticks))
