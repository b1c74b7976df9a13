"""How long `merge-study power` takes: the pool's virtual study, its export, and the replicates.

    python benchmarks/power.py [--sizes 10,21,40] [--replicates 200] [--population FILE] [--jobs 2]
                               [--world kinematic] [--json out.json]

Runs the command's parts as it runs them (server/cli/power_cmd.py): a virtual study of a pool of
twice the largest size (the paper's protocol, participants drawn from the population, default
study_protocol/populations/example.toml), its export and analysed trials, then analysis/power.py's
replicates; prints each part's wall time and the smallest N reaching 80 % per test.
Target (issue 26): N = 10, 21, 40 with 200 replicates in under 20 minutes on 2 cores, kinematic world.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.exclusions import apply_exclusions  # noqa: E402
from analysis.load import load_export  # noqa: E402
from analysis.power import power  # noqa: E402
from server.bots.population import load_population  # noqa: E402
from server.bots.virtual import run_virtual_study  # noqa: E402
from server.db.export import export  # noqa: E402
from study_protocol import load_protocol  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="10,21,40")
    ap.add_argument("--replicates", type=int, default=200)
    ap.add_argument("--population", type=Path, default=ROOT / "study_protocol" / "populations" / "example.toml")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--world", default="kinematic")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    sizes = sorted({int(x) for x in args.sizes.split(",")})
    protocol, pop = load_protocol(), load_population(args.population)
    row: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} logical cores",
                 "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "sizes": sizes,
                 "replicates": args.replicates, "population": pop.name, "world": args.world, "jobs": args.jobs,
                 "load_avg_at_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/pool.sqlite"
        t0 = time.perf_counter()
        run = run_virtual_study(url, protocol, participants=2 * max(sizes), population=pop, world=args.world,
                                seed=args.seed, jobs=args.jobs)
        t1 = time.perf_counter()
        export(url, Path(tmp) / "export")
        trials = apply_exclusions(load_export(Path(tmp) / "export"), protocol, include_simulated=True).trials
        t2 = time.perf_counter()
        result = power(protocol, trials, sizes, replicates=args.replicates, seed=args.seed, jobs=args.jobs)
        t3 = time.perf_counter()
    row.update(pool_participants=len(run.participant_ids), pool_trials=run.trials, pool_s=round(t1 - t0, 1),
               export_s=round(t2 - t1, 1), replicates_s=round(t3 - t2, 1), total_s=round(t3 - t0, 1),
               power={k: {str(n): round(v[n]["power"], 3) for n in sizes} for k, v in result.tests.items()},
               smallest_n={k: result.smallest_n(k) for k in result.tests})
    print(json.dumps(row, indent=1))
    if args.json:
        args.json.write_text(json.dumps(row, indent=1))


if __name__ == "__main__":
    main()
