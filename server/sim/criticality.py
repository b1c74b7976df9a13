"""Criticality of a trial: the standard surrogate safety measures, from its ticks and the task model.

    criticality(model, ticks) -> Criticality

Computed once when the trial ends (`server.sim.trial.Trial.result`), stored with the trial
(``trials.min_ttc_s`` ...; server/db/queries.py) and recomputed from the stored ticks where a trial
has no result (an abort whose runner is gone, trials stored before these measures). The definitions
(docs/task_model.md, "Criticality measures", with their sources) for this task's two cars, rectangles
of length ``L`` and width ``W`` whose centres are at ``(y, x)`` with speed ``v`` along the road:

- the cars are *in one band* when ``|dx| < W`` (their lateral extents overlap: one follows the other),
  *side by side* when ``|dy| < L`` (their longitudinal extents overlap);
- bumper-to-bumper gap ``g = |dy| - L``; the follower is the car behind (smaller ``y``), the leader
  the other; closing speed ``c = v_follower - v_leader``;
- **minimum time to collision** ``min TTC = min g / c`` over the ticks in one band with ``g > 0`` and
  ``c > 0`` (both cars keep their speeds);
- **minimum time headway** ``min g / v_follower`` over the ticks in one band with ``g > 0`` and
  ``v_follower > 0`` (net, bumper to bumper: the time gap);
- **maximum DRAC** (deceleration rate to avoid a crash) ``max c^2 / (2 g)`` over the same ticks as TTC;
- **minimum lateral gap** ``min |dx| - W`` over the ticks side by side; **minimum longitudinal gap**
  ``min |dy| - L`` over the ticks in one band (signed: negative is the depth of an overlap, a
  collision);
- **post-encroachment time at the merge** (PET): the conflict area is the part of the road both cars'
  footprints covered (the intersection of the areas they swept); PET is the least time between one car
  leaving a point of it and the other reaching that point: ``min |t_i - t_j|`` over a tick ``i`` of
  the human and a tick ``j`` of the robot whose footprints overlap (``|y_i - y_j| < L`` and
  ``|x_i - x_j| < W``). The cars start side by side in different lanes, so every such overlap is
  where one of them changed into a lane the other drove in: the merge. 0 when both cover a point at
  once (a collision); at the ticks' resolution (``dt``).

Only ticks with both cars on the road count (for PET: each car's ticks on the road). A measure
whose situation never arose is None (e.g. the cars were never in one band closing: no TTC). The
minimum lateral gap always exists for a trial with ticks (both cars start side by side at tick 0),
so a stored trial whose ``min_lateral_gap_m`` is NULL has no measures computed (stored before them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np

from server.sim.model import CarState, TaskModel

# The measures, in the order of the trial's columns (each the name of a `trials` column).
MEASURES: tuple[str, ...] = ("min_ttc_s", "min_time_headway_s", "pet_s", "min_lateral_gap_m",
                             "min_longitudinal_gap_m", "max_drac_mps2")
TTC_CRITICAL_S = 1.5  # [s] a min TTC below this is a critical encounter (Hayward 1972; the dashboard's share)


@dataclass(frozen=True)
class Criticality:
    min_ttc_s: float | None = None  # [s]
    min_time_headway_s: float | None = None  # [s]
    pet_s: float | None = None  # [s]
    min_lateral_gap_m: float | None = None  # [m] signed
    min_longitudinal_gap_m: float | None = None  # [m] signed
    max_drac_mps2: float | None = None  # [m/s^2]

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_mapping(cls, values) -> Criticality:
        """From any mapping or object with the measures' names (a stored trial row, a dict)."""
        get = values.get if hasattr(values, "get") else (lambda k: getattr(values, k, None))
        return cls(**{f.name: None if get(f.name) is None else float(get(f.name)) for f in fields(cls)})


assert tuple(f.name for f in fields(Criticality)) == MEASURES


def _min(a: float | None, b: float) -> float:
    return b if a is None or b < a else a


def _max(a: float | None, b: float) -> float:
    return b if a is None or b > a else a


def criticality(model: TaskModel, ticks: Sequence) -> Criticality:
    """The measures over `ticks` (objects with `t` and `human`, `robot` CarStates or None, as
    server.sim.trial.Tick); see the module docstring."""
    L, W = model.car_length, model.car_width
    ttc = headway = lat = lon = drac = None
    tracks: dict[str, list[tuple[float, float, float]]] = {"human": [], "robot": []}  # (t, y, x) on the road
    for tk in ticks:
        h, r = tk.human, tk.robot
        t = float(tk.t)
        if h is not None:
            tracks["human"].append((t, float(h[0]), float(h[1])))
        if r is not None:
            tracks["robot"].append((t, float(r[0]), float(r[1])))
        if h is None or r is None:
            continue
        h, r = CarState(*h), CarState(*r)
        dx, dy = abs(h.x - r.x), abs(h.y - r.y)
        if dy < L:
            lat = _min(lat, dx - W)
        if dx < W:
            gap = dy - L
            lon = _min(lon, gap)
            if gap > 0:
                follower, leader = (h, r) if h.y < r.y else (r, h)
                if follower.v > 0:
                    headway = _min(headway, gap / follower.v)
                closing = follower.v - leader.v
                if closing > 0:
                    ttc = _min(ttc, gap / closing)
                    drac = _max(drac, closing * closing / (2 * gap))
    pet = None
    if tracks["human"] and tracks["robot"]:
        hu, ro = np.asarray(tracks["human"]), np.asarray(tracks["robot"])  # every pair of ticks at once
        overlap = ((np.abs(hu[:, None, 1] - ro[None, :, 1]) < L) & (np.abs(hu[:, None, 2] - ro[None, :, 2]) < W))
        if overlap.any():
            pet = float(np.abs(hu[:, None, 0] - ro[None, :, 0])[overlap].min())
    return Criticality(min_ttc_s=ttc, min_time_headway_s=headway, pet_s=pet, min_lateral_gap_m=lat,
                       min_longitudinal_gap_m=lon, max_drac_mps2=drac)

