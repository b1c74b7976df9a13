"""The study measured against the paper: simulated participants x the paper's schedule, per human
model, reflex, stress and safety layer, on the kinematic world (and SUMO for chosen runs).

    python benchmarks/fidelity.py                          # the whole grid of docs/fidelity.md
    python benchmarks/fidelity.py --quick                  # 3 participants per run, a smoke run
    python benchmarks/fidelity.py --only gap --world sumo  # one model on SUMO

Each run plays `--participants` simulated participants (21, the paper's study size) through the
paper's protocol (18 analysed trials each, drawn by the schedule as for a person; practice trials
are played and left out), with the robot of `server/planning/robot.py` under the given safety layer
(`planner.safety`) and the human driven by a model of `server/bots/drivers.py`. Per alpha it counts
collisions and who caused them (`server/sim/attribution.py`), robot and human failures (a collision
is a failure for both), merge times with their standard error (successful agents only) and the
robot's lateral reversals per trial (a turn the other way than its previous turn). Results go to
`--out` (JSON) and are printed as Markdown tables.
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
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402

# The paper's failure rates (Table I of the paper), per alpha 0, 0.2, ..., 1 [%].
PAPER_HV = (15.2, 10.3, 7.5, 4.3, 9.5, 8.3)
PAPER_AV = (52.2, 10.3, 7.5, 2.1, 6.3, 6.7)
MODELS = ("keep", "merge", "gap", "selfish", "collaborative")


@dataclass(frozen=True)
class Run:
    model: str
    reflex: bool
    safety: str = "viable"
    world: str = "kinematic"
    delay_s: float | None = None  # None: the model's default
    noise: float = 0.0
    params: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        stress = []
        if self.delay_s is not None:
            stress.append(f"delay {self.delay_s:g} s")
        if self.noise:
            stress.append(f"noise {self.noise:g}")
        return (f"{self.model}, reflex {'on' if self.reflex else 'off'}, safety {self.safety}, {self.world}"
                + (f", {', '.join(stress)}" if stress else ""))


SETS = ("models", "layers", "stress", "stress-noreflex", "sumo")


def grid(sets: tuple[str, ...] = SETS) -> list[Run]:
    runs = []
    if "models" in sets:  # every human model, reflex on and off, under the chosen layer
        runs += [Run(m, r) for m in MODELS for r in (True, False)]
    if "layers" in sets:  # the layers side by side, on a cooperative and on a passive human
        for safety in ("none", "one-step"):
            runs += [Run("gap", True, safety), Run("keep", False, safety)]
    if "stress" in sets:  # a slow human (0.7 s reaction) and a noisy one (5 % random actions)
        for safety in ("viable", "one-step"):
            runs += [Run("gap", True, safety, delay_s=0.7), Run("gap", True, safety, noise=0.05),
                     Run("collaborative", True, safety, delay_s=0.7),
                     Run("collaborative", True, safety, noise=0.05)]
    if "stress-noreflex" in sets:  # the same stress on humans without the reflex
        for safety in ("viable", "one-step"):
            runs += [Run(m, False, safety, delay_s=0.7) for m in ("gap", "collaborative")]
            runs += [Run(m, False, safety, noise=0.05) for m in ("gap", "collaborative")]
    if "sumo" in sets:
        runs += [Run("keep", False, world="sumo"), Run("gap", True, world="sumo")]
    return runs


def _participant(args: tuple[Run, int, int]) -> list[dict]:
    from server.bots.calibrate import lateral_reversals
    from server.bots.drivers import make_driver
    from server.bots.virtual import play_trial
    from server.planning.robot import PlannerRobot
    from server.runtime.headless import robot_could_avoid
    from server.sim.attribution import rule_breaches
    from server.sim.model import TaskModel
    from server.sim.worlds import make_world
    from study_protocol import load_protocol
    from study_protocol.schedule import schedule_for

    run, seed, number = args
    protocol = load_protocol()
    rho = protocol.responsibility.response_time_s
    model = TaskModel.from_protocol(protocol)
    params = dict(run.params, reflex=run.reflex)
    if run.delay_s is not None:
        params["delay_s"] = run.delay_s
    if run.noise:
        params["noise"] = run.noise
    out = []
    with make_world(run.world, model, protocol) as world:
        for spec in schedule_for(protocol, seed, f"fidelity-{number}"):
            if spec.practice:
                continue
            human = make_driver(run.model, protocol, **params)
            robot = PlannerRobot(protocol, spec.alpha, safety_mode=run.safety)
            snaps: dict = {}
            result, ticks = play_trial(protocol, model, spec, world, human, robot, snapshots=snaps)
            layer = [t.planner for t in ticks if t.planner and t.planner.get("safety_override") is not None]
            out.append({
                "alpha": spec.alpha, "road": spec.road_length_m, "collision": result.collision,
                "cause": result.collision_cause, "outcome": result.outcome,
                "robot_success": result.robot.success, "human_success": result.human.success,
                "robot_merge_s": result.robot.merge_time_s, "human_merge_s": result.human.merge_time_s,
                "reversals": lateral_reversals(ticks), "calls": len(layer),
                "overrides": sum(bool(p["safety_override"]) for p in layer),
                "responses": sum(p.get("safety_response") is not None for p in layer),
                "robot_breaches": sum(b.car == "robot" for b in rule_breaches(model, ticks, rho)),
                "avoidable": bool(result.collision and robot_could_avoid(model, spec, ticks, snaps, rho,
                                                                           protocol.trial.time_cap_s)),
            })
    return out


def _mean_se(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else None


def summarise(trials: list[dict]) -> dict:
    by_alpha: dict[float, list[dict]] = defaultdict(list)
    for t in trials:
        by_alpha[t["alpha"]].append(t)
    rows = {}
    for alpha in sorted(by_alpha):
        ts = by_alpha[alpha]
        n = len(ts)
        rm, rse = _mean_se([t["robot_merge_s"] for t in ts if t["robot_merge_s"] is not None])
        hm, hse = _mean_se([t["human_merge_s"] for t in ts if t["human_merge_s"] is not None])
        rows[f"{alpha:g}"] = {
            "trials": n,
            "collisions": sum(t["collision"] for t in ts),
            "robot_caused": sum(t["cause"] == "robot" for t in ts),
            "human_caused": sum(t["cause"] == "human" for t in ts),
            "both_caused": sum(t["cause"] == "both" for t in ts),
            "robot_fail_pct": 100.0 * sum(not t["robot_success"] for t in ts) / n,
            "human_fail_pct": 100.0 * sum(not t["human_success"] for t in ts) / n,
            "robot_merge_s": rm, "robot_merge_se": rse, "human_merge_s": hm, "human_merge_se": hse,
            "reversals": float(np.mean([t["reversals"] for t in ts])),
        }
    calls = sum(t["calls"] for t in trials)
    return {
        "trials": len(trials), "per_alpha": rows,
        "collision_pct": 100.0 * sum(t["collision"] for t in trials) / max(len(trials), 1),
        "robot_caused_pct": 100.0 * sum(t["cause"] in ("robot", "both") for t in trials) / max(len(trials), 1),
        "override_pct": 100.0 * sum(t["overrides"] for t in trials) / calls if calls else None,
        "robot_merge_kept_pct": 100.0 * sum(t["robot_merge_s"] is not None for t in trials) / max(len(trials), 1),
        "response_pct": 100.0 * sum(t.get("responses", 0) for t in trials) / calls if calls else None,
        "avoidable_by_robot": sum(t.get("avoidable", False) for t in trials),
        "trials_robot_broke_a_rule": sum(t.get("robot_breaches", 0) > 0 for t in trials),
    }


def _fmt(x, digits=1) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def markdown(name: str, s: dict) -> str:
    lines = [f"#### {name}", "",
             f"{s['trials']} trials; collisions {s['collision_pct']:.1f} %, "
             f"robot-caused {s['robot_caused_pct']:.1f} %; "
             f"layer overrides {_fmt(s['override_pct'])} % of planner calls; robot merge time kept for "
             f"{s['robot_merge_kept_pct']:.1f} % of trials; proper responses in {_fmt(s.get('response_pct'))} % "
             f"of planner calls; collisions the robot could have avoided: {s.get('avoidable_by_robot')}; trials "
             f"in which the robot broke a rule toward the human: {s.get('trials_robot_broke_a_rule')}", "",
             "| alpha | trials | collisions (robot / human / both caused) | robot fail % (paper) | "
             "human fail % (paper) | robot merge s (SE) | human merge s (SE) | reversals / trial |",
             "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for i, (alpha, r) in enumerate(s["per_alpha"].items()):
        paper_av = f" ({PAPER_AV[i]:g})" if i < len(PAPER_AV) else ""
        paper_hv = f" ({PAPER_HV[i]:g})" if i < len(PAPER_HV) else ""
        lines.append(
            f"| {alpha} | {r['trials']} | {r['collisions']} "
            f"({r['robot_caused']} / {r['human_caused']} / {r['both_caused']}) | "
            f"{r['robot_fail_pct']:.1f}{paper_av} | {r['human_fail_pct']:.1f}{paper_hv} | "
            f"{_fmt(r['robot_merge_s'], 2)} ({_fmt(r['robot_merge_se'], 2)}) | "
            f"{_fmt(r['human_merge_s'], 2)} ({_fmt(r['human_merge_se'], 2)}) | {r['reversals']:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=21)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--quick", action="store_true", help="3 participants per run")
    ap.add_argument("--only", help="only runs of this human model")
    ap.add_argument("--set", action="append", choices=SETS, help="only these sets of runs (repeatable)")
    ap.add_argument("--world", choices=("kinematic", "sumo"), help="only runs on this world")
    ap.add_argument("--out", default="fidelity.json")
    args = ap.parse_args()
    n = 3 if args.quick else args.participants
    runs = [r for r in grid(tuple(args.set or SETS))
            if (args.only in (None, r.model)) and (args.world in (None, r.world))]
    results = []
    meta = {"date": datetime.date.today().isoformat(), "machine": f"{platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores", "python": platform.python_version(), "participants": n,
            "seed": args.seed, "command": "python benchmarks/fidelity.py " + " ".join(sys.argv[1:])}
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.jobs) as pool:
        for run in runs:
            start = time.perf_counter()
            chunks = pool.map(_participant, [(run, args.seed, i) for i in range(n)], chunksize=1)
            trials = [t for c in chunks for t in c]
            s = summarise(trials)
            s.update(name=run.name, run=run.__dict__, seconds=round(time.perf_counter() - start, 1))
            results.append(s)
            print(markdown(run.name, s), flush=True)
            with open(args.out, "w") as f:  # after every run: a long grid keeps what it measured
                json.dump({"meta": meta, "runs": results}, f, indent=1)


if __name__ == "__main__":
    main()
