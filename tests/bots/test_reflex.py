"""The drivers' reflex: brake or steer away when contact is imminent, on the delayed observation, and
nothing otherwise."""

from __future__ import annotations

import math

import pytest

from server.bots.drivers import DRIVERS, MergeDriver, delay_steps, make_driver, time_to_contact
from server.bots.virtual import HumanSpec, play_trial
from server.sim.model import Action, CarState
from server.sim.trial import Observation
from server.sim.world import KinematicWorld
from study_protocol.schedule import TrialSpec


def _obs(me: CarState, other: CarState | None, t: float, my_goal: int = 1) -> Observation:
    return Observation(t=t, me=me, other=other, my_goal=my_goal, other_goal=1 - my_goal, road_length_m=200.0)


def _drive(driver, pairs, model):
    """Feed (me, other) pairs at successive ticks; the decisions."""
    driver.reset(0)
    return [driver.act(_obs(me, other, k * model.dt)) for k, (me, other) in enumerate(pairs)]


def _cut_in(model, start_turning: int = 1, ticks: int = 12, me_x: float | None = None):
    """Side by side at the same speed; the other car (left lane) turns right toward this one from
    tick `start_turning` on (at the task model's lateral speed)."""
    v = 15.0
    me_x = model.lane_centre(0) if me_x is None else me_x
    vy_turn = math.sqrt(v * v - model.v_lat ** 2)
    pairs, oy, ox = [], 0.0, model.lane_centre(1)
    for k in range(ticks):
        if k >= start_turning:
            oy, ox = oy + vy_turn * model.dt, ox - model.v_lat * model.dt
        elif k > 0:
            oy += v * model.dt
        pairs.append((CarState(v * model.dt * k, me_x, v), CarState(oy, ox, v)))
    return pairs


def _first_reflex(decisions) -> int | None:
    return next((k for k, d in enumerate(decisions) if d.info and "reflex" in d.info), None)


def test_a_car_cutting_in_from_the_side_makes_it_steer_away(model):
    decisions = _drive(make_driver("keep", model, delay_s=0.0, reflex=True), _cut_in(model), model)
    k = _first_reflex(decisions)
    assert k == 1  # as soon as two observations show the other car moving toward it
    assert decisions[k].action == Action.RIGHT and decisions[k].info["reflex"] == "right"
    assert decisions[0].action == Action.STAY  # before: the other car kept its lane, nothing imminent
    # the reflex off: the participant who holds still
    assert {d.action for d in _drive(make_driver("keep", model, delay_s=0.0), _cut_in(model), model)} == {
        Action.STAY}


def test_it_brakes_for_a_slow_car_ahead_when_it_cannot_steer_away(model):
    me = CarState(0.0, model.x_max, 15.0)  # at the road's left edge
    ahead = CarState(model.car_length + 3.0, model.x_max - 0.1, 8.0)  # slightly to its right, much slower
    before = (CarState(-3.0, model.x_max, 15.0), CarState(ahead.y - 8.0 * model.dt, ahead.x, 8.0))
    d = _drive(make_driver("keep", model, delay_s=0.0, reflex=True), [before, (me, ahead)], model)[-1]
    assert d.action == Action.DECELERATE
    # braking keeps them apart longer than holding on
    assert d.info["ttc_s"] > time_to_contact(model, me, Action.STAY, ahead, 8.0, 0.0, 2.0)


def test_it_brakes_rather_than_swerves_when_both_avoid_contact(model):
    me = CarState(0.0, model.lane_centre(0), 15.0)
    ahead = CarState(model.car_length + 2.8, model.lane_centre(0), 12.0)  # 2.8 m gap closing at 3 m/s
    before = (CarState(-3.0, me.x, 15.0), CarState(ahead.y - 12.0 * model.dt, ahead.x, 12.0))
    d = _drive(make_driver("keep", model, delay_s=0.0, reflex=True), [before, (me, ahead)], model)[-1]
    assert time_to_contact(model, me, Action.STAY, ahead, 12.0, 0.0, 1.0) <= 1.0
    assert d.action == Action.DECELERATE and d.info["ttc_s"] == math.inf


@pytest.mark.parametrize("other", [
    None,
    CarState(0.0, 6.0, 15.0),  # alongside in the other lane, keeping it
    CarState(30.0, 2.0, 15.0),  # ahead in the same lane, as fast
    CarState(-12.0, 2.0, 12.0),  # behind in the same lane, slower
])
def test_nothing_happens_when_no_contact_is_imminent(protocol, model, other):
    me = CarState(0.0, 2.0, 15.0)
    checked = 0
    for name in DRIVERS:
        with_reflex = make_driver(name, protocol, delay_s=0.0, reflex=True)
        without = make_driver(name, protocol, delay_s=0.0)
        now = (CarState(3.0, 2.0, 15.0), None if other is None else
               CarState(other.y + other.v * model.dt, other.x, other.v))
        got, want = _drive(with_reflex, [(me, other), now], model), _drive(without, [(me, other), now], model)
        own = want[-1].action
        if other is not None and time_to_contact(model, now[0], own, now[1], other.v, 0.0, 1.0) <= 1.0:
            # the model's own move would touch the other car: the reflex stops it
            assert got[-1].info["reflex"] and got[-1].action != own
            continue
        checked += 1
        assert [d.action for d in got] == [d.action for d in want], name
        assert _first_reflex(got) is None
    assert checked >= len(DRIVERS) - 1


def test_the_reflex_stops_the_model_turning_into_a_car_alongside(model):
    alongside = [(CarState(3.0 * k, 2.0, 15.0), CarState(3.0 * k, 6.0, 15.0)) for k in range(2)]
    decisions = _drive(make_driver("merge", model, reflex=True), alongside, model)
    assert [d.action for d in _drive(make_driver("merge", model), alongside, model)] == [Action.LEFT] * 2
    assert [d.action for d in decisions] == [Action.DECELERATE] * 2  # braking, the turn away is no better


def test_the_threshold_decides_what_is_imminent(model):
    pairs = _cut_in(model, ticks=2)
    (_, before), (me, other) = pairs
    ttc = time_to_contact(model, me, Action.STAY, other, (other.y - before.y) / model.dt, -model.v_lat, 5.0)
    assert 0.3 < ttc < 1.0
    late = make_driver("keep", model, delay_s=0.0, reflex=True, reflex_ttc_s=ttc - 0.1)
    early = make_driver("keep", model, delay_s=0.0, reflex=True, reflex_ttc_s=ttc + 0.1)
    assert _first_reflex(_drive(late, pairs[:2], model)) is None
    assert _first_reflex(_drive(early, pairs[:2], model)) == 1


@pytest.mark.parametrize("delay_s", [0.0, 0.2, 0.3, 0.6, 1.0])
def test_the_reflex_acts_on_the_delayed_observation(model, delay_s):
    start = 4
    decisions = _drive(make_driver("keep", model, delay_s=delay_s, reflex=True), _cut_in(model, start), model)
    assert _first_reflex(decisions) == start + delay_steps(delay_s, model.dt)


@pytest.mark.parametrize("name", DRIVERS)
def test_every_model_steers_away_from_a_car_cutting_in(protocol, model, name):
    driver = make_driver(name, protocol, delay_s=0.0, reflex=True)
    assert driver.params()["reflex"] is True and driver.params()["reflex_ttc_s"] == 1.0
    assert _drive(driver, _cut_in(model), model)[1].action == Action.RIGHT


@pytest.mark.parametrize("name", DRIVERS)
def test_closed_loop_the_reflex_escapes_a_robot_that_cuts_in(protocol, model, name):
    """A scripted robot, faster, turns into the human's lane from the first tick: a model without
    the reflex is hit, with it (0.3 s delay) escapes."""
    spec = TrialSpec(index=1, practice=False, road_length_m=100.0, alpha=0.0, seed=1, human_lane=0, robot_lane=1,
                     human_speed_mps=15.0, robot_speed_mps=20.0, robot_colour="#d62728")
    outcomes = {}
    for reflex in (False, True):
        human = make_driver(name, protocol, delay_s=0.3, reflex=reflex)
        result, ticks = play_trial(protocol, model, spec, KinematicWorld(model), human, MergeDriver(model))
        outcomes[reflex] = result.outcome
    assert outcomes == {False: "collision", True: "completed"}


def test_simulated_participants_have_the_reflex_unless_it_is_turned_off(protocol):
    assert HumanSpec("gap").make(protocol).reflex is True
    assert HumanSpec("gap", {"reflex": False}).make(protocol).reflex is False
    assert HumanSpec("gap").params == {"reflex": True}
    assert make_driver("gap", protocol).reflex is False  # the model itself: off
    with pytest.raises(ValueError, match="reflex_ttc_s"):
        make_driver("keep", protocol, reflex_ttc_s=0.0)
