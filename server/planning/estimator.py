"""The robot's online estimate of the participant's selfishness alpha_H (docs/task_model.md, "The
estimate of the human's selfishness").

The robot keeps a posterior over a grid of alpha_H values (the protocol's `estimator.grid`), updated
from the human's observed motion with a noisy-rational (Boltzmann) likelihood

    P(u_H | s, alpha_H) = exp(beta * Q(s, u_H; alpha_H)) / sum_u' exp(beta * Q(s, u'; alpha_H)),

where Q(s, u; alpha_H) is the value of the best joint plan whose first human action is u, planned
from the human's seat: the human weights its own reward by alpha_H and the robot's by 1 - alpha_H,
as the collaborative planner does from the robot's seat (server/planning/planner.py).

Cost: `grid_q_values` finds Q for every first action and every grid value in ONE branch and bound
over one pair of plan trees on one shared motion graph (server/planning/tree.py). A joint plan's
value is linear in alpha_H (collision steps pay the collision reward whatever alpha_H is), so each
joint node carries three sums (own reward, other's reward, collision reward) and its value and bound
on the whole grid are one matrix product; a node is pruned only when, on every grid value, its bound
is not above the value already found for its first action. The robot updates once per planner step
(`estimator.update_every_ticks`, the protocol's default is the planner step), so the estimator costs
one search per planner step, not one per grid value per tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from server.planning.exact import _collide_steps
from server.planning.tree import CarTree
from server.sim.model import N_ACTIONS, Action, CarState, TaskModel
from study_protocol.schema import Protocol

_EPS = 1e-12  # float slack between a bound and the same value summed in another order
MOTION_TOLERANCE = 1e-6  # [m], [m/s]: read-back rounding tolerated when matching observed motion to actions


def _chains(tree: CarTree, k: int, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(node, preference, step, sim step) y and x along each greedy continuation, and its rewards."""
    g, lv = tree.graph, tree.levels[k]
    state = lv.state[nodes]
    dy = g.chain_dy[k][state]
    n, p, r, s = dy.shape
    y = np.concatenate([np.broadcast_to(lv.sy[nodes, -1][:, None, None], (n, p, 1)), dy.reshape(n, p, r * s)],
                       axis=2)
    y = np.add.accumulate(y, axis=2)[:, :, 1:].reshape(n, p, r, s)
    return y, g.chain_sx[k][state], g.chain_reward[k][state]


def _complete(model: TaskModel, me: CarTree, other: CarTree, k: int, a: np.ndarray, b: np.ndarray,
              weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy completions below joint nodes (a: `me` nodes, b: `other` nodes): the best completion
    value per (node, grid value), and whether some completion is collision-free (the node is solved)."""
    my, mx, mr = _chains(me, k, a)
    oy, ox, orw = _chains(other, k, b)
    col = _collide_steps(model, my[:, :, None], mx[:, :, None], oy[:, None], ox[:, None])  # (n, pm, po, step)
    free = ~col
    own = (mr[:, :, None] * free).sum(axis=3)
    oth = (orw[:, None] * free).sum(axis=3)
    hit = col.sum(axis=3) * model.collision_reward
    sums = np.stack([own, oth, hit], axis=-1).reshape(len(a), -1, 3)  # (node, pair, 3)
    value = (sums @ weights).max(axis=1)  # (node, grid)
    return value, free.all(axis=3).reshape(len(a), -1).any(axis=1)


def grid_q_values(model: TaskModel, me: CarState, my_goal: int, other: CarState, other_goal: int, horizon: int,
                  alphas: np.ndarray) -> np.ndarray:
    """Q[g, u]: the value of the best joint plan whose first action of `me` is u, with `me` weighting
    its own reward by alphas[g] and the other car's by 1 - alphas[g] (-inf: u not allowed). Exact for
    every action and every grid value (tests/planning/test_estimator.py holds it to brute force)."""
    alphas = np.asarray(alphas, dtype=float)
    # value = alpha * own + (1 - alpha) * other + collision, for each grid value: (3, grid)
    weights = np.stack([alphas, 1.0 - alphas, np.ones_like(alphas)])
    t_other, t_me = CarTree.pair(model, other, other_goal, me, my_goal, horizon)
    q = np.full((N_ACTIONS, len(alphas)), -np.inf)
    m = np.zeros(1, dtype=np.int64)
    o = np.zeros(1, dtype=np.int64)
    g = np.zeros((1, 3))
    a0 = np.full(1, -1, dtype=np.int64)

    def record(values: np.ndarray, first: np.ndarray) -> None:
        for a in np.unique(first):
            q[a] = np.maximum(q[a], values[first == a].max(axis=0))

    for k in range(horizon):
        lm, lo = t_me.levels[k + 1], t_other.levels[k + 1]
        pair_m = t_me.children(k, m)[:, :, None]
        pair_o = t_other.children(k, o)[:, None, :]
        valid = (pair_m >= 0) & (pair_o >= 0)
        parent, _, _ = np.nonzero(valid)
        cm = np.broadcast_to(pair_m, valid.shape)[valid]
        co = np.broadcast_to(pair_o, valid.shape)[valid]
        col = _collide_steps(model, lm.sy[cm], lm.sx[cm], lo.sy[co], lo.sx[co])
        step = np.stack([np.where(col, 0.0, t_me.reward(k + 1, cm)), np.where(col, 0.0, t_other.reward(k + 1, co)),
                         np.where(col, model.collision_reward, 0.0)], axis=1)
        g = g[parent] + step
        a0 = lm.action[cm] if k == 0 else a0[parent]
        m, o = cm, co
        if k + 1 == horizon:
            record(g @ weights, a0)
            break
        togo = np.stack([t_me.best_to_go(k + 1, m), t_other.best_to_go(k + 1, o), np.zeros(len(m))], axis=1)
        bound = (g + togo) @ weights  # (node, grid)
        keep = (bound > q[a0] + _EPS).any(axis=1)
        m, o, g, a0, bound = m[keep], o[keep], g[keep], a0[keep], bound[keep]
        if len(m) == 0:
            break
        below, solved = _complete(model, t_me, t_other, k + 1, m, o, weights)
        record(g @ weights + below, a0)
        keep = ~solved & (bound > q[a0] + _EPS).any(axis=1)
        m, o, g, a0 = m[keep], o[keep], g[keep], a0[keep]
        if len(m) == 0:
            break
    return q.T


def log_likelihood(q: np.ndarray, observed: np.ndarray, beta: float) -> np.ndarray:
    """log P(observed motion | s, alpha_H) per grid value: the Boltzmann probability of the first
    actions consistent with the motion, summed (q: (grid, action), -inf where not allowed;
    observed: N_ACTIONS bools)."""
    z = beta * np.where(np.isfinite(q), q, -np.inf)
    norm = logsumexp(z, axis=1)
    seen = np.where(np.asarray(observed, dtype=bool)[None, :] & np.isfinite(q), z, -np.inf)
    return logsumexp(seen, axis=1) - norm


def posterior_update(log_posterior: np.ndarray, q: np.ndarray, observed: np.ndarray, beta: float) -> np.ndarray:
    """Bayes' rule on the grid, in logs, normalised. An observation no grid value allows (the motion
    matches no allowed action) leaves the posterior as it was."""
    ll = log_likelihood(q, observed, beta)
    if not np.isfinite(ll).any():
        return log_posterior
    post = log_posterior + ll
    return post - logsumexp(post)


def observed_actions(model: TaskModel, before: CarState, after: CarState) -> np.ndarray:
    """Which actions, taken at `before` for one simulation step, give the motion to `after` (an action
    not allowed at `before` counts as `stay`, as the trial replaces it). The robot sees the motion,
    not the keys: where several actions move the car alike (accelerate at top speed and stay), each
    is a possible one and the likelihood sums them."""
    out = np.zeros(N_ACTIONS, dtype=bool)
    for a in Action:
        taken = a if model.is_allowed(before, a) else Action.STAY
        nxt = model.step(before, taken)
        out[a] = all(abs(p - q) <= MOTION_TOLERANCE for p, q in zip(nxt, after, strict=True))
    if not out.any():  # read-back rounding beyond the tolerance (the SUMO world): the nearest motion
        err = [max(abs(p - q) for p, q in zip(model.step(before, a if model.is_allowed(before, a) else Action.STAY),
                                               after, strict=True)) for a in Action]
        out[int(np.argmin(err))] = True
    return out


@dataclass
class EstimateRecord:
    """What a tick stores of the estimate (docs/protocol.md, the tick columns)."""

    mean: float  # E[alpha_H] under the posterior
    posterior: list[float]  # the posterior on the grid, in the grid's order
    updated: bool  # this tick's observation was used
    elapsed_ms: float  # the estimator's own cost at this tick [ms]


class SelfishnessEstimator:
    """The posterior over alpha_H during one drive; `observe` is called once per tick with the human's
    car before and after the step and the robot's car before it."""

    def __init__(self, protocol: Protocol, model: TaskModel | None = None):
        e = protocol.estimator
        self.model = model or TaskModel.from_protocol(protocol)
        self.grid = np.asarray(e.grid, dtype=float)
        self.beta = float(e.beta)
        self.every = int(e.update_every_ticks or protocol.sim_steps_per_planner_step)
        self.horizon = int(e.horizon_steps or protocol.planner.horizon_steps)
        prior = np.full(len(self.grid), 1.0 / len(self.grid)) if e.prior is None else np.asarray(e.prior, float)
        self.log_prior = np.log(prior / prior.sum())
        self.reset()

    def reset(self) -> None:
        self.log_posterior = self.log_prior.copy()
        self._ticks = 0
        self._derive()

    def _derive(self) -> None:
        """The posterior, its mean and their rounded record: once per update, not once per tick
        (the posterior changes once per planner step, the record is read every tick)."""
        self.posterior = np.exp(self.log_posterior)
        self.mean = float(self.posterior @ self.grid)
        self._rounded = (round(self.mean, 9), [round(float(p), 9) for p in self.posterior])

    def observe(self, human_before: CarState, human_after: CarState, robot_before: CarState, human_goal: int,
                robot_goal: int) -> bool:
        """Count one simulation step of the human's; every `update_every_ticks`-th step (the first
        step of each planner step by default) updates the posterior. Returns whether it updated."""
        self._ticks += 1
        if (self._ticks - 1) % self.every:
            return False
        q = grid_q_values(self.model, human_before, human_goal, robot_before, robot_goal, self.horizon, self.grid)
        self.log_posterior = posterior_update(self.log_posterior, q,
                                              observed_actions(self.model, human_before, human_after), self.beta)
        self._derive()
        return True

    def record(self, updated: bool, elapsed_ms: float) -> EstimateRecord:
        mean, posterior = self._rounded
        return EstimateRecord(mean=mean, posterior=list(posterior), updated=updated, elapsed_ms=elapsed_ms)


__all__ = ["EstimateRecord", "SelfishnessEstimator", "grid_q_values", "log_likelihood",
           "observed_actions", "posterior_update"]
