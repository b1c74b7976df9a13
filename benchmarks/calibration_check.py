"""A population's simulated participants beside the paper, on seeds of their own: what a fit used
(the failure rates per alpha) and what it did not (merge times, the robot's lateral reversals, the
paper's tests on merge times). For docs/fidelity.md, "A population fitted to the paper".

    python benchmarks/calibration_check.py --population study_protocol/populations/paper.toml \\
        --seeds 101,102,103 --participants 21 --out calibration-check.json

Each seed is a study of `--participants` simulated participants (the paper's 21) through the paper's
protocol on the kinematic world, as `merge-study calibrate` simulates them (server/bots/calibrate.py,
`Simulator`). Per alpha: human and robot failure with their binomial SE, over all seeds and per seed;
merge times (successful agents) with their SE; the robot's reversals per trial. The paper's tests, at
trial level as the paper ran them: one-way ANOVA of the robot's merge time over alpha, and Student's
t-test of the human's merge time at alpha 0.6 against 1. The Q1/Q2 answers are not simulated from
people (the response model answers them) and are left out.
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

import numpy as np  # noqa: E402

PAPER_HV = (15.2, 10.3, 7.5, 4.3, 9.5, 8.3)  # Table I of the paper [%], alpha 0, 0.2, ..., 1
PAPER_AV = (52.2, 10.3, 7.5, 2.1, 6.3, 6.7)
ALPHAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def main() -> None:
    from scipy import stats

    from server.bots.calibrate import Simulator, figure
    from server.bots.population import load_population
    from study_protocol import load_protocol

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", required=True)
    ap.add_argument("--seeds", default="101,102,103")
    ap.add_argument("--participants", type=int, default=21)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default="calibration-check.json")
    args = ap.parse_args()
    seeds = [int(x) for x in args.seeds.split(",")]
    pop = load_population(args.population)
    start = time.perf_counter()
    with Simulator(load_protocol(), participants=args.participants, seeds=seeds, jobs=args.jobs) as sim:
        rows = sim.run(pop)
    per_alpha = {}
    for i, a in enumerate(ALPHAS):
        hv, n, hv_se = figure(rows, "human_failure", a)
        av, _, av_se = figure(rows, "robot_failure", a)
        hm, hn, hm_se = figure(rows, "human_merge_s", a)
        rm, rn, rm_se = figure(rows, "robot_merge_s", a)
        by_seed = {s: [100 * figure([r for r in rows if r["seed"] == s], m, a)[0]
                       for m in ("human_failure", "robot_failure")] for s in seeds}
        per_alpha[f"{a:g}"] = {
            "trials": n, "human_failure_pct": 100 * hv, "human_failure_se": 100 * hv_se, "paper_hv_pct": PAPER_HV[i],
            "robot_failure_pct": 100 * av, "robot_failure_se": 100 * av_se, "paper_av_pct": PAPER_AV[i],
            "hv_minus_paper_pp": 100 * hv - PAPER_HV[i], "av_minus_paper_pp": 100 * av - PAPER_AV[i],
            "by_seed": by_seed, "human_merge_s": hm, "human_merge_se": hm_se, "robot_merge_s": rm,
            "robot_merge_se": rm_se,
            "robot_reversals": float(np.mean([r["robot_reversals"] for r in rows if r["alpha"] == a])),
        }
    robot = [[r["robot_merge_s"] for r in rows if r["alpha"] == a and r["robot_merge_s"] is not None] for a in ALPHAS]
    f = stats.f_oneway(*robot)
    human = {a: [r["human_merge_s"] for r in rows if r["alpha"] == a and r["human_merge_s"] is not None]
             for a in (0.6, 1.0)}
    t = stats.ttest_ind(human[0.6], human[1.0])
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    out = {"meta": {"date": datetime.date.today().isoformat(), "machine": machine, "population": args.population,
                    "population_hash": pop.hash,
                    "seeds": seeds, "participants": args.participants, "trials": len(rows),
                    "seconds": round(time.perf_counter() - start, 1),
                    "command": "python benchmarks/calibration_check.py " + " ".join(sys.argv[1:])},
           "per_alpha": per_alpha,
           "robot_merge_anova": {"F": float(f.statistic), "df": [len(ALPHAS) - 1, sum(map(len, robot)) - len(ALPHAS)],
                                 "p": float(f.pvalue), "paper": "F(5, 302) = 20.96, p < 0.0001"},
           "human_merge_ttest_06_vs_1": {"t": float(t.statistic), "p": float(t.pvalue),
                                         "mean_06": float(np.mean(human[0.6])), "mean_1": float(np.mean(human[1.0])),
                                         "paper": "lower at .6R, p < 0.05"}}
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print("| alpha | trials | HV fail % (SE) | paper | diff pp | AV fail % (SE) | paper | diff pp | HV merge s (SE) | "
          "AV merge s (SE) | reversals / trial |")
    print("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for a, r in per_alpha.items():
        print(f"| {a} | {r['trials']} | {r['human_failure_pct']:.1f} ({r['human_failure_se']:.1f}) | "
              f"{r['paper_hv_pct']} | {r['hv_minus_paper_pp']:+.1f} | {r['robot_failure_pct']:.1f} "
              f"({r['robot_failure_se']:.1f}) | {r['paper_av_pct']} | {r['av_minus_paper_pp']:+.1f} | "
              f"{r['human_merge_s']:.2f} ({r['human_merge_se']:.2f}) | {r['robot_merge_s']:.2f} "
              f"({r['robot_merge_se']:.2f}) | {r['robot_reversals']:.1f} |")
    a = out["robot_merge_anova"]
    print(f"robot merge time over alpha: F({a['df'][0]}, {a['df'][1]}) = {a['F']:.2f}, p = {a['p']:.2g} "
          f"(paper: {a['paper']})")
    tt = out["human_merge_ttest_06_vs_1"]
    print(f"human merge time .6R {tt['mean_06']:.2f} s vs 1R {tt['mean_1']:.2f} s: t = {tt['t']:.2f}, "
          f"p = {tt['p']:.2g} (paper: {tt['paper']})")


if __name__ == "__main__":
    main()
