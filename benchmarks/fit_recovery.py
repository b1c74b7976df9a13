"""Recovery of known parameters by the per-participant fit (server/bots/fit.py): simulated
participants with known alpha_H, reaction delay and noise drive the paper's schedule (kinematic world,
reflex on), and are fitted from their drives alone. Reports the share whose fitted alpha_H is within
0.15 and delay within 0.15 s, and the errors. For docs/fidelity.md.

    python benchmarks/fit_recovery.py --participants 30 --out fit-recovery.json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import numpy as np  # noqa: E402

KNOWN = {"name": "known", "model": [{"name": "collaborative", "params": {
    "selfishness": {"dist": "uniform", "low": 0.0, "high": 1.0},
    "delay_s": {"dist": "uniform", "low": 0.1, "high": 0.9},
    "noise": {"dist": "uniform", "low": 0.0, "high": 0.08}}}]}


def one(k: int) -> dict:
    from server.bots.drivers import make_driver
    from server.bots.fit import fit_participant, track_of_ticks
    from server.bots.population import parse_population
    from server.bots.virtual import play_trial
    from server.planning import make_robot
    from server.sim.model import TaskModel
    from server.sim.worlds import make_world
    from study_protocol import load_protocol
    from study_protocol.schedule import schedule_for

    protocol = load_protocol()
    model = TaskModel.from_protocol(protocol)
    _, params = parse_population(KNOWN).draw(2026, k)
    params = {n: params[n] for n in ("selfishness", "delay_s", "noise")}
    tracks = []
    with make_world("kinematic", model, protocol) as world:
        for spec in schedule_for(protocol, 31, f"recovery-{k}"):
            human = make_driver("collaborative", protocol, task_model=model, reflex=True, **params)
            _, ticks = play_trial(protocol, model, spec, world, human, make_robot(protocol, spec.alpha, model=model))
            tracks.append(track_of_ticks(ticks, spec.road_length_m, spec.human_goal, spec.robot_goal))
    start = time.process_time()
    fit = fit_participant(protocol, tracks, participant=str(k))
    return {"known": params, "fit": fit.as_dict(), "fit_cpu_s": time.process_time() - start}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--participants", type=int, default=30)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default="fit-recovery.json")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as ex:
        rows = list(ex.map(one, range(args.participants)))
    e = np.array([[abs(r["fit"][k] - r["known"][k]) for k in ("selfishness", "delay_s", "noise")] for r in rows])
    both = (e[:, 0] <= 0.15) & (e[:, 1] <= 0.15)
    summary = {"participants": len(rows), "within_both_pct": 100 * float(both.mean()),
               "alpha_within_0.15_pct": 100 * float((e[:, 0] <= 0.15).mean()),
               "delay_within_0.15_pct": 100 * float((e[:, 1] <= 0.15).mean()),
               "alpha_abs_error_median": float(np.median(e[:, 0])), "alpha_abs_error_max": float(e[:, 0].max()),
               "delay_abs_error_median": float(np.median(e[:, 1])), "noise_abs_error_median": float(np.median(e[:, 2])),
               "fit_cpu_s_median": float(np.median([r["fit_cpu_s"] for r in rows])),
               "matched_median": float(np.median([r["fit"]["matched"] for r in rows]))}
    meta = {"date": datetime.date.today().isoformat(), "machine": f"{platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores", "seconds": round(time.perf_counter() - t0, 1),
            "command": "python benchmarks/fit_recovery.py " + " ".join(sys.argv[1:])}
    with open(args.out, "w") as fh:
        json.dump({"meta": meta, "summary": summary, "participants": rows}, fh, indent=1)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
