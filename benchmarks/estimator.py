"""The online estimate of the human's selfishness: its cost per tick beside the robot's planner, and
how well it finds simulated humans' alpha_H (docs/benchmarks.md, docs/task_model.md).

    python benchmarks/estimator.py            # 6 drives per alpha_H in {0.1, 0.5, 0.9}, reflex off and on
    python benchmarks/estimator.py --quick    # 2 drives per alpha_H, for a smoke run

Each drive is a closed-loop trial on the kinematic world as the virtual study plays it
(server/bots/virtual.py, `play_trial`): the collaborative driver model with its own alpha_H (delay
0.3 s) against the robot of the paper's protocol (exact planner, safety layer, estimator on), on the
200 m road, robot alphas cycling through the paper's six. Per robot tick it reads the planner's and
the estimator's wall time from the tick's record, and the estimate at 5 s. The process is pinned to
one core; CPU time of the whole run is printed beside the wall time.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from server.bots.drivers import make_driver  # noqa: E402
from server.bots.virtual import play_trial  # noqa: E402
from server.planning import make_robot  # noqa: E402
from server.sim.model import TaskModel  # noqa: E402
from server.sim.world import KinematicWorld  # noqa: E402
from study_protocol import load_protocol  # noqa: E402
from study_protocol.schedule import draw_trial  # noqa: E402
from study_protocol.schema import Condition  # noqa: E402

TRUTHS = (0.1, 0.5, 0.9)
AT_S = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drives", type=int, default=6, help="drives per alpha_H and reflex setting")
    ap.add_argument("--quick", action="store_true", help="2 drives per alpha_H")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()
    drives = 2 if args.quick else args.drives
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    protocol = load_protocol()
    model = TaskModel.from_protocol(protocol)
    alphas = protocol.conditions.alphas
    print(f"# {datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.2f}")
    print(f"# estimator: grid {len(protocol.estimator.grid)} values, beta {protocol.estimator.beta:g}, update every "
          f"{protocol.estimator.update_every_ticks or protocol.sim_steps_per_planner_step} ticks")
    planner_ms, est_ms, est_update_ms = [], [], []
    start_wall, start_cpu = time.perf_counter(), time.process_time()
    table = {}
    for reflex in (False, True):
        rng = np.random.default_rng(args.seed)
        for truth in TRUTHS:
            means = []
            for i in range(drives):
                cond = Condition(road_length_m=200.0, alpha=alphas[i % len(alphas)])
                spec = draw_trial(protocol, rng, i, False, cond)
                human = make_driver("collaborative", protocol, task_model=model, selfishness=truth, reflex=reflex)
                robot = make_robot(protocol, spec.alpha, model=model)
                _, ticks = play_trial(protocol, model, spec, KinematicWorld(model), human, robot)
                for k in ticks:
                    info = k.planner
                    if not info or info.get("estimator_ms") is None:
                        continue
                    if info.get("mode") != "drive-on":
                        planner_ms.append(info["elapsed_ms"])
                    est_ms.append(info["estimator_ms"])
                    if info["estimate_updated"]:
                        est_update_ms.append(info["estimator_ms"])
                at = next(k for k in ticks if k.t >= AT_S - 1e-9 or k is ticks[-1])
                means.append(at.planner["estimate_mean"] if at.planner else float("nan"))
            table[(reflex, truth)] = np.array(means)
    wall, cpu = time.perf_counter() - start_wall, time.process_time() - start_cpu

    def pct(a):
        a = np.asarray(a)
        return (f"p50 {np.percentile(a, 50):6.2f}  p99 {np.percentile(a, 99):6.2f}  mean {a.mean():6.2f}  "
                f"max {a.max():6.2f}")

    print(f"\nper robot tick [ms] ({len(est_ms)} ticks, {wall:.1f} s wall, {cpu:.1f} s CPU)")
    print(f"  planner (with the safety layer)  {pct(planner_ms)}")
    print(f"  estimator, every tick            {pct(est_ms)}")
    print(f"  estimator, updating ticks only   {pct(est_update_ms)}  ({len(est_update_ms)} ticks)")
    print(f"\nestimate E[alpha_H] at {AT_S:g} s ({drives} drives each): mean, share within 0.2 of the truth")
    for reflex in (False, True):
        for truth in TRUTHS:
            m = table[(reflex, truth)]
            print(f"  reflex {'on ' if reflex else 'off'} alpha_H {truth:.1f}: mean {np.nanmean(m):.2f}  "
                  f"within 0.2: {np.mean(np.abs(m - truth) <= 0.2):.0%}")


if __name__ == "__main__":
    main()
