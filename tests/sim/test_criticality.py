"""The criticality measures (server/sim/criticality.py, docs/task_model.md "Criticality measures") on
hand-built tick sequences whose answers the test knows, on random sequences against an independent
array implementation written here, and on a real trial (the measures are part of its result)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from server.sim.criticality import MEASURES, Criticality, criticality
from server.sim.model import CarState, TaskModel

L, W, LANE = 5.0, 1.8, 4.0  # the paper's protocol: car length and width, lane width
DT = 0.2


@dataclass(frozen=True)
class T:
    t: float
    human: CarState | None
    robot: CarState | None


def ticks(human: list, robot: list) -> list[T]:
    return [T(round(k * DT, 9), None if h is None else CarState(*h), None if r is None else CarState(*r))
            for k, (h, r) in enumerate(zip(human, robot, strict=True))]


def test_a_faster_follower_in_the_same_lane(model: TaskModel):
    # the robot 20 m ahead (centre to centre) at 10 m/s, the human behind at 14 m/s, same lane, 10 ticks
    n, v_f, v_l, d0 = 10, 14.0, 10.0, 20.0
    human = [(v_f * DT * k, 2.0, v_f) for k in range(n)]
    robot = [(d0 + v_l * DT * k, 2.0, v_l) for k in range(n)]
    c = criticality(model, ticks(human, robot))
    last_gap = d0 - (v_f - v_l) * DT * (n - 1) - L  # the smallest gap, at the last tick
    assert c.min_ttc_s == pytest.approx(last_gap / (v_f - v_l))
    assert c.max_drac_mps2 == pytest.approx((v_f - v_l) ** 2 / (2 * last_gap))
    assert c.min_time_headway_s == pytest.approx(last_gap / v_f)
    assert c.min_longitudinal_gap_m == pytest.approx(last_gap)
    assert c.min_lateral_gap_m is None  # never side by side
    # PET: the follower reaches where the leader was; at tick i it is at 2.8 i, the leader at tick j at
    # 20 + 2 j; footprints overlap when |0.8 i + 2 (i - j) - 20| < L, first with i - j = 4 (i = 9, j = 5);
    # i - j = 3 would need i > 11.25, past the last tick
    assert c.pet_s == pytest.approx(4 * DT)


def test_a_slower_follower_has_a_headway_but_no_ttc(model):
    human = [(0.0 + 8 * DT * k, 6.0, 8.0) for k in range(5)]
    robot = [(30.0 + 12 * DT * k, 6.0, 12.0) for k in range(5)]
    c = criticality(model, ticks(human, robot))
    assert c.min_ttc_s is None and c.max_drac_mps2 is None
    assert c.min_time_headway_s == pytest.approx((30.0 - L) / 8.0)  # the first tick: the gap only grows


def test_side_by_side_in_their_lanes(model):
    human = [(15 * DT * k, 2.0, 15.0) for k in range(5)]
    robot = [(15 * DT * k + 1.0, 6.0, 15.0) for k in range(5)]
    c = criticality(model, ticks(human, robot))
    assert c.min_lateral_gap_m == pytest.approx(4.0 - W)
    assert (c.min_ttc_s, c.min_time_headway_s, c.min_longitudinal_gap_m, c.max_drac_mps2, c.pet_s) == (None,) * 5


def test_pet_at_the_merge(model):
    # the human crosses the boundary at ticks 2 and 3 around y = 50 m; the robot crosses the other way at
    # ticks 7 and 8, 3 m further on (their footprints of ticks 3 and 7 overlap); elsewhere far apart
    hx = [2.0, 2.0, 3.5, 4.5, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0]
    rx = [6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 6.0, 4.4, 3.3, 2.0]
    hy = [0.0, 0.0, 50.0, 50.5, 200.0, 200.0, 200.0, 200.0, 200.0, 200.0]
    ry = [100.0] * 7 + [53.0, 53.5, 80.0]
    c = criticality(model, ticks([(y, x, 0.0) for y, x in zip(hy, hx, strict=True)],
                                 [(y, x, 0.0) for y, x in zip(ry, rx, strict=True)]))
    assert c.pet_s == pytest.approx(7 * DT - 3 * DT)
    # the same crossings 6 m further along the road (>= L): the footprints never overlap, no conflict area
    ry2 = [100.0] * 7 + [56.6, 56.6, 80.0]
    c2 = criticality(model, ticks([(y, x, 0.0) for y, x in zip(hy, hx, strict=True)],
                                  [(y, x, 0.0) for y, x in zip(ry2, rx, strict=True)]))
    assert c2.pet_s is None


def test_ticks_with_a_car_off_the_road_do_not_count(model):
    human = [(0.0, 2.0, 14.0), (2.8, 2.0, 14.0), None]
    robot = [(20.0, 2.0, 10.0), (22.0, 2.0, 10.0), (24.0, 2.0, 10.0)]
    c = criticality(model, ticks(human, robot))
    assert c.min_ttc_s == pytest.approx((22.0 - 2.8 - L) / 4.0)
    assert criticality(model, []) == Criticality()


def test_an_overlap_gives_negative_gaps(model):
    c = criticality(model, ticks([(10.0, 2.0, 5.0)], [(13.0, 3.0, 5.0)]))
    assert c.min_lateral_gap_m == pytest.approx(1.0 - W) and c.min_longitudinal_gap_m == pytest.approx(3.0 - L)
    assert c.pet_s == 0.0  # both on the same piece of road at once


def test_pet_where_one_car_drives_where_the_other_was(model):
    # the robot drives the left lane (x = 6) to y = 50 at ticks 0..5, then is far ahead; the human changes
    # into the left lane and reaches y = 48 at tick 9: it covers the robot's footprint of tick 5
    robot = [(10.0 * k, 6.0, 10.0) for k in range(6)] + [(200.0, 2.0, 10.0)] * 4
    human = [(0.0, 2.0, 0.0)] * 8 + [(44.0, 5.0, 10.0), (48.0, 6.0, 10.0)]
    c = criticality(model, ticks(human, robot))
    # overlaps: human 9 (48, 6) with robot 5 (50, 6) -> 4 ticks; human 8 (44, 5) with robot 4 (40): 4 m -> 4
    assert c.pet_s == pytest.approx(4 * DT)


# --- random sequences against an independent implementation -------------------------------------------

def reference(ticks_: list[T]) -> dict:
    """The definitions of docs/task_model.md over numpy arrays (written apart from the module)."""
    both = [k for k in ticks_ if k.human is not None and k.robot is not None]
    if not both:
        out = dict.fromkeys(MEASURES)
        hs = [k for k in ticks_ if k.human is not None]
        rs = [k for k in ticks_ if k.robot is not None]
        pets = [abs(a.t - b.t) for a in hs for b in rs
                if abs(a.human.y - b.robot.y) < L and abs(a.human.x - b.robot.x) < W]
        out["pet_s"] = min(pets) if pets else None
        return out
    h = np.array([k.human for k in both], dtype=float)
    r = np.array([k.robot for k in both], dtype=float)
    dx, dy = np.abs(h[:, 1] - r[:, 1]), np.abs(h[:, 0] - r[:, 0])
    gap = dy - L
    v_rear = np.where(h[:, 0] < r[:, 0], h[:, 2], r[:, 2])
    v_front = np.where(h[:, 0] < r[:, 0], r[:, 2], h[:, 2])
    closing = v_rear - v_front
    band, side = dx < W, dy < L
    follow = band & (gap > 0)
    closing_ok = follow & (closing > 0)
    moving = follow & (v_rear > 0)

    def pick(fn, mask, values):
        return float(fn(values[mask])) if mask.any() else None

    # PET: every pair (a tick of the human, a tick of the robot, each on the road) whose footprints overlap
    hs = [(k.t, *k.human) for k in ticks_ if k.human is not None]
    rs = [(k.t, *k.robot) for k in ticks_ if k.robot is not None]
    pets = [abs(th - tr) for th, yh, xh, _ in hs for tr, yr, xr, _ in rs if abs(yh - yr) < L and abs(xh - xr) < W]
    return {
        "min_ttc_s": pick(np.min, closing_ok, np.divide(gap, closing, where=closing_ok, out=np.full_like(gap, np.inf))),
        "min_time_headway_s": pick(np.min, moving, np.divide(gap, v_rear, where=moving, out=np.full_like(gap, np.inf))),
        "pet_s": min(pets) if pets else None,
        "min_lateral_gap_m": pick(np.min, side, dx - W),
        "min_longitudinal_gap_m": pick(np.min, band, gap),
        "max_drac_mps2": pick(np.max, closing_ok,
                              np.divide(closing**2, 2 * gap, where=closing_ok, out=np.zeros_like(gap))),
    }


car = st.tuples(st.floats(0, 60, allow_nan=False), st.floats(W / 2, 2 * LANE - W / 2, allow_nan=False),
                st.floats(0, 30, allow_nan=False))
tick_pairs = st.lists(st.tuples(st.one_of(st.none(), car), st.one_of(st.none(), car)), max_size=30)


@settings(max_examples=300, deadline=None)
@given(tick_pairs)
def test_random_sequences_match_the_reference(model, pairs):
    tk = ticks([h for h, _ in pairs], [r for _, r in pairs])
    got, want = criticality(model, tk).as_dict(), reference(tk)
    for name in MEASURES:
        assert (got[name] is None) == (want[name] is None), name
        if got[name] is not None:
            assert got[name] == pytest.approx(want[name], rel=1e-12, abs=1e-12), name


@settings(max_examples=200, deadline=None)
@given(tick_pairs, st.floats(-50, 50, allow_nan=False))
def test_symmetries(model, pairs, shift):
    """Swapping the cars, moving both along the road and mirroring the road change no measure."""
    tk = ticks([h for h, _ in pairs], [r for _, r in pairs])
    base = criticality(model, tk).as_dict()
    swapped = criticality(model, [T(k.t, k.robot, k.human) for k in tk]).as_dict()

    def moved(c):
        return None if c is None else CarState(c.y + shift, 2 * LANE - c.x, c.v)

    mirrored = criticality(model, [T(k.t, moved(k.human), moved(k.robot)) for k in tk]).as_dict()
    for name in MEASURES:
        for other in (swapped, mirrored):
            assert (base[name] is None) == (other[name] is None), name
            if base[name] is not None:
                assert other[name] == pytest.approx(base[name], rel=1e-9, abs=1e-9), name


def test_a_trials_result_carries_its_measures(protocol, model):
    from server.bots.drivers import make_driver
    from server.planning import make_robot
    from server.runtime.headless import run_trial
    from server.sim.world import KinematicWorld
    from study_protocol.schedule import schedule_for

    spec = schedule_for(protocol, 3, "crit")[1]
    result, tk = run_trial(protocol, spec, KinematicWorld(model), make_driver("merge", model),
                           make_robot(protocol, spec.alpha))
    assert result.criticality == criticality(model, tk)
    assert result.criticality.min_lateral_gap_m is not None  # side by side at the start
    assert result.as_dict()["criticality"]["min_lateral_gap_m"] == result.criticality.min_lateral_gap_m
