"""The motion-graph cache (server/planning/tree.py, `GraphCache`): a plan over cached graphs, built
with other cars' roots or alone, is the plan over fresh graphs, bit for bit; the cache keeps what it
says, evicts the least recently used and is shared by the estimate and the plan from one state."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import random_state

from server.planning import plan, tree
from server.planning.estimator import grid_q_values
from server.planning.tree import CarTree, GraphCache
from server.sim.model import CarState

GRID = np.linspace(0.0, 1.0, 6)


def _fields(result) -> dict:
    out = dataclasses.asdict(result)
    out.pop("elapsed_ms")
    return out


def _states(model, n: int, seed: int) -> list[tuple]:
    """Random states, with roots shared between them the way a drive shares them: the same human (or
    robot) car beside other cars, and a state whose two cars have the same (x, v, goal)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        human, robot, hg, rg, alpha = random_state(model, rng)
        out.append((human, robot, hg, rg, alpha))
        other, _, _, og, _ = random_state(model, rng)
        out.append((human, CarState(robot.y + 3.0, other.x, other.v), hg, og, alpha))  # same human root
        out.append((CarState(human.y - 2.0, other.x, other.v), robot, og, rg, alpha))  # same robot root
        out.append((human, CarState(human.y + 8.0, human.x, human.v), hg, hg, alpha))  # the same root twice
    return out


@pytest.mark.parametrize("mode", ["exact", "paper"])
def test_plans_over_cached_graphs_are_the_plans_over_fresh_ones(params, monkeypatch, mode):
    horizon = 4 if mode == "exact" else 3
    states = _states(params.model, 12, seed=7)
    monkeypatch.setattr(tree, "GRAPHS", GraphCache(0))  # no cache: every tree over its own new graph
    fresh = [_fields(plan(params, *s, horizon=horizon, mode=mode)) for s in states]
    cache = GraphCache(64)
    monkeypatch.setattr(tree, "GRAPHS", cache)
    order = np.random.default_rng(3).permutation(len(states))  # warm the cache in another order
    for i in order[: len(order) // 2]:
        plan(params, *states[i], horizon=horizon, mode=mode)
    cached = [_fields(plan(params, *s, horizon=horizon, mode=mode)) for s in states]
    assert cache.hits > len(states), "the cache was not used: the comparison checks nothing"
    assert cached == fresh


def test_a_robot_alone_over_a_cached_graph_plans_as_over_a_fresh_one(params, monkeypatch):
    rng = np.random.default_rng(5)
    states = [random_state(params.model, rng) for _ in range(20)]
    monkeypatch.setattr(tree, "GRAPHS", GraphCache(0))
    fresh = [_fields(plan(params, None, s[1], s[2], s[3], s[4], horizon=4)) for s in states]
    cache = GraphCache(64)
    monkeypatch.setattr(tree, "GRAPHS", cache)
    for s in states:  # the robot's graphs built beside a human first
        plan(params, *s, horizon=4)
    alone = [_fields(plan(params, None, s[1], s[2], s[3], s[4], horizon=4)) for s in states]
    assert cache.hits >= len(states)
    assert alone == fresh


def test_the_estimate_after_a_plan_from_the_same_state_builds_no_graph(params, monkeypatch):
    cache = GraphCache(8)
    monkeypatch.setattr(tree, "GRAPHS", cache)
    rng = np.random.default_rng(11)
    for _ in range(10):
        human, robot, hg, rg, alpha = random_state(params.model, rng)
        cache.clear()
        monkeypatch.setattr(tree, "GRAPHS", GraphCache(0))
        fresh = grid_q_values(params.model, human, hg, robot, rg, 3, GRID)
        monkeypatch.setattr(tree, "GRAPHS", cache)
        plan(params, human, robot, hg, rg, alpha, horizon=3)
        misses = cache.misses
        q = grid_q_values(params.model, human, hg, robot, rg, 3, GRID)  # the human's seat: roots swapped
        assert cache.misses == misses  # both cars' graphs came from the plan's
        np.testing.assert_array_equal(q, fresh)


def test_the_cache_keeps_at_most_its_size_and_evicts_the_least_recently_used(params):
    model = params.model
    cache = GraphCache(3)
    roots = [(model.lane_centre(0), 10.0 + i, 1) for i in range(5)]
    (g01, i0), (g01b, i1) = cache.graphs(model, roots[:2], 3)
    assert g01 is g01b and (i0, i1) == (0, 1)  # two misses: one graph for both
    assert cache.misses == 2 and cache.hits == 0 and len(cache) == 2
    ((g0, j0),) = cache.graphs(model, [roots[0]], 3)
    assert (g0, j0) == (g01, 0) and cache.hits == 1
    cache.graphs(model, roots[2:4], 3)  # roots 2 and 3 in: root 1, the least recently used, goes
    assert len(cache) == 3
    ((g1, _),) = cache.graphs(model, [roots[1]], 3)
    assert g1 is not g01 and cache.misses == 5  # built again; root 0 goes (used before 2 and 3)
    cache.graphs(model, [roots[0]], 3)
    assert cache.misses == 6  # built again; root 2 goes
    cache.graphs(model, [roots[3]], 3)
    assert cache.hits == 2  # 3 stayed
    cache.graphs(model, [roots[3]], 4)
    assert cache.misses == 7  # another horizon is another graph


def test_no_cache_builds_every_time(params):
    cache = GraphCache(0)
    root = (params.model.lane_centre(1), 12.0, 0)
    (a, _), = cache.graphs(params.model, [root], 3)
    (b, _), = cache.graphs(params.model, [root], 3)
    assert a is not b and cache.hits == 0 and len(cache) == 0


def test_a_bad_cache_size_is_refused(monkeypatch):
    monkeypatch.setenv("MERGE_STUDY_GRAPH_CACHE", "lots")
    with pytest.raises(ValueError, match="MERGE_STUDY_GRAPH_CACHE"):
        tree._cache_size()
    monkeypatch.setenv("MERGE_STUDY_GRAPH_CACHE", "12")
    assert tree._cache_size() == 12


def test_trees_over_a_cached_graph_are_the_trees_over_a_fresh_one(params):
    """The nodes a search builds over a graph shared with another car's root are those over the car's own."""
    model = params.model
    car, other = CarState(0.0, model.lane_centre(0), 14.0), CarState(4.0, model.lane_centre(1), 11.0)
    shared, _ = CarTree.pair(model, car, 1, other, 0, 3)
    own = CarTree(model, car, 1, 3, graph=tree.MotionGraph(model, [(car.x, car.v, 1)], 3), root=0)
    for t in (shared, own):
        t.build_all()
    for a, b in zip(shared.levels, own.levels, strict=True):
        assert a.n == b.n
        np.testing.assert_array_equal(a.sy[:a.n], b.sy[:b.n])
        np.testing.assert_array_equal(a.sx[:a.n], b.sx[:b.n])
        np.testing.assert_array_equal(a.action[:a.n], b.action[:b.n])
    for k in range(4):
        nodes = np.arange(own.levels[k].n)
        np.testing.assert_array_equal(shared.reward(k, nodes), own.reward(k, nodes))
        np.testing.assert_array_equal(shared.best_to_go(k, nodes), own.best_to_go(k, nodes))
