"""Planner latency: `exact` and `paper` (no budget) side by side on the same reproducible states.

    python benchmarks/planner.py            # 200 states at horizon 6 (both modes), exact at horizon 8
    python benchmarks/planner.py --quick    # 20 states, for a smoke run

The states are the study's start situations and what follows them: the cars side by side or
offset along the road (robot offset uniform in +-10 m), the human at 10-20 m/s, the robot's speed
drawn as the protocol draws it, each car at its lane centre or part of the way toward its goal
lane, the six alphas in turn. The process is pinned to one core. Latency is wall time per planner
call; CPU time is reported beside it, since other work on a shared machine inflates wall time.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from server.planning import PlannerParams, plan  # noqa: E402
from server.sim.model import CarState  # noqa: E402
from study_protocol import load_protocol  # noqa: E402


def states(protocol, n: int, seed: int) -> list[tuple]:
    params = PlannerParams.from_protocol(protocol)
    m, s = params.model, protocol.start
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        human_lane = int(rng.integers(m.lanes))
        robot_lane = 1 - human_lane
        toward = m.lane_centre(robot_lane) - m.lane_centre(human_lane)
        hx = m.lane_centre(human_lane) + (rng.uniform(0, 0.75) * toward if rng.random() < 0.4 else 0.0)
        rx = m.lane_centre(robot_lane) - (rng.uniform(0, 0.75) * toward if rng.random() < 0.4 else 0.0)
        human = CarState(0.0, float(hx), float(rng.uniform(10.0, 20.0)))
        robot_v = float(np.clip(rng.normal(s.robot_speed_mean_mps, s.robot_speed_sd_mps),
                                s.robot_speed_min_mps, s.robot_speed_max_mps))
        robot = CarState(float(rng.uniform(-10.0, 10.0)), float(rx), robot_v)
        alpha = protocol.conditions.alphas[i % len(protocol.conditions.alphas)]
        out.append((human, robot, robot_lane, human_lane, alpha))  # goals: each the other's lane
    return out


def run(params: PlannerParams, cases: list[tuple], mode: str, horizon: int, label: str) -> dict:
    wall, cpu, nodes, values = [], [], [], []
    for i, case in enumerate(cases):
        w0, c0 = time.perf_counter(), time.thread_time()
        result = plan(params, *case, horizon=horizon, mode=mode, budget_s=None)
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - w0) * 1e3)
        nodes.append(result.nodes)
        values.append(result.value)
        if (i + 1) % 25 == 0:
            print(f"  {label}: {i + 1}/{len(cases)}", file=sys.stderr, flush=True)
    return {"label": label, "wall": np.array(wall), "cpu": np.array(cpu), "nodes": np.array(nodes),
            "values": np.array(values)}


def run_robot(protocol, cases: list[tuple], safety: str, label: str) -> dict:
    """The robot's whole decision (planner, then the safety layer: its check, and a re-plan over the
    safe first actions when the optimum is unsafe), as the live worker calls it every tick."""
    from server.planning.robot import PlannerRobot
    from server.sim.trial import Observation

    wall, cpu, nodes, values, overrides = [], [], [], [], 0
    for human, robot, human_goal, robot_goal, alpha in cases:
        ctl = PlannerRobot(protocol, alpha, safety_mode=safety, seed=0)
        obs = Observation(t=0.0, me=robot, other=human, my_goal=robot_goal, other_goal=human_goal,
                          road_length_m=200.0)
        w0, c0 = time.perf_counter(), time.thread_time()
        d = ctl.act(obs)
        cpu.append((time.thread_time() - c0) * 1e3)
        wall.append((time.perf_counter() - w0) * 1e3)
        nodes.append(d.info["nodes"])
        values.append(d.info["value"])
        overrides += bool(d.info.get("safety_override"))
    return {"label": label, "wall": np.array(wall), "cpu": np.array(cpu), "nodes": np.array(nodes),
            "values": np.array(values), "overrides": overrides}


def _row(r: dict) -> str:
    w, c, n = r["wall"], r["cpu"], r["nodes"]
    return (f"| {r['label']:<16} | {np.percentile(w, 50):8.2f} | {np.percentile(w, 99):8.2f} | {w.max():9.2f} "
            f"| {np.percentile(c, 50):8.2f} | {np.percentile(c, 99):8.2f} | {np.percentile(n, 50):8.0f} "
            f"| {np.percentile(n, 99):8.0f} | {n.max():8d} |")


def _machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return (f"{cpu}, {os.cpu_count()} logical cores (run pinned to one); Python {platform.python_version()}, "
            f"numpy {np.__version__}; load average at start {load}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2018)
    ap.add_argument("--horizon", type=int, default=6)
    ap.add_argument("--long-horizon", type=int, default=8, help="exact mode only")
    ap.add_argument("--no-paper", action="store_true", help="skip the (slow) paper mode")
    ap.add_argument("--quick", action="store_true", help="20 states")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    protocol = load_protocol()
    params = PlannerParams.from_protocol(protocol)
    cases = states(protocol, 20 if args.quick else args.states, args.seed)
    plan(params, *cases[0], horizon=args.horizon)  # warm up imports and caches

    print(f"Planner benchmark, {datetime.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}")
    print(f"Machine: {_machine()}")
    print(f"Command: python benchmarks/planner.py{' --quick' if args.quick else ''} "
          f"({len(cases)} states, seed {args.seed})")
    runs = [run(params, cases, "exact", args.horizon, f"exact N={args.horizon}")]
    if not args.no_paper:
        runs.append(run(params, cases, "paper", args.horizon, f"paper N={args.horizon}"))
    runs.append(run(params, cases, "exact", args.long_horizon, f"exact N={args.long_horizon}"))
    layers = [run_robot(protocol, cases, s, f"robot {s} N={args.horizon}") for s in ("none", "one-step", "viable")]
    runs += layers
    print()
    print("| mode             | p50 [ms] | p99 [ms] |  max [ms] | cpu p50  | cpu p99  "
          "| nodes 50 | nodes 99 | nodes mx |")
    print("| ---------------- | -------- | -------- | --------- | -------- | -------- "
          "| -------- | -------- | -------- |")
    for r in runs:
        print(_row(r))
    if not args.no_paper:
        diff = np.abs(runs[0]["values"] - runs[1]["values"])
        print(f"\nexact and paper values agree on {int((diff <= 1e-9).sum())}/{len(cases)} states "
              f"(largest difference {diff.max():.1e})")
        within = int((runs[1]["wall"] <= params.budget_s * 1e3).sum())
        print(f"paper mode finished within the protocol's budget ({params.budget_s:g} s) on {within}/{len(cases)} "
              "states; with the budget, the others return the best plan found so far, unproven")
    for r in layers[1:]:
        print(f"{r['label']}: the layer overrode the optimum on {r['overrides']}/{len(cases)} states")
    print("nodes: exact counts joint node pairs generated plus greedy completions evaluated; "
          "paper counts joint nodes expanded")


if __name__ == "__main__":
    main()
