"""The exact collaborative planner: branch and bound over pairs of single-car tree nodes.

The joint plan tree pairs a node of the human's tree with a node of the robot's tree at the same
depth. It is searched level by level, all live joint nodes at once with numpy:

- bound: a joint node's value so far `g` plus `alpha * best_R + (1 - alpha) * best_H`, each car's
  best collision-free reward-to-go from its own tree. Collisions only lower a plan's value
  (the collision reward is below every lane reward), so the bound is admissible.
- completion: every live node is completed by greedy best continuations of both cars (three
  tie-breaking preferences each: speed up, slow down, keep speed), and each completion's true
  value (collisions counted) is a plan value: a lower bound for the optimum and for the node's
  first robot action. A node whose completion is collision-free reaches its bound, so it is solved
  without expanding it.
- pruning: a node is dropped when its bound is below the best plan value found minus the tie
  tolerance (it can neither be optimal nor tie), or not above the value already found for its own
  first robot action (it cannot change that action's value).

Why it is exact: along the best plan of any first robot action `a` whose value is within the tie
tolerance of the optimum, every node's bound is at least that value, so the node is never pruned by
the first rule, and by the second only once a plan at least as good for `a` was found; so `a`'s
value is found exactly, either at a leaf or by a solved node. Values found for the other actions
are values of real plans, hence below the optimum minus the tolerance. So the optimum and the full
set of optimal first robot actions are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.planning.tree import LONGITUDINAL_PREFERENCES, CarTree
from server.sim.model import N_ACTIONS, TaskModel

_EPS = 1e-12  # float slack between a bound and the same value summed in another order


@dataclass
class ExactOutcome:
    value: float  # optimal value of R_J over the horizon
    # Best plan value found per first robot action: exact for the actions within the tie tolerance of
    # the optimum, a lower bound for the others (-inf: not allowed, or pruned before any plan).
    action_values: np.ndarray
    human_first: np.ndarray  # first human action of that plan, per first robot action
    nodes: int  # joint nodes generated (plus completions evaluated)


def _collide_steps(model: TaskModel, hy, hx, ry, rx) -> np.ndarray:
    """Planner-step collision of pairs of edges: overlap at any simulation state of the step."""
    return ((np.abs(hy - ry) < model.car_length) & (np.abs(hx - rx) < model.car_width)).any(axis=-1)


class _Completer:
    """True values of the greedy completions below joint nodes, from the motion graphs' greedy chains
    (every pair of the two cars' tie-breaking preferences)."""

    def __init__(self, model: TaskModel, th: CarTree, tr: CarTree, alpha: float):
        self.model, self.th, self.tr, self.alpha = model, th, tr, alpha
        self.pairs = len(LONGITUDINAL_PREFERENCES) ** 2

    @staticmethod
    def _chains(tree: CarTree, k: int, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(node, preference, step, sim step) y and x along each greedy continuation, and rewards."""
        g, lv = tree.graph, tree.levels[k]
        state = lv.state[nodes]
        dy = g.chain_dy[k][state]
        n, p, r, s = dy.shape
        # The model's y + increment, one simulation step at a time, from the node's y.
        y = np.concatenate([np.broadcast_to(lv.sy[nodes, -1][:, None, None], (n, p, 1)),
                            dy.reshape(n, p, r * s)], axis=2)
        y = np.add.accumulate(y, axis=2)[:, :, 1:].reshape(n, p, r, s)
        return y, g.chain_sx[k][state], g.chain_reward[k][state]

    def __call__(self, k: int, h: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(best completion value below each node, whether some completion is collision-free)."""
        m, a = self.model, self.alpha
        hy, hx, hr = self._chains(self.th, k, h)
        ry, rx, rr = self._chains(self.tr, k, r)
        # (node, human preference, robot preference, step)
        col = _collide_steps(m, hy[:, :, None], hx[:, :, None], ry[:, None], rx[:, None])
        value = np.where(col, m.collision_reward, a * rr[:, None] + (1 - a) * hr[:, :, None]).sum(axis=3)
        n = len(h)
        return value.reshape(n, -1).max(axis=1), (~col.any(axis=3)).reshape(n, -1).any(axis=1)


def search(model: TaskModel, th: CarTree, tr: CarTree, alpha: float, tie_tolerance: float,
           first_mask: np.ndarray | None = None) -> ExactOutcome:
    """`first_mask` (N_ACTIONS bools) restricts the first robot action (the safety layer's safe set):
    the optimum and the optimal first actions are then those of the restricted problem."""
    horizon = th.horizon
    wr, wh = alpha, 1.0 - alpha
    complete = _Completer(model, th, tr, alpha)
    action_values = np.full(N_ACTIONS, -np.inf)
    human_first = np.full(N_ACTIONS, -1, dtype=np.int64)
    best = -np.inf
    nodes = 0

    def record(values: np.ndarray, a0: np.ndarray, h0: np.ndarray) -> None:
        nonlocal best
        if len(values) == 0:
            return
        for a in np.unique(a0):
            sel = np.nonzero(a0 == a)[0]
            i = sel[np.argmax(values[sel])]
            if values[i] > action_values[a]:
                action_values[a], human_first[a] = values[i], h0[i]
        best = max(best, float(values.max()))

    # The root: its completions give the first lower bound (no first action yet to credit).
    h = np.zeros(1, dtype=np.int64)
    r = np.zeros(1, dtype=np.int64)
    g = np.zeros(1)
    a0 = np.full(1, -1, dtype=np.int64)
    h0 = np.full(1, -1, dtype=np.int64)
    if first_mask is None:
        root_value, _ = complete(0, h, r)
        best = float(root_value[0])
        nodes += complete.pairs
    # else: the root's greedy completions may start with an excluded action; they bound nothing here

    for k in range(horizon):
        nh, nr = th.levels[k + 1], tr.levels[k + 1]
        # Expand every live node into all its allowed action pairs.
        pair_h = th.children(k, h)[:, :, None]  # (node, human action, 1)
        pair_r = tr.children(k, r)[:, None, :]  # (node, 1, robot action)
        valid = (pair_h >= 0) & (pair_r >= 0)
        if k == 0 and first_mask is not None:
            valid &= np.asarray(first_mask, dtype=bool)[None, None, :]
        parent, _, _ = np.nonzero(valid)
        ch = np.broadcast_to(pair_h, valid.shape)[valid]
        cr = np.broadcast_to(pair_r, valid.shape)[valid]
        nodes += len(ch)
        col = _collide_steps(model, nh.sy[ch], nh.sx[ch], nr.sy[cr], nr.sx[cr])
        g = g[parent] + np.where(col, model.collision_reward, wr * tr.reward(k + 1, cr) + wh * th.reward(k + 1, ch))
        if k == 0:
            a0, h0 = nr.action[cr], nh.action[ch]
        else:
            a0, h0 = a0[parent], h0[parent]
        h, r = ch, cr
        if k + 1 == horizon:
            record(g, a0, h0)
            break
        bound = g + wr * tr.best_to_go(k + 1, r) + wh * th.best_to_go(k + 1, h)
        keep = (bound >= best - tie_tolerance - _EPS) & (bound > action_values[a0] + _EPS)
        h, r, g, a0, h0, bound = h[keep], r[keep], g[keep], a0[keep], h0[keep], bound[keep]
        if len(h) == 0:
            break
        below, solved = complete(k + 1, h, r)
        nodes += len(h) * complete.pairs
        record(g + below, a0, h0)
        # Solved nodes reached their bound; the rest go on if they can still matter.
        keep = ~solved & (bound >= best - tie_tolerance - _EPS) & (bound > action_values[a0] + _EPS)
        h, r, g, a0, h0 = h[keep], r[keep], g[keep], a0[keep], h0[keep]
        if len(h) == 0:
            break
    return ExactOutcome(value=best, action_values=action_values, human_first=human_first, nodes=nodes)


def search_alone(tree: CarTree) -> tuple[np.ndarray, int]:
    """One car on the road: its own best total reward per first action (-inf: not allowed), exact
    from its motion graph, and the number of first actions examined."""
    kids = tree.children(0, np.zeros(1, dtype=np.int64))[0]
    values = np.full(N_ACTIONS, -np.inf)
    ok = kids >= 0
    values[ok] = tree.reward(1, kids[ok]) + tree.best_to_go(1, kids[ok])
    return values, int(ok.sum())
