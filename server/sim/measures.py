"""The one definition of an agent's success and merge time (docs/task_model.md, "Success and merge time").

Used by the trial runner when a trial ends and by the analysis on exported ticks, so both always
agree. Times are in seconds from the trial's start.
"""

from __future__ import annotations

from collections.abc import Sequence


def merge_time(times: Sequence[float], lanes: Sequence[int | None], goal_lane: int) -> float | None:
    """Time of the agent's last entry into its goal lane, or None if it never entered it.

    `times[i]`, `lanes[i]`: the agent's lane at each recorded tick while it was on the road (a None
    lane marks a tick after the car left and is ignored). An entry is a tick in the goal lane whose
    previous tick was not; a car that starts in its goal lane entered it at the first tick.
    """
    last: float | None = None
    previous: int | None = None
    for t, lane in zip(times, lanes, strict=True):
        if lane is None:
            continue
        if lane == goal_lane and previous != goal_lane:
            last = float(t)
        previous = lane
    return last


def success(exited: bool, lane_at_exit: int | None, goal_lane: int) -> bool:
    """An agent succeeded when it was in its goal lane when it reached the end of the road."""
    return bool(exited) and lane_at_exit == goal_lane


def agent_merge_time(times: Sequence[float], lanes: Sequence[int | None], goal_lane: int,
                     exited: bool, lane_at_exit: int | None) -> float | None:
    """Merge time of a successful agent; failed agents have none."""
    if not success(exited, lane_at_exit, goal_lane):
        return None
    return merge_time(times, lanes, goal_lane)
