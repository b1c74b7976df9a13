"""The node spreads its drives' ticks over the tick (server/runtime/sessions.py, worker.aligned):
drives that start together still tick at different instants, so their planner calls queue less."""

from __future__ import annotations

from types import SimpleNamespace

from hypothesis import given
from hypothesis import strategies as st

from server.runtime.sessions import PHASE_SLOTS, SessionManager
from server.runtime.worker import aligned


@given(now=st.floats(0, 1e6), dt=st.floats(0.01, 1.0), frac=st.floats(0, 0.999))
def test_aligned_is_the_next_instant_at_the_phase(now, dt, frac):
    phase = frac * dt
    t = aligned(now, dt, phase)
    assert now - 1e-9 <= t < now + dt + 1e-9
    k = round((t - phase) / dt)
    assert abs(t - (phase + k * dt)) < 1e-6


def _manager(slots: list[int]) -> SessionManager:
    manager = SessionManager.__new__(SessionManager)
    manager.live = {i: SimpleNamespace(phase_slot=s) for i, s in enumerate(slots)}
    return manager


def test_each_new_drive_takes_the_least_used_phase():
    manager = _manager([])
    taken = []
    for i in range(2 * PHASE_SLOTS + 3):  # a burst of arrivals, none ending meanwhile
        slot = manager._phase_slot()
        taken.append(slot)
        manager.live[i] = SimpleNamespace(phase_slot=slot)
    counts = [taken.count(s) for s in range(PHASE_SLOTS)]
    assert max(counts) - min(counts) <= 1  # spread evenly, whatever the number of drives
    assert taken[:PHASE_SLOTS] == list(range(PHASE_SLOTS))


def test_a_freed_phase_is_taken_again_first():
    manager = _manager([s for s in range(PHASE_SLOTS)] * 2)
    del manager.live[7]  # the drive in slot 7 ended
    assert manager._phase_slot() == 7
