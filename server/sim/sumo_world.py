"""The authoritative world: SUMO through libsumo, with both cars under external control.

Each simulation step, the task model's dynamics act as the cars' controller: the commanded state is
placed with `moveToXY(keepRoute=2)` (speed mode 0, lane-change mode 0), SUMO steps, and the state is
read back from SUMO through subscriptions (position, speed, lane index). Collisions are decided by the
task model's footprint test on the read-back states; SUMO's own collision list is logged beside it
(it does not see side overlaps of cars placed this way, see docs/architecture.md).

libsumo holds one simulation per process, so at most one SumoWorld may be open in a process.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os

from server.sim.model import Action, CarState, TaskModel
from server.sim.network import EDGE_ID, network_file
from server.sim.world import AGENTS, HUMAN, ROBOT, World, WorldState
from study_protocol.schema import Protocol

# libsumo bundles its own libarrow and, on import, prints to stdout a warning when the installed pyarrow
# is another version. No process that loads libsumo imports pyarrow (tests/runtime/test_pyarrow_isolation.py),
# so the two never meet; the warning goes to the log instead of into a command's output (simulate's JSON).
with contextlib.redirect_stdout(io.StringIO()) as _import_output:
    import libsumo
if _import_output.getvalue().strip():
    logging.getLogger("merge_study.sumo").info("libsumo on import: %s", " ".join(_import_output.getvalue().split()))

_SUBSCRIBED = (libsumo.VAR_POSITION, libsumo.VAR_SPEED, libsumo.VAR_LANE_INDEX)
_open_in_process: int | None = None  # pid of the process whose SumoWorld is open


class SumoWorldError(RuntimeError):
    """SUMO refused a command; the message names the vehicle and the command."""


class SumoWorld(World):
    name = "sumo"

    def __init__(self, model: TaskModel, protocol: Protocol):
        global _open_in_process
        if _open_in_process == os.getpid():
            raise SumoWorldError("a SumoWorld is already open in this process (libsumo holds one)")
        super().__init__(model)
        self.protocol = protocol
        self._net: str | None = None
        self._present: set[str] = set()
        self._started = False
        _open_in_process = os.getpid()

    # --- lifecycle ------------------------------------------------------------------------------
    def _args(self, net: str) -> list[str]:
        return [
            "sumo", "-n", net,
            "--step-length", f"{self.model.dt}",
            "--lateral-resolution", "0.1",  # the sublane model: lateral positions inside a lane
            "--collision.action", "warn",
            "--collision.check-junctions", "true",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
            "--seed", "0",
        ]

    def _load(self, road_length_m: float) -> None:
        net = str(network_file(self.protocol, road_length_m))
        if net == self._net:
            for vid in list(self._present):
                libsumo.vehicle.unsubscribe(vid)
                libsumo.vehicle.remove(vid)
            self._present.clear()
            libsumo.simulationStep()
            return
        if self._started:
            libsumo.load(self._args(net)[1:])
        else:
            libsumo.start(self._args(net))
            self._started = True
        self._net = net
        self._present.clear()
        libsumo.route.add("study", [EDGE_ID])
        vtype = "study_car"
        libsumo.vehicletype.copy("DEFAULT_VEHTYPE", vtype)
        libsumo.vehicletype.setLength(vtype, self.model.car_length)
        libsumo.vehicletype.setWidth(vtype, self.model.car_width)
        libsumo.vehicletype.setMinGap(vtype, 0.0)
        libsumo.vehicletype.setMaxSpeed(vtype, self.model.v_max + 1.0)
        libsumo.vehicletype.setMaxSpeedLat(vtype, self.model.v_lat + 1.0)

    def close(self) -> None:
        global _open_in_process
        if self._started:
            libsumo.close()
            self._started = False
        if _open_in_process == os.getpid():
            _open_in_process = None

    # --- coordinates ----------------------------------------------------------------------------
    def _to_sumo(self, car: CarState) -> tuple[float, float]:
        """Model (centre y, lateral x) -> SUMO front-bumper (x, y)."""
        return car.y + self.model.car_length / 2, car.x - self.model.lanes * self.model.lane_width

    def _from_sumo(self, pos: tuple[float, float], speed: float) -> CarState:
        sx, sy = pos
        return CarState(sx - self.model.car_length / 2, sy + self.model.lanes * self.model.lane_width, speed)

    def _place(self, vid: str, car: CarState) -> None:
        sx, sy = self._to_sumo(car)
        try:
            libsumo.vehicle.moveToXY(vid, EDGE_ID, -1, sx, sy, angle=90.0, keepRoute=2)
            libsumo.vehicle.setSpeed(vid, car.v)  # speed mode 0: SUMO reports exactly this speed
        except libsumo.TraCIException as exc:
            raise SumoWorldError(f"{vid}: moveToXY to ({sx:.3f}, {sy:.3f}) refused: {exc}") from exc

    # --- World interface ------------------------------------------------------------------------
    def reset(self, road_length_m: float, human: CarState, robot: CarState) -> WorldState:
        self._load(road_length_m)
        starts = {HUMAN: CarState(*map(float, human)), ROBOT: CarState(*map(float, robot))}
        for vid, car in starts.items():
            lane = self.model.lane(car.x)
            depart_pos = max(car.y + self.model.car_length / 2 + self.protocol.road.run_in_m, 0.0)
            libsumo.vehicle.add(vid, "study", typeID="study_car", departLane=str(lane),
                                departPos=f"{depart_pos:.3f}", departSpeed=f"{car.v:.3f}")
            libsumo.vehicle.setSpeedMode(vid, 0)
            libsumo.vehicle.setLaneChangeMode(vid, 0)
            libsumo.vehicle.subscribe(vid, _SUBSCRIBED)
            self._present.add(vid)
        libsumo.simulationStep()  # insert both
        for vid, car in starts.items():
            self._place(vid, car)
        libsumo.simulationStep()
        return self._read()

    def step(self, human_action: Action | None, robot_action: Action | None) -> WorldState:
        current = self._read()
        for vid, action, car in ((HUMAN, human_action, current.human), (ROBOT, robot_action, current.robot)):
            if vid not in self._present:
                continue
            if action is None:
                libsumo.vehicle.unsubscribe(vid)
                libsumo.vehicle.remove(vid)
                self._present.discard(vid)
                continue
            self._place(vid, self.model.step(car, action))
        libsumo.simulationStep()
        return self._read()

    def _read(self) -> WorldState:
        cars: dict[str, CarState | None] = {}
        lanes: dict[str, int | None] = {}
        for vid in AGENTS:
            if vid not in self._present:
                cars[vid], lanes[vid] = None, None
                continue
            sub = libsumo.vehicle.getSubscriptionResults(vid)
            if not sub:
                raise SumoWorldError(f"{vid}: SUMO no longer has this vehicle")
            cars[vid] = self._from_sumo(sub[libsumo.VAR_POSITION], sub[libsumo.VAR_SPEED])
            lanes[vid] = int(sub[libsumo.VAR_LANE_INDEX])
            if not 0 <= lanes[vid] < self.model.lanes:
                raise SumoWorldError(f"{vid}: off the SUMO network at {sub[libsumo.VAR_POSITION]}")
        h, r = cars[HUMAN], cars[ROBOT]
        colliding = set(libsumo.simulation.getCollidingVehiclesIDList())
        return WorldState(
            human=h, robot=r, human_lane=lanes[HUMAN], robot_lane=lanes[ROBOT],
            collision=h is not None and r is not None and self.model.collide(h, r),
            world_collision=bool(colliding & {HUMAN, ROBOT}),
        )
