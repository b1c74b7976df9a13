"""Where one driver's tick spends its CPU, stage by stage, across the processes it runs through.

    python benchmarks/tick_path.py [--trials 6] [--road 400] [--keys none|toggle] [--json out.json]

Runs whole drives in this one process the way a worker runs them (server/runtime/worker.py: the key
latch, the robot's decision with its online estimate, the SUMO step and the trial's record, the frame
and the spectators' estimate, the message over the pipe), then what the server does with each frame
(server/runtime/sessions.py: the message read off the pipe, the frame's JSON text for the participant
and, when someone watches, the spectators' copy), timing each stage with the thread's CPU clock
(time.thread_time_ns: what the stage costs the machine, not what waiting adds). The pipe is a real
multiprocessing Pipe: the frame is sent as the worker sends it and received as the server does.

The planner's own figures (benchmarks/planner.py) and the node's under load (benchmarks/sessions.py)
complement these: here the drives run one after another, on a quiet core, so each stage's cost is its
own. The human is the bench's participant (no key, or Up held every other 2 s).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from server.planning import make_robot  # noqa: E402
from server.runtime import messages as m  # noqa: E402
from server.runtime import worker as w  # noqa: E402
from server.runtime.keys import KeyLatch  # noqa: E402
from server.sim.model import TaskModel  # noqa: E402
from server.sim.trial import Trial  # noqa: E402
from server.sim.world import HUMAN, ROBOT  # noqa: E402
from server.sim.worlds import make_world  # noqa: E402
from study_protocol.schedule import schedule_for  # noqa: E402

STAGES = ["keys", "estimator", "planner", "robot_other", "sumo_step_and_record", "writer_hand_over",
          "store", "frame_data", "estimate_data", "pipe_send", "pipe_recv", "json_participant", "json_spectators"]


def bench_protocol(road_m: float):
    from study_protocol.schema import Protocol
    from tests.integration.live_server import quick_protocol

    p = quick_protocol(countdown_s=1, practice_road_m=road_m)
    if road_m not in p.conditions.road_lengths_m:
        p = p.model_copy(update={"conditions": p.conditions.model_copy(update={"road_lengths_m": [100.0, road_m]})})
    return Protocol.model_validate(p.model_dump())


def drive(protocol, spec, world, conn_w, conn_s, toggle_up: bool, costs: dict[str, list[float]], db=None,
          trial_id: int | None = None) -> int:
    model = TaskModel.from_protocol(protocol)
    trial = Trial(protocol, spec, world, model)
    robot = make_robot(protocol, spec.alpha, budget_s=w.live_budget_s(protocol), adaptive=spec.condition.adaptive)
    robot.reset(spec.seed)
    keys = KeyLatch()
    pending = [trial.start()]
    clock = time.thread_time_ns
    k = 0
    while not trial.done:
        k += 1
        if toggle_up and k % 10 == 3:
            keys.update({"up": (k // 10) % 2 == 1, "down": False, "left": False, "right": False})
        row: dict[str, float] = {}
        t0 = clock()
        ah, key_str = keys.sample() if trial.on_road(HUMAN) else (None, "")
        t1 = clock()
        row["keys"] = t1 - t0
        ar, info = None, None
        if trial.on_road(ROBOT):
            decision = robot.act(trial.observation(ROBOT))
            ar, info = decision.action, decision.info
        t2 = clock()
        est_ms = float(info.get("estimator_ms", 0.0)) if info else 0.0  # wall, but single-threaded here
        plan_ms = float(info.get("elapsed_ms", 0.0)) if info else 0.0
        total = (t2 - t1) / 1e6
        row["estimator"] = min(est_ms, total) * 1e6
        row["planner"] = min(plan_ms, max(total - est_ms, 0.0)) * 1e6
        row["robot_other"] = max(total - est_ms - plan_ms, 0.0) * 1e6
        tick = trial.step(ah if trial.on_road(HUMAN) else None, ar, keys=key_str, planner=info)
        t3 = clock()
        row["sumo_step_and_record"] = t3 - t2
        pending.append(tick)  # the writer's add: an append under a lock (its thread stores it later)
        t4 = clock()
        row["writer_hand_over"] = t4 - t3
        if db is not None and (len(pending) >= 5 or trial.done):  # the writer's batch: a second's ticks
            store(db, trial_id, pending)
            row["store"] = (clock() - t4) / len(pending)  # per tick of the batch
            pending = []
        else:
            row["store"] = None
        t4 = clock()
        data = w.frame_data(model, tick, spec.robot_goal, spec.road_length_m)
        t5 = clock()
        row["frame_data"] = t5 - t4
        est = w.estimate_data(protocol, info)
        t6 = clock()
        row["estimate_data"] = t6 - t5
        conn_w.send(m.Frame(1, data, 1.0, est, store_backlog=len(pending)))
        t7 = clock()
        row["pipe_send"] = t7 - t6
        msg = conn_s.recv()
        t8 = clock()
        row["pipe_recv"] = t8 - t7
        text = json.dumps({"type": "frame", **msg.data}, separators=(",", ":"))  # as starlette's send_json
        t9 = clock()
        row["json_participant"] = t9 - t8
        if msg.estimate is not None:
            json.dumps({"type": "frame", **msg.data, "estimate": msg.estimate}, separators=(",", ":"))
        t10 = clock()
        row["json_spectators"] = t10 - t9
        assert text
        for s, v in row.items():
            if v is not None:
                costs[s].append(v / 1e3)  # microseconds
    return k


def store(db, trial_id: int, ticks) -> None:
    """What the worker's writer thread does with a batch (server/runtime/worker.py, TickWriter)."""
    from server.db import queries

    with db.session() as s:
        queries.add_ticks(s, trial_id, ticks)


def database(tmp: str, protocol, n: int):
    """A migrated SQLite database with a study and `n` started trials to store ticks into."""
    from server.db import Database, queries

    db = Database(f"sqlite:///{tmp}/tick_path.sqlite")
    db.upgrade()
    ids = []
    with db.session() as s:
        study = queries.create_study(s, protocol, seed=7)
        for _ in range(n):
            p = queries.create_participant(s, study)
            ids.append(queries.start_trial(s, p, queries.schedule_of(p)[0], planner_mode=protocol.planner.mode,
                                           world="sumo").id)
    return db, ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--road", type=float, default=400.0)
    ap.add_argument("--keys", default="none", choices=["none", "toggle"])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    protocol = bench_protocol(args.road)
    model = TaskModel.from_protocol(protocol)
    world = make_world("sumo", model, protocol)
    conn_s, conn_w = mp.Pipe()
    costs: dict[str, list[float]] = {s: [] for s in STAGES}
    ticks = 0
    specs = []
    i = 0
    while len(specs) < args.trials:  # practice trials: the bench's road, over the protocol's alphas
        spec = schedule_for(protocol, 7, f"tick-path-{i}")[0]
        specs.append(spec)
        i += 1
    tmp = tempfile.mkdtemp(prefix="tick-path-")
    db, trial_ids = database(tmp, protocol, len(specs))
    t_wall = time.perf_counter()
    cpu0 = time.process_time()
    for spec, trial_id in zip(specs, trial_ids, strict=True):
        ticks += drive(protocol, spec, world, conn_w, conn_s, args.keys == "toggle", costs, db, trial_id)
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - t_wall
    world.close()
    db.dispose()
    shutil.rmtree(tmp, ignore_errors=True)
    rows = []
    for s in STAGES:
        a = np.array(costs[s])
        rows.append({"stage": s, "mean_us": float(a.mean()), "p50_us": float(np.percentile(a, 50)),
                     "p99_us": float(np.percentile(a, 99))})
    total = sum(r["mean_us"] for r in rows)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} logical cores; load "
          f"{os.getloadavg()[0]:.2f}; {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {len(specs)} drives, "
          f"{ticks} ticks, keys {args.keys}; process CPU {1e3 * cpu / ticks:.2f} ms per tick ({wall:.1f} s wall)")
    print("| stage | mean [us] | p50 [us] | p99 [us] | share |")
    print("|---|---|---|---|---|")
    for r in rows:
        if r["stage"] == "store":  # per tick, its share of the batch stored every 5 ticks
            r["mean_us"] = float(np.array(costs["store"]).mean())
        print(f"| {r['stage']} | {r['mean_us']:.0f} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | "
              f"{100 * r['mean_us'] / total:.0f} % |")
    print(f"| all stages | {total:.0f} | | | |")
    if args.json:
        args.json.write_text(json.dumps({"ticks": ticks, "cpu_ms_per_tick": 1e3 * cpu / ticks, "stages": rows},
                                        indent=1))


if __name__ == "__main__":
    main()
