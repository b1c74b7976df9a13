"""One car's single-agent plan tree, built on demand over a small motion graph.

A car's motion depends only on its own actions, so the joint search pairs nodes of the two cars'
own trees. Two observations keep the trees cheap:

- Lateral position and speed evolve without reference to the longitudinal position, and only a
  few hundred distinct (x, v) pairs are reachable within the horizon. `MotionGraph` enumerates them
  level by level (exact float equality merges paths), with each edge's simulation-step lateral
  positions and longitudinal increments, each state's lane reward, its best reward-to-go (the car's
  best collision-free continuation: the joint search's admissible bound) and its greedy best
  continuations (the joint search's completions). The reward depends on x only, so none of this
  needs the tree's 5^N leaves.
- A `CarTree` node adds the longitudinal position to a graph state. Nodes are created only when a
  search asks for a node's children, so a search that examines a few hundred joint nodes builds a
  few thousand tree nodes instead of 5^N per car.

Positions are computed with the same floating-point operations as `TaskModel.step_arrays`, so a
tree node's state equals the model's state after the same actions exactly.

Motion graphs are kept, per process, in a small cache by (task model, car's root, horizon)
(`GraphCache`): a car that holds its speed in its lane, or a plan and the estimate made from the same
state, asks for the same graph again. The model is the trial's one `TaskModel` object (built once
where the trial starts and passed to its robot, estimator and driver), so the cache tells models
apart by identity, not by hashing their eleven fields at every lookup. A graph is read-only once
built, and a state's values depend only on the state, so a tree over a cached graph built with other
roots is the same tree.
"""

from __future__ import annotations

import os
import threading
import weakref
from collections import OrderedDict

import numpy as np

from server.sim.model import N_ACTIONS, Action, CarState, TaskModel

# Preferences among tied best continuations: greedy completions are tried with each, so that a
# joint node whose cars can separate by speed alone is solved without expanding it.
LONGITUDINAL_PREFERENCES = (
    (Action.ACCELERATE, Action.STAY, Action.DECELERATE, Action.RIGHT, Action.LEFT),
    (Action.DECELERATE, Action.STAY, Action.ACCELERATE, Action.RIGHT, Action.LEFT),
    (Action.STAY, Action.ACCELERATE, Action.DECELERATE, Action.RIGHT, Action.LEFT),
)
_TIE_EPS = 1e-12  # rewards-to-go equal within this are the same value (float rounding only)
# (preference, action) -> rank, higher preferred
_RANKS = np.zeros((len(LONGITUDINAL_PREFERENCES), N_ACTIONS), dtype=np.int64)
for _p, _order in enumerate(LONGITUDINAL_PREFERENCES):
    _RANKS[_p, list(_order)] = np.arange(N_ACTIONS, 0, -1)


_ACCELERATE, _DECELERATE, _RIGHT, _LEFT = (int(a) for a in (Action.ACCELERATE, Action.DECELERATE, Action.RIGHT,
                                                          Action.LEFT))


def _hold(model: TaskModel, x: np.ndarray, v: np.ndarray, action: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each action held for one planner step from (x, v): end x and v, and per simulation step the
    x after it and its y increment [m].

    The operations are those of `TaskModel.step_arrays`, arranged so that a simulation step costs a
    few array operations: a turning car keeps its speed (its speed change is + 0.0), the others keep
    x (+ 0.0), and clamping a value already in range returns it. The result is bit-identical to the
    model's (tests/planning check it).
    """
    steps, dt = model.sim_steps_per_planner_step, model.dt
    turning = (action == _RIGHT) | (action == _LEFT)
    vx = np.minimum(v, model.v_lat)
    vy = np.sqrt(np.maximum(v * v - vx * vx, 0.0))
    lateral = np.where(turning, np.where(action == _LEFT, 1.0, -1.0) * vx * dt, 0.0)
    dv = np.where(action == _ACCELERATE, model.accel * dt, np.where(action == _DECELERATE, -model.accel * dt, 0.0))
    sx, dy = np.empty((len(x), steps)), np.empty((len(x), steps))
    for j in range(steps):
        dy[:, j] = np.where(turning, vy, v) * dt
        x = np.minimum(np.maximum(x + lateral, model.x_min), model.x_max)
        v = np.minimum(np.maximum(v + dv, 0.0), model.v_max)
        sx[:, j] = x
    return x, v, sx, dy


class MotionGraph:
    """Reachable (x, v) states per planner step of one or more cars (roots), each with its goal lane.

    Per level k (0..N): `x[k]`, `v[k]`, `goal[k]` of each state, `reward[k]` (lane reward there, no
    collision), `best_to_go[k]` (max total reward of steps k+1..N). Level 0 holds the roots in the
    order given. Per level k < N, indexed (state, action): `child[k]` (state at level k+1, -1 where
    the action is not allowed), `sx[k]` and `dy[k]` (x after each simulation step and each
    simulation step's y increment, [m]), and `greedy[k]` (preference, state) -> a best action.
    Building both cars' graphs as one halves the number of array operations.
    """

    def __init__(self, model: TaskModel, roots: list[tuple[float, float, int]], horizon: int):
        self.horizon = horizon
        steps = model.sim_steps_per_planner_step
        self.x = [np.array([float(r[0]) for r in roots])]
        self.v = [np.array([float(r[1]) for r in roots])]
        self.goal = [np.array([int(r[2]) for r in roots], dtype=np.int64)]
        self.child, self.sx, self.dy = [], [], []
        for k in range(horizon):
            x, v, goal = self.x[k], self.v[k], self.goal[k]
            src, act = np.nonzero(model.allowed_mask_arrays(x))
            ex, ev, sx, dy = _hold(model, x[src], v[src], act)
            eg = goal[src]
            order = np.lexsort((ev, ex, eg))  # merge edges that end in the same state exactly
            new_state = np.ones(len(order), dtype=bool)
            new_state[1:] = (np.diff(ex[order]) != 0) | (np.diff(ev[order]) != 0) | (np.diff(eg[order]) != 0)
            inverse = np.empty(len(order), dtype=np.int64)
            inverse[order] = np.cumsum(new_state) - 1
            keep = order[new_state]
            child = np.full((len(x), N_ACTIONS), -1, dtype=np.int64)
            child[src, act] = inverse
            full_sx = np.zeros((len(x), N_ACTIONS, steps))
            full_dy = np.zeros((len(x), N_ACTIONS, steps))
            full_sx[src, act], full_dy[src, act] = sx, dy
            self.child.append(child)
            self.sx.append(full_sx)
            self.dy.append(full_dy)
            self.x.append(ex[keep])
            self.v.append(ev[keep])
            self.goal.append(eg[keep])
        self.reward = self._rewards(model)
        self._backup()

    def _rewards(self, model: TaskModel) -> list[np.ndarray]:
        """Lane reward of every state (the model's own function, once per goal lane)."""
        x, goal = np.concatenate(self.x), np.concatenate(self.goal)
        reward = np.zeros(len(x))
        for g in np.unique(goal):
            at = goal == g
            reward[at] = model.lane_reward_arrays(x[at], int(g))
        return np.split(reward, np.cumsum([len(a) for a in self.x])[:-1])

    def _backup(self) -> None:
        """Best rewards-to-go, greedy best actions and the greedy chains they make, from the leaves up.

        `chain_sx[k]`, `chain_dy[k]`: (state, preference, step k+1..N, simulation step) x and y
        increment along the greedy continuation; `chain_reward[k]`: (state, preference, step).
        """
        n, n_pref = self.horizon, len(LONGITUDINAL_PREFERENCES)
        steps = self.sx[0].shape[-1] if n else 0
        last = len(self.x[n])
        self.best_to_go = [np.empty(0)] * n + [np.zeros(last)]
        self.greedy = [np.empty(0)] * n
        self.chain_sx = [np.empty(0)] * n + [np.empty((last, n_pref, 0, steps))]
        self.chain_dy = [np.empty(0)] * n + [np.empty((last, n_pref, 0, steps))]
        self.chain_reward = [np.empty(0)] * n + [np.empty((last, n_pref, 0))]
        prefs = np.arange(n_pref)[None, :]
        for k in range(n - 1, -1, -1):
            child = self.child[k]
            ok = child >= 0
            q = np.full(child.shape, -np.inf)
            q[ok] = self.reward[k + 1][child[ok]] + self.best_to_go[k + 1][child[ok]]
            best = q.max(axis=1)
            self.best_to_go[k] = best
            tied = q >= best[:, None] - _TIE_EPS
            greedy = np.argmax(np.where(tied[None, :, :], _RANKS[:, None, :], 0), axis=2)  # (pref, state)
            self.greedy[k] = greedy
            rows = np.arange(len(best))[:, None]
            act = greedy.T  # (state, pref)
            nxt = child[rows, act]
            self.chain_sx[k] = np.concatenate([self.sx[k][rows, act][:, :, None, :],
                                               self.chain_sx[k + 1][nxt, prefs]], axis=2)
            self.chain_dy[k] = np.concatenate([self.dy[k][rows, act][:, :, None, :],
                                               self.chain_dy[k + 1][nxt, prefs]], axis=2)
            self.chain_reward[k] = np.concatenate([self.reward[k + 1][nxt][:, :, None],
                                                   self.chain_reward[k + 1][nxt, prefs]], axis=2)


Root = tuple[float, float, int]  # a car's (x, v, goal lane) at the start of a plan


class GraphCache:
    """The motion graphs built last, by (model, root, horizon): an LRU of at most `size` roots.

    The model is keyed by identity (the trial's one object; a weak reference beside each entry makes
    sure the id is still that model's): an equal model built elsewhere has graphs of its own, equal
    ones, so a cached graph is never another model's.

    `graphs` returns a (graph, root index) per root asked for; the roots not in the cache are built
    together as one graph (half the array operations of two), which is then kept under each of them.
    About 150-350 kB per graph; the default of 16 roots keeps at most a few MB per process
    (`MERGE_STUDY_GRAPH_CACHE`, 0 turns the cache off). Thread-safe: a lock guards the table, and a
    graph is never written after it is built.
    """

    def __init__(self, size: int):
        self.size = max(int(size), 0)
        self._table: OrderedDict[tuple, tuple[MotionGraph, int, weakref.ref]] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def graphs(self, model: TaskModel, roots: list[Root], horizon: int) -> list[tuple[MotionGraph, int]]:
        roots = [(float(x), float(v), int(g)) for x, v, g in roots]
        mid = id(model)
        keys = [(mid, r, horizon) for r in roots]
        found: list[tuple[MotionGraph, int] | None] = [None] * len(roots)
        with self._lock:
            for i, key in enumerate(keys):
                got = self._table.get(key)
                if got is not None and got[2]() is model:  # not a dead model's whose id was reused
                    self._table.move_to_end(key)
                    found[i] = got[:2]
        missing = [i for i, got in enumerate(found) if got is None]
        if missing:
            graph = MotionGraph(model, [roots[i] for i in missing], horizon)
            for j, i in enumerate(missing):
                found[i] = (graph, j)
        with self._lock:
            self.hits += len(roots) - len(missing)
            self.misses += len(missing)
            if self.size:
                ref = weakref.ref(model)
                for i in missing:
                    self._table[keys[i]] = (*found[i], ref)
                    self._table.move_to_end(keys[i])
                while len(self._table) > self.size:
                    self._table.popitem(last=False)
        return found

    def clear(self) -> None:
        with self._lock:
            self._table.clear()
            self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._table)


def _cache_size() -> int:
    raw = os.environ.get("MERGE_STUDY_GRAPH_CACHE", "16")
    try:
        return max(int(raw), 0)
    except ValueError:
        raise ValueError(f"MERGE_STUDY_GRAPH_CACHE={raw!r} is not a whole number of graphs") from None


GRAPHS = GraphCache(_cache_size())


class _Level:
    """Growable arrays of the tree nodes after k planner steps."""

    def __init__(self, steps: int, capacity: int = 256):
        self.n = 0
        self.state = np.empty(capacity, dtype=np.int64)  # motion-graph state
        self.parent = np.empty(capacity, dtype=np.int64)
        self.action = np.empty(capacity, dtype=np.int64)  # action of the step into the node
        self.sy = np.empty((capacity, steps))  # y after each simulation step of that step [m]
        self.sx = np.empty((capacity, steps))  # x after each simulation step [m]
        self.children = np.empty((capacity, N_ACTIONS), dtype=np.int64)  # -2 not built, -1 not allowed

    def append(self, state, parent, action, sy, sx) -> np.ndarray:
        m = len(state)
        if self.n + m > len(self.state):
            cap = max(2 * len(self.state), self.n + m)
            for name in ("state", "parent", "action", "sy", "sx", "children"):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
                new[: self.n] = old[: self.n]
                setattr(self, name, new)
        sl = slice(self.n, self.n + m)
        self.state[sl], self.parent[sl], self.action[sl] = state, parent, action
        self.sy[sl], self.sx[sl] = sy, sx
        self.children[sl] = -2
        self.n += m
        return np.arange(sl.start, sl.stop)


class CarTree:
    """Every allowed plan of one car over `horizon` planner steps; nodes are built on demand.

    Node ids are per level; the root is node 0 of level 0. `graph` and `root` give the motion graph
    and the car's root in it (default: the cache's graph of this car, `GRAPHS`; see also `pair`).
    """

    def __init__(self, model: TaskModel, car: CarState, goal_lane: int, horizon: int,
                 graph: MotionGraph | None = None, root: int = 0):
        self.horizon = horizon
        if graph is None:
            ((graph, root),) = GRAPHS.graphs(model, [(car.x, car.v, goal_lane)], horizon)
        self.graph = graph
        steps = model.sim_steps_per_planner_step
        self.levels = [_Level(steps, 1)] + [_Level(steps) for _ in range(horizon)]
        self.levels[0].append(np.full(1, root, dtype=np.int64), np.full(1, -1), np.full(1, -1),
                              np.full((1, steps), float(car.y)), np.full((1, steps), float(car.x)))

    @classmethod
    def pair(cls, model: TaskModel, human: CarState, human_goal: int, robot: CarState, robot_goal: int,
             horizon: int) -> tuple[CarTree, CarTree]:
        """Both cars' trees, over the cache's graphs (a car missing from it: both missing ones built
        as one shared motion graph)."""
        (gh, ih), (gr, ir) = GRAPHS.graphs(model, [(human.x, human.v, human_goal), (robot.x, robot.v, robot_goal)],
                                           horizon)
        return (cls(model, human, human_goal, horizon, gh, ih), cls(model, robot, robot_goal, horizon, gr, ir))

    def children(self, k: int, nodes: np.ndarray) -> np.ndarray:
        """(node, action) -> child node id at level k+1 (-1: not allowed), building missing children."""
        lv = self.levels[k]
        missing = np.unique(nodes[lv.children[nodes, 0] == -2])
        if len(missing):
            state = lv.state[missing]
            child_state = self.graph.child[k][state]
            parent_i, act = np.nonzero(child_state >= 0)
            parent = missing[parent_i]
            s = state[parent_i]
            dy = self.graph.dy[k][s, act]
            sy = np.empty_like(dy)
            y = lv.sy[parent, -1]
            for j in range(dy.shape[1]):  # the model's y + increment, one simulation step at a time
                y = y + dy[:, j]
                sy[:, j] = y
            ids = self.levels[k + 1].append(child_state[parent_i, act], parent, act, sy, self.graph.sx[k][s, act])
            table = np.full((len(missing), N_ACTIONS), -1, dtype=np.int64)
            table[parent_i, act] = ids
            lv.children[missing] = table
        return lv.children[nodes]

    def reward(self, k: int, nodes: np.ndarray) -> np.ndarray:
        return self.graph.reward[k][self.levels[k].state[nodes]]

    def best_to_go(self, k: int, nodes: np.ndarray) -> np.ndarray:
        return self.graph.best_to_go[k][self.levels[k].state[nodes]]

    def build_all(self) -> None:
        """Build every node (brute force and the paper's search use the whole tree)."""
        for k in range(self.horizon):
            self.children(k, np.arange(self.levels[k].n))

    def leaf_paths(self) -> np.ndarray:
        """(leaf, level) -> node id at levels 1..N of every leaf's path (builds the whole tree)."""
        self.build_all()
        n = self.horizon
        paths = np.empty((self.levels[n].n, n), dtype=np.int64)
        paths[:, n - 1] = np.arange(self.levels[n].n)
        for k in range(n - 1, 0, -1):
            paths[:, k - 1] = self.levels[k + 1].parent[paths[:, k]]
        return paths
