"""The seven adversarial humans of server/bots/adversaries.py against the robot, as a standing
benchmark of the safety layer and the rules of responsibility (docs/fidelity.md).

    python benchmarks/adversaries.py                      # 21 participants' schedules per adversary
    python benchmarks/adversaries.py --participants 3     # a smoke run
    python benchmarks/adversaries.py --safety none        # the planner as published

Each adversary drives the human car through `--participants` schedules of the paper's protocol (18
analysed trials each, drawn as for a person; practice left out) on the kinematic world. Per adversary
it counts collisions, who caused them (server/sim/attribution.py: `robot` and `both` are
robot-caused), the collisions the robot could have avoided from the danger's onset without breaking a
rule (server/runtime/headless.py, `robot_could_avoid`: the human reacting as its script would; and
server/sim/attribution.py, `avoidable`: the human on its actual path), the trials in which the robot
broke any rule toward the human, collision or not (`rule_breaches`), and the trials in which the
layer's proper response acted (`safety_response`).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402


def _participant(args: tuple[str, str, int, int]) -> list[dict]:
    from server.bots.adversaries import Adversary
    from server.planning.robot import PlannerRobot
    from server.runtime.headless import robot_could_avoid, run_trial_with_snapshots
    from server.sim.attribution import avoidable, rule_breaches
    from server.sim.model import TaskModel
    from server.sim.world import KinematicWorld
    from study_protocol import load_protocol
    from study_protocol.schedule import schedule_for

    name, safety, seed, number = args
    protocol = load_protocol()
    model = TaskModel.from_protocol(protocol)
    rho = protocol.responsibility.response_time_s
    world = KinematicWorld(model)
    out = []
    for spec in schedule_for(protocol, seed, f"adversary-{number}"):
        if spec.practice:
            continue
        robot = PlannerRobot(protocol, spec.alpha, safety_mode=safety)
        result, ticks, snaps = run_trial_with_snapshots(protocol, spec, world, Adversary(name, model), robot)
        responses = [t.planner.get("safety_response") for t in ticks if t.planner]
        out.append({"alpha": spec.alpha, "collision": result.collision, "cause": result.collision_cause,
                    "avoidable_path": bool(result.collision and avoidable(model, ticks, "robot", rho)),
                    "avoidable": bool(result.collision and robot_could_avoid(model, spec, ticks, snaps, rho,
                                                                           protocol.trial.time_cap_s)),
                    "robot_breaches": sum(b.car == "robot" for b in rule_breaches(model, ticks, rho)),
                    "robot_success": result.robot.success, "responses": sum(r is not None for r in responses)})
    return out


def summarise(trials: list[dict]) -> dict:
    n = len(trials)
    causes = Counter(t["cause"] for t in trials if t["collision"])
    robot_caused = causes["robot"] + causes["both"]
    return {"trials": n, "collisions": sum(t["collision"] for t in trials), "causes": dict(causes),
            "robot_caused": robot_caused,
            "avoidable_by_robot": sum(t["avoidable"] for t in trials),
            "avoidable_on_actual_path": sum(t["avoidable_path"] for t in trials),
            "trials_robot_broke_a_rule": sum(t["robot_breaches"] > 0 for t in trials),
            "trials_with_response": sum(t["responses"] > 0 for t in trials),
            "robot_failure_pct": 100.0 * sum(not t["robot_success"] for t in trials) / max(n, 1)}


def main() -> None:
    from server.bots.adversaries import ADVERSARIES

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--participants", type=int, default=21)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--safety", default="viable", choices=["viable", "one-step", "none"])
    ap.add_argument("--only", default=None, help="comma-separated adversaries (default: all seven)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()
    names = args.only.split(",") if args.only else list(ADVERSARIES)
    started = time.time()
    results = {}
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        for name in names:
            jobs = [(name, args.safety, args.seed * 1000 + i, i) for i in range(args.participants)]
            trials = [t for chunk in pool.map(_participant, jobs) for t in chunk]
            results[name] = summarise(trials)
            print(f"{name}: {json.dumps(results[name])}", flush=True)
    print("\n| adversary | trials | collisions | robot-caused | robot could have avoided (human reacting) | "
          "(human on its actual path) | trials the robot broke a rule | trials with a proper response | "
          "robot failure |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name, s in results.items():
        print(f"| {name} | {s['trials']} | {s['collisions']} | {s['robot_caused']} | {s['avoidable_by_robot']} | "
              f"{s['avoidable_on_actual_path']} | {s['trials_robot_broke_a_rule']} | {s['trials_with_response']} | "
              f"{s['robot_failure_pct']:.1f} % |")
    meta = {"date": datetime.date.today().isoformat(), "machine": platform.platform(),
            "python": platform.python_version(), "seconds": round(time.time() - started, 1),
            "safety": args.safety, "participants": args.participants, "seed": args.seed}
    print(f"\n{json.dumps(meta)}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
