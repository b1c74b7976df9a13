"""The paper's Algorithm 1: best-first search over joint states, as published.

Nodes are joint states (both cars, time); a node's priority is f = g + h with g the joint reward
R_J collected so far and the heuristic h = t_remaining * r_max (r_max: the largest reward of one
planner step, a car at the centre of its goal lane). Children whose f cannot reach the best
complete plan found are pruned; a joint state already expanded (the closed set) is not expanded
again. The search stops when no open node can beat or tie the best complete plan (then the result
is proven optimal), or when the time budget runs out: then it returns the best complete plan found
or, if none was found yet, the most promising open node (highest f, deepest first; its value is
then the reward of the steps it covers), with `proven = False`.

The node's successors come from the same single-car trees as the exact planner (built whole here),
which changes nothing in the order of the search. The closed set is keyed by the joint state, so
two first robot actions that lead to the very same state (a car at its top speed accelerating or
keeping its speed) count once: the tie set of this mode can be smaller than the exact one.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass

import numpy as np

from server.planning.tree import CarTree
from server.sim.model import N_ACTIONS, TaskModel


@dataclass
class PaperOutcome:
    value: float
    action_values: np.ndarray  # best complete-plan value found per first robot action
    human_first: np.ndarray
    nodes: int  # joint nodes expanded
    proven: bool


class _Lists:
    """One tree as Python lists per level: the search touches nodes one at a time."""

    def __init__(self, tree: CarTree):
        tree.build_all()
        g = tree.graph
        self.children, self.reward, self.state, self.y, self.sy, self.sx, self.box = [], [], [], [], [], [], []
        for k, lv in enumerate(tree.levels):
            n = lv.n
            self.children.append(lv.children[:n].tolist() if k < tree.horizon else [])
            self.state.append(lv.state[:n].tolist())
            self.reward.append(g.reward[k][lv.state[:n]].tolist())
            self.y.append(lv.sy[:n, -1].tolist())
            self.sy.append(lv.sy[:n].tolist())
            self.sx.append(lv.sx[:n].tolist())
            box = np.stack([lv.sy[:n].min(1), lv.sy[:n].max(1), lv.sx[:n].min(1), lv.sx[:n].max(1)], axis=1)
            self.box.append(box.tolist())


def search(model: TaskModel, th: CarTree, tr: CarTree, alpha: float, tie_tolerance: float,
           deadline: float | None, first_mask: np.ndarray | None = None) -> PaperOutcome:
    """`first_mask` (N_ACTIONS bools) restricts the first robot action (the safety layer's safe set)."""
    horizon = th.horizon
    length, width, crash = model.car_length, model.car_width, model.collision_reward
    r_max = model.gamma + (1.0 - model.gamma)  # lane reward at the centre of the goal lane
    wr, wh = alpha, 1.0 - alpha
    H, R = _Lists(th), _Lists(tr)
    action_values = np.full(N_ACTIONS, -np.inf)
    human_first = np.full(N_ACTIONS, -1, dtype=np.int64)
    incumbent = -np.inf
    closed: set[tuple] = set()
    # (-f, -t, order, t, human node, robot node, g, first robot action, first human action)
    open_ = [(-horizon * r_max, 0, 0, 0, 0, 0, 0.0, -1, -1)]
    order = 1
    expanded = 0
    proven = True
    while open_:
        if deadline is not None and expanded and time.perf_counter() > deadline:
            proven = False
            break
        neg_f, _, _, t, h, r, g, a0, h0 = heapq.heappop(open_)
        if -neg_f < incumbent - tie_tolerance:
            break  # nothing open can beat or tie the best complete plan
        key = (t, H.state[t][h], H.y[t][h], R.state[t][r], R.y[t][r])
        if key in closed:
            continue
        closed.add(key)
        expanded += 1
        t1 = t + 1
        h_rem = (horizon - t1) * r_max
        hsy, hsx, hbox, hrew = H.sy[t1], H.sx[t1], H.box[t1], H.reward[t1]
        rsy, rsx, rbox, rrew = R.sy[t1], R.sx[t1], R.box[t1], R.reward[t1]
        for ua, hc in enumerate(H.children[t][h]):
            if hc < 0:
                continue
            hb = hbox[hc]
            for ur, rc in enumerate(R.children[t][r]):
                if rc < 0 or (t == 0 and first_mask is not None and not first_mask[ur]):
                    continue
                rb = rbox[rc]
                collided = False
                if (hb[0] - rb[1] < length and rb[0] - hb[1] < length
                        and hb[2] - rb[3] < width and rb[2] - hb[3] < width):
                    ys, xs, yr, xr = hsy[hc], hsx[hc], rsy[rc], rsx[rc]
                    collided = any(abs(ys[s] - yr[s]) < length and abs(xs[s] - xr[s]) < width
                                   for s in range(len(ys)))
                g1 = g + (crash if collided else wr * rrew[rc] + wh * hrew[hc])
                f1 = g1 + h_rem
                if f1 < incumbent - tie_tolerance:
                    continue  # pruned: cannot reach the best complete plan
                first_r, first_h = (ur, ua) if t == 0 else (a0, h0)
                if t1 == horizon:
                    if g1 > action_values[first_r]:
                        action_values[first_r], human_first[first_r] = g1, first_h
                    incumbent = max(incumbent, g1)
                    continue
                heapq.heappush(open_, (-f1, -t1, order, t1, hc, rc, g1, first_r, first_h))
                order += 1
    value = incumbent
    if not proven and incumbent == -np.inf and open_:
        # No complete plan yet: the most promising open node stands for the plan.
        neg_f, _, _, t, h, r, g, a0, h0 = open_[0]
        value = g
        action_values[a0], human_first[a0] = g, h0
    return PaperOutcome(value=float(value), action_values=action_values, human_first=human_first,
                        nodes=expanded, proven=proven)
