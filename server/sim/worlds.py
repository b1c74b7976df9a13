"""The world factory: a world of either kind by its name. Both kinds' modules are imported one way from
here (server/sim/world.py and server/sim/sumo_world.py import nothing from this module); the SUMO one
only when a SUMO world is asked for, since loading libsumo takes a while and a process holds one."""

from __future__ import annotations

from server.sim.model import TaskModel
from server.sim.world import KinematicWorld, World

WORLD_KINDS = ("sumo", "kinematic")


def make_world(kind: str, model: TaskModel, protocol=None) -> World:
    """`sumo` (authoritative, libsumo) or `kinematic` (pure model)."""
    if kind == "kinematic":
        return KinematicWorld(model)
    if kind == "sumo":
        from server.sim.sumo_world import SumoWorld

        if protocol is None:
            raise ValueError("the SUMO world needs the protocol (road geometry)")
        return SumoWorld(model, protocol)
    raise ValueError(f"unknown world {kind!r}; expected 'sumo' or 'kinematic'")
