"""Virtual-study throughput on Ray beside the local engine: trials per second with 1 and 2 Ray workers
(a local Ray of that many CPUs) and 1 and 2 local jobs.

    python benchmarks/virtual_study_ray.py                    # 3 participants (57 trials) per worker, human `gap`
    python benchmarks/virtual_study_ray.py --worlds kinematic --per-worker 1   # a smoke run
    python benchmarks/virtual_study_ray.py --address HOST:6379 --workers 8      # against a running cluster

Each run is a whole `run_virtual_study` into a fresh SQLite database in a temporary folder, with the
engine named. Trials/s is all the run's trials over its wall time, the worker processes' start-up
included (for Ray: a fresh worker process per participant, `max_calls=1`), but not the set-up
around it, the column beside it: migrating and creating the participants, and for Ray starting and
shutting down the local Ray (`ray.init`, `ray.shutdown`), which a cluster's `ray start` pays once.
Store [s] is the main process's time storing the Ray tasks' shards (the price of tasks that reach
no database). Trials per worker CPU-second counts only the simulation's CPU time, which other work
on a shared machine does not change; the load average says how busy the machine was.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from server.bots.virtual import HumanSpec, run_virtual_study  # noqa: E402
from study_protocol import load_protocol  # noqa: E402


def one_run(engine: str, world: str, workers: int, participants: int, human: str, seed: int,
            address: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="merge-study-bench-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.sqlite'}"
        load_before = os.getloadavg()[0]
        start = time.perf_counter()
        result = run_virtual_study(url, load_protocol(), participants=participants, human=HumanSpec(human),
                                   world=world, seed=seed, jobs=workers, engine=engine,
                                   address=address if engine == "ray" else None)
        whole = time.perf_counter() - start
        return {"engine": engine, "world": world, "workers": result.jobs, "human": human,
                "participants": participants, "trials": result.trials, "seconds": round(result.seconds, 2),
                "setup_s": round(whole - result.seconds, 2),
                "trials_per_s": round(result.trials_per_s, 2),
                "trials_per_cpu_s": round(result.trials / result.cpu_seconds, 2),
                "store_s": round(result.store_seconds, 2) if engine == "ray" else None,
                "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-worker", type=int, default=3, help="participants per worker (default 3)")
    ap.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    ap.add_argument("--engines", default="local,ray")
    ap.add_argument("--human", default="gap", help="driver model of the simulated people (default gap)")
    ap.add_argument("--worlds", default="kinematic,sumo")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--address", default=None, help="a Ray cluster's address (default: a local Ray per run)")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON lines")
    args = ap.parse_args()
    per = max(1, args.per_worker)
    rows = []
    for world in args.worlds.split(","):
        for workers in [int(w) for w in args.workers.split(",")]:
            for engine in args.engines.split(","):
                rows.append(one_run(engine, world, workers, per * workers, args.human, args.seed, args.address))
                if args.json:
                    print(json.dumps(rows[-1]), flush=True)
    import ray

    print(f"\n{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, Ray {ray.__version__}, "
          f"human model `{args.human}`")
    print("| world | engine | workers | participants | trials | wall time [s] | set-up [s] | trials/s "
          "| store [s] | trials per worker CPU-s | load average before/after |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        store = "-" if r["store_s"] is None else f"{r['store_s']:.2f}"
        print(f"| {r['world']} | {r['engine']} | {r['workers']} | {r['participants']} | {r['trials']} | "
              f"{r['seconds']:.1f} | {r['setup_s']:.1f} | {r['trials_per_s']:.2f} | {store} | "
              f"{r['trials_per_cpu_s']:.2f} | "
              f"{r['load_before']:.1f} / {r['load_after']:.1f} |")


if __name__ == "__main__":
    main()
