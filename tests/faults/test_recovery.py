"""A trial's outcome and its participant's step change together (issue 13, point 1), on both backends."""

from __future__ import annotations

import asyncio

import pytest

from server.db import Database
from server.db import queries as q
from server.db.models import Event, Participant, Trial
from server.runtime import flow
from server.runtime.sessions import SessionManager


def _at_trial(db: Database, protocol) -> tuple[int, str]:
    with db.session() as s:
        study = q.create_study(s, protocol, seed=5, status="open")
        p = q.create_participant(s, study)
        p.step, p.current_trial_index = flow.TRIAL, 0
        return p.id, p.token


def _stuck(db: Database, pid: int) -> int:
    """What a worker did before the fix: the trial stored aborted, the participant left at it."""
    with db.session() as s:
        p = s.get(Participant, pid)
        trial = flow.begin_trial(s, p, planner_mode="exact", world="kinematic")
        q.finish_trial(s, trial.id, None, outcome="aborted")
        return trial.id


def test_end_trial_moves_the_step_in_the_same_transaction(db, protocol):
    pid, _ = _at_trial(db, protocol)
    with db.session() as s:
        trial = flow.begin_trial(s, s.get(Participant, pid), planner_mode="exact", world="kinematic")
    with db.session() as s:
        flow.end_trial(s, trial.id, None, outcome="aborted", reason="the session worker failed")
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.current_trial_index) == (flow.TRIAL, 1)
        assert s.get(Trial, trial.id).outcome == "aborted"
        assert [(e.kind, e.detail) for e in q.events_of(s, p)] == [("abort", "the session worker failed")]
    with db.session() as s:  # a second ending (recovery after the worker) changes nothing
        flow.end_trial(s, trial.id, None, outcome="aborted", reason="server restarted")
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.current_trial_index) == (flow.TRIAL, 1)
        assert len(s.query(Event).all()) == 1


def test_an_end_that_cannot_be_stored_leaves_the_step_too(db, protocol):
    pid, _ = _at_trial(db, protocol)
    with db.session() as s:
        trial = flow.begin_trial(s, s.get(Participant, pid), planner_mode="exact", world="kinematic")
    with pytest.raises(RuntimeError), db.session() as s:
        flow.end_trial(s, trial.id, None, outcome="aborted")
        raise RuntimeError("the commit fails")
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.current_trial_index, s.get(Trial, trial.id).outcome) == (flow.TRIAL, 0, None)


def test_start_up_recovery_moves_a_participant_whose_trial_has_an_outcome(db, protocol):
    pid, _ = _at_trial(db, protocol)
    _stuck(db, pid)
    with db.session() as s:
        assert flow.abandon_open_trials(s) == 1
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.current_trial_index) == (flow.TRIAL, 1)
        assert flow.abandon_open_trials(s) == 0


def test_a_socket_at_an_ended_trial_repairs_the_step_for_good(db, protocol):
    """`SessionManager._begin` refuses the socket (the trial is over) and keeps the repair."""
    pid, token = _at_trial(db, protocol)
    _stuck(db, pid)
    manager = SessionManager(db, pool=None, world="kinematic")
    with pytest.raises(flow.FlowError) as err:
        manager._begin(token)
    assert err.value.status == 409 and err.value.step == flow.TRIAL
    with db.session() as s:
        p = s.get(Participant, pid)
        assert (p.step, p.current_trial_index) == (flow.TRIAL, 1)
    pid2, public_id, trial_id, spec, _ = manager._begin(token)  # the next socket drives trial 1
    assert (pid2, spec.index) == (pid, 1)
    asyncio.run(asyncio.sleep(0))


def _scripted_trial(db, protocol):
    """A participant at their first trial, the trial begun, and the scripted drive of it (not stored):
    (participant id, trial row, result, ticks)."""
    from tests.db.scripted import run_scripted

    pid, _ = _at_trial(db, protocol)
    with db.session() as s:
        p = s.get(Participant, pid)
        trial = flow.begin_trial(s, p, planner_mode="exact", world="kinematic")
        spec = flow.current_spec(p)
    result, ticks = run_scripted(protocol, spec)
    return pid, trial, result, ticks


def test_the_tick_writer_stores_ticks_and_the_end_with_the_step_and_survives_a_refused_end(db, protocol):
    """The worker's TickWriter: ticks handed over and the end reach the database together with the
    participant's step; an end the database refuses (here: no such trial) is reported to its waiter
    and does not jam the writer for the ticks and ends after it."""
    from server.runtime.worker import TickWriter

    pid, trial, result, ticks = _scripted_trial(db, protocol)
    writer = TickWriter(db, every_s=0.2)
    try:
        for tick in ticks[:5]:
            writer.add(trial.id, tick)
        with pytest.raises(RuntimeError, match="refused"):
            writer.end(10**6, None, "aborted", timeout_s=30)
        for tick in ticks[5:]:
            writer.add(trial.id, tick)
        assert writer.end(trial.id, result, timeout_s=30)
        assert writer.backlog_s() == 0.0
    finally:
        writer.close()
    with db.session() as s:
        assert len(q.ticks_of(s, trial.id)) == len(ticks)
        assert s.get(Trial, trial.id).outcome == result.outcome
        p = s.get(Participant, pid)
        assert p.step == (flow.QUESTIONS if result.outcome != "aborted" else flow.TRIAL)


def test_the_store_is_bounded_by_the_writers_progress_not_by_wall_time(db, protocol):
    """StoreProgress with the worker's real TickWriter on a locked database: time the worker did not
    run (here a check 10 s after the last, as after a stopped process) adds one tick's length at most;
    checks a tick apart reach the bound; a stored tick resets the clock; a backlog past its bound in
    ticks ends the drive too."""
    import time

    from server.runtime.worker import StoreProgress, TickWriter
    from tests.faults.harness import DatabaseLock

    _, trial, _, ticks = _scripted_trial(db, protocol)
    writer = TickWriter(db, every_s=0.05)
    try:
        store = StoreProgress(writer, dt_s=0.2, bound_s=2.0, backlog_ticks=len(ticks))
        assert store.check(0.0) is None and store.stall_s == 0.0  # nothing to store: no stall
        with DatabaseLock(db.engine.url.render_as_string(hide_password=False), 8.0) as lock:
            writer.add(trial.id, ticks[0])
            now = 0.0
            for _ in range(5):  # five checks 10 s apart: the process did not run in between
                now += 10.0
                assert store.check(now) is None
            assert store.stall_s == pytest.approx(1.0) and store.backlog == 1
            reason = None
            for _ in range(10):  # checks a tick apart: the writer has run and stored nothing
                now += 0.2
                reason = reason or store.check(now)
            assert reason is not None and "stored no tick for 2 s" in reason
            tight = StoreProgress(writer, dt_s=0.2, bound_s=60.0, backlog_ticks=3)
            for tick in ticks[1:5]:
                writer.add(trial.id, tick)
            assert "5 ticks wait to be stored (more than 3)" in tight.check(now)
            lock.wait()
        deadline = time.monotonic() + 60
        while writer.stored < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert writer.stored == 5
        assert store.check(now + 0.2) is None and store.stall_s == 0.0 and store.backlog == 0
    finally:
        writer.close()


def test_the_tick_writers_core_batches_store_every_tick_exactly_once(db, protocol):
    """The writer's tick-only batches (Core statements, no ORM session) store every tick as the ORM
    path would: each tick once, values as handed over, a batch handed over twice stored once."""
    from server.runtime.worker import TickWriter

    _, trial, result, ticks = _scripted_trial(db, protocol)
    writer = TickWriter(db, every_s=0.05)
    try:
        half = max(len(ticks) // 2, 1)  # the scripted drive's length depends on the drawn trial
        for tick in ticks[:half]:
            writer.add(trial.id, tick)
        assert writer.drain(30)
        assert writer.stored == half
        for tick in ticks[half // 2:]:  # some of them again (a retried batch): stored once
            writer.add(trial.id, tick)
        assert writer.end(trial.id, result, timeout_s=30)
    finally:
        writer.close()
    with db.session() as s:
        stored = q.ticks_of(s, trial.id)
        assert [t.tick for t in stored] == [t.tick for t in ticks]
        for row, tick in zip(stored, ticks, strict=True):
            assert (row.human_y, row.robot_y, row.human_action, row.keys) == \
                (tick.human.y if tick.human else None, tick.robot.y if tick.robot else None, tick.human_action,
                 tick.keys or "")
        assert s.get(Trial, trial.id).outcome == result.outcome
