"""The robot's driver: the collaborative planner, replanning at every simulation step, with the
safety layer of server/planning/safety.py over its first action (the protocol's `planner.safety`),
and the online estimate of the human's selfishness (server/planning/estimator.py), which an adaptive
condition's rule turns into the robot's alpha."""

from __future__ import annotations

import json
import time

import numpy as np

from server.planning import safety
from server.planning.estimator import SelfishnessEstimator
from server.planning.planner import MODES, PlannerParams, PlanResult, _choose, _on_road, plan
from server.sim.control import Controller, Decision
from server.sim.model import Action, TaskModel
from server.sim.trial import Observation
from study_protocol.schema import Adaptive, Protocol


class PlannerRobot(Controller):
    """Plans from the current state each tick and drives the first action of an optimal joint plan.

    `paper` mode runs with the protocol's time budget, as the authors ran it; `exact` mode always
    finishes. Ties between optimal first actions are broken with a generator seeded by `reset`.

    Each decision's record says whether it can be replayed (`replayable`): every call is a pure
    function of the state and the tie-break generator except a budgeted paper-mode call that stopped
    at its deadline, whose result depends on wall time. For such a call the record also holds the
    generator's state after it (`tiebreak_state`), so `merge-study replay` drives the stored action
    there and goes on from the same generator state (server/runtime/replay.py).
    """

    name = "planner"

    def __init__(self, protocol: Protocol, alpha: float, mode: str | None = None, seed: int = 0,
                 budget_s: float | None = None, safety_mode: str | None = None, adaptive: Adaptive | None = None,
                 model: TaskModel | None = None):
        # `model`: the protocol's task model, built once where the trial starts; the planner and the
        # estimator share it (and with it the motion graphs of server/planning/tree.py)
        self.params = PlannerParams.from_protocol(protocol, model=model)
        self.estimator = SelfishnessEstimator(protocol, self.params.model)
        self.adaptive = adaptive  # None: the robot keeps `alpha`; else the rule sets it from the estimate
        self.safety = safety_mode or protocol.planner.safety
        self.response_time_s = protocol.responsibility.response_time_s
        self.lookahead_s = protocol.responsibility.lookahead_s
        if self.safety not in safety.SAFETY_MODES:
            raise ValueError(f"unknown safety mode {self.safety!r}; expected one of {', '.join(safety.SAFETY_MODES)}")
        self.mode = mode or self.params.mode
        # paper mode's budget per call [s]; the live worker lowers it so a whole tick fits in one step
        self.budget_s = self.params.budget_s if budget_s is None else budget_s
        if self.mode not in MODES:
            raise ValueError(f"unknown planner mode {self.mode!r}; expected one of {', '.join(MODES)}")
        self.start_alpha = float(alpha)
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self.estimator.reset()
        self.alpha = self.start_alpha
        self._last: Observation | None = None
        self._human_before = None  # the human car one step ago (the proper response reads its action)

    def _estimate(self, obs: Observation) -> dict:
        """Feed the human's last step to the estimate (while both cars are on the road), set an adaptive
        robot's alpha from it, and the tick's record of both."""
        start = time.perf_counter()
        updated = False
        last, self._last = self._last, obs
        self._human_before = None if last is None else last.other
        if last is not None and last.other is not None and obs.other is not None:
            m = self.params.model
            updated = self.estimator.observe(_on_road(m, last.other, "human"), _on_road(m, obs.other, "human"),
                                             _on_road(m, last.me, "robot"), obs.other_goal, obs.my_goal)
        if self.adaptive is not None:
            self.alpha = self.adaptive.robot_alpha(self.estimator.mean)
        rec = self.estimator.record(updated, (time.perf_counter() - start) * 1e3)
        return {"estimate_mean": rec.mean, "estimate": rec.posterior, "estimate_updated": rec.updated,
                "estimator_ms": rec.elapsed_ms, "robot_alpha": self.alpha}

    def act(self, obs: Observation) -> Decision:
        estimate = self._estimate(obs)
        # paper mode's budget is the tick's: the estimate spent part of it already (what is left, but
        # at least a few ms: the search must be able to return a plan)
        left = self.budget_s - estimate["estimator_ms"] / 1e3
        decision = self._act(obs, max(left, min(self.budget_s, _MIN_REPLAN_S)))
        return Decision(decision.action, info={**decision.info, **estimate})

    def _act(self, obs: Observation, budget_s: float) -> Decision:
        if obs.other is None and self.params.model.lane(obs.me.x) == obs.my_goal:
            # Alone in its goal lane the robot drives on to the end of the road. The model pays the same
            # for any speed there and does not see the road's end, so its optimum is to crawl (a slow
            # car even earns more steps in the goal lane) until the time cap: no driver does that.
            action = Action.ACCELERATE if obs.me.v < self.params.model.v_max else Action.STAY
            return Decision(action, info={"value": None, "exact": None, "elapsed_ms": 0.0, "nodes": 0,
                                          "human_action": None, "mode": "drive-on",
                                          "safety": self.safety, **_NO_LAYER, "replayable": True,
                                          "tiebreak_state": None})
        kwargs = dict(mode=self.mode, budget_s=budget_s if self.mode == "paper" else None)
        result = plan(self.params, obs.other, obs.me, obs.other_goal, obs.my_goal, self.alpha, rng=self._rng, **kwargs)
        chosen, shown, layer = result.robot_action, result, _NO_LAYER
        if self.safety != "none" and obs.other is not None:
            chosen, shown, layer = self._filter(obs, result, kwargs)
        # a call stopped by its deadline (paper mode) found what the wall clock allowed: not replayable
        cut = kwargs["budget_s"] is not None and (not result.exact or (shown is not result and not shown.exact))
        return Decision(chosen, info={
            "value": shown.value,
            "exact": shown.exact,
            "elapsed_ms": result.elapsed_ms + (shown.elapsed_ms if shown is not result else 0.0),
            "nodes": result.nodes + (shown.nodes if shown is not result else 0),
            "human_action": shown.human_action.label,
            "mode": self.mode,
            "safety": self.safety,
            **layer,
            "replayable": not cut,
            "tiebreak_state": self.tiebreak_state() if cut else None,
        })

    def tiebreak_state(self) -> str:
        """The tie-break generator's state, as JSON (`set_tiebreak_state` restores it)."""
        return json.dumps(self._rng.bit_generator.state, sort_keys=True)

    def set_tiebreak_state(self, state: str) -> None:
        self._rng.bit_generator.state = json.loads(state)

    def _filter(self, obs: Observation, result: PlanResult, kwargs: dict) -> tuple:
        """The safety layer's choice (server/planning/safety.py): the action, the plan it follows and
        the layer's record for the tick."""
        model = self.params.model
        chk = safety.check(self.safety, model, obs.other, obs.me, self.response_time_s)
        record = {"safety_rejected": "+".join(a.label for a in chk.rejected), "safety_override": False,
                  "safety_fallback": False, "safety_response": None}
        chosen, shown = self._safe_choice(obs, result, kwargs, chk, record)
        return self._respond(obs, result, kwargs, chk, record, chosen, shown)

    def _replan(self, obs: Observation, result: PlanResult, kwargs: dict, mask: np.ndarray) -> PlanResult:
        """The best plan whose first robot action is in `mask` (the exact value of the restricted problem)."""
        if self.mode == "paper":  # the anytime search shares one budget per tick between the calls
            kwargs = {**kwargs, "budget_s": max(kwargs["budget_s"] - result.elapsed_ms / 1e3, _MIN_REPLAN_S)}
        return plan(self.params, obs.other, obs.me, obs.other_goal, obs.my_goal, self.alpha, rng=self._rng,
                    first_mask=mask, **kwargs)

    def _safe_choice(self, obs: Observation, result: PlanResult, kwargs: dict, chk, record: dict) -> tuple:
        model = self.params.model
        optimal = result.optimal_robot_actions
        safe_optimal = tuple(a for a in optimal if chk.safe[a])
        if chk.safe[result.robot_action]:
            return result.robot_action, result
        if safe_optimal:  # another optimal first action is safe: the tie broken among the safe ones
            return _choose(safe_optimal, self.params.tie_breaking, self._rng), result
        record["safety_override"] = True
        if chk.safe.any():  # the best safe first action, by the exact value of the restricted problem
            best = self._replan(obs, result, kwargs, chk.safe)
            return best.robot_action, best
        record["safety_fallback"] = True  # nothing is safe: keep the cars apart longest
        steps = 2 * model.sim_steps_per_planner_step
        apart = safety.apart_steps(model, obs.other, obs.me, steps)
        # not braking in the way of a human behind (a rule of responsibility), while another action is left
        abiding = chk.allowed & ~safety.brakes_in_the_way(model, obs.other, obs.me, self.response_time_s)
        apart = np.where(abiding if abiding.any() else chk.allowed, apart, -1)
        longest = {Action(a) for a in np.nonzero(apart == apart.max())[0]}
        chosen = next(a for a in (result.robot_action, *optimal, *Action) if a in longest)
        return chosen, result

    def _respond(self, obs: Observation, result: PlanResult, kwargs: dict, chk, record: dict, chosen: Action,
                 shown: PlanResult) -> tuple:
        """The proper response (server/planning/safety.py, `proper_response`): a human closing on the
        robot that the chosen action does not escape, when a safe action does (or keeps apart longer),
        takes the best of those by plan value, though the joint plan's value drops."""
        resp = safety.proper_response(self.params.model, self._human_before, obs.other, obs.me, chosen, chk.safe,
                                      self.lookahead_s, obs.road_length_m)
        if resp is None:
            return chosen, shown, record
        options = resp.avoiding if resp.avoiding.any() else resp.best_apart
        if not options.any() or options[chosen]:
            return chosen, shown, record
        optimal = tuple(a for a in result.optimal_robot_actions if options[a])
        if optimal:
            chosen, shown = _choose(optimal, self.params.tie_breaking, self._rng), result
        else:
            shown = self._replan(obs, result, kwargs, options)
            chosen = shown.robot_action
        record["safety_override"] = True
        record["safety_response"] = safety.RESPONSE_LABELS[chosen]
        return chosen, shown, record


_MIN_REPLAN_S = 0.005  # [s] least budget of paper mode's re-plan over the safe first actions
_NO_LAYER = {"safety_rejected": None, "safety_override": None, "safety_fallback": None, "safety_response": None}
