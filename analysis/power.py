"""Power of the report's tests by simulation, before anyone is recruited.

Input: the analysed trials of a pool of participants (a virtual study of the protocol, its simulated
participants drawn from a population or driven by the `--human` models: `merge-study power`). For each
sample size N and each of R replicates, N participants are drawn from the pool, without replacement
while N is at most the pool's size (with replacement above it: a participant drawn twice counts as
two participants, each with its own trials; the command's default pool is twice the largest N, so
that no replicate reuses a participant: an identical participant twice is two perfectly correlated
sets of trials, which the report's trial-level tests take for independent ones and which inflates
their false positives, measured: 17 % instead of 5 % at N = 12 drawn with replacement from 12), and
the report's own pooled tests are run on their trials (`analysis.results.pooled_stats`, the code
behind stats.json);
the power of a test at N is the share of replicates in which it gave p < `level`, with a 95 %
Clopper-Pearson interval (statsmodels). What it powers is therefore what the report will compute.

`null=True` sets every effect to zero: within each replicate participant and road length, the robot's
alpha is shuffled among that participant's fixed-alpha trials, so that no test over alpha has an
effect to find; the share of p < level is then the tests' false-positive rate (about `level`).

Limits (said in the output): the pool is finite, so replicates of N near the pool's size share most
of their participants, and above it they reuse participants: the power there is optimistic; the
answers (Q1, Q2) are the response model's, not people's; and the figures hold for the simulated
humans, not for people, unless their population was fitted to people.
"""

from __future__ import annotations

import json
import math
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from analysis.results import PAPER_COMPARISON, pooled_stats
from study_protocol.schema import Protocol

TARGET = 0.8  # the power the smallest-N line reports


def resample(trials: pd.DataFrame, n: int, rng: np.random.Generator, *, null: bool = False) -> pd.DataFrame:
    """The trials of `n` participants drawn from those in `trials` (without replacement while `n` is at
    most their number, with it above), each draw a participant of its own (`participant_id` + `~j`);
    with `null`, each one's fixed alphas shuffled among its trials of the same road length."""
    pool = np.array(sorted(trials["participant_id"].unique()))
    if len(pool) == 0:
        raise ValueError("the pool has no analysed participant")
    by_pid = {pid: g for pid, g in trials.groupby("participant_id", sort=False)}
    parts = []
    for j, pid in enumerate(rng.choice(pool, size=int(n), replace=int(n) > len(pool))):
        g = by_pid[pid].copy()
        g["participant_id"] = f"{pid}~{j}"
        if null:
            fixed = g["adaptive_rule"].isna() if "adaptive_rule" in g.columns else pd.Series(True, index=g.index)
            for _, idx in g[fixed].groupby("road_length_m").groups.items():
                g.loc[idx, "alpha"] = rng.permutation(g.loc[idx, "alpha"].to_numpy())
        parts.append(g)
    return pd.concat(parts, ignore_index=True)


def replicate_p_values(protocol: Protocol, trials: pd.DataFrame, n: int, seed: int, *, null: bool = False,
                       compare: tuple[float, float] = PAPER_COMPARISON) -> dict[str, float | None]:
    """The p value of every pooled test of the report on one replicate (None: not computed there)."""
    rng = np.random.default_rng(seed)
    sample = resample(trials, n, rng, null=null)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # small replicates: statsmodels' convergence notes, scipy's on ties
        stats = pooled_stats(protocol, sample, compare=compare)
    out = {}
    for key, res in stats.items():
        if isinstance(res, dict) and "p" in res:
            p = res.get("p")
            out[key] = float(p) if p is not None and res.get("status", "ok") == "ok" and math.isfinite(p) else None
    return out


_POOL: tuple | None = None  # (protocol, trials, null, compare) of this process's replicates


def _set_pool(protocol: Protocol, trials: pd.DataFrame, null: bool, compare: tuple[float, float]) -> None:
    """Hand the pool to a process once (a worker's initializer, or this process), not with every replicate."""
    global _POOL
    _POOL = (protocol, trials, null, compare)


def _job(job: tuple[int, int]) -> tuple[int, dict]:
    n, seed = job
    protocol, trials, null, compare = _POOL
    return n, replicate_p_values(protocol, trials, n, seed, null=null, compare=compare)


@dataclass
class PowerResult:
    sizes: list[int]
    replicates: int
    level: float
    null: bool
    pool_participants: int
    # test key -> N -> {"power", "ci_low", "ci_high", "significant", "computed"}
    tests: dict[str, dict[int, dict]] = field(default_factory=dict)

    def smallest_n(self, key: str, target: float = TARGET) -> int | None:
        """The smallest size tried whose power reaches `target` (None: none of them)."""
        for n in self.sizes:
            if self.tests[key][n]["power"] >= target:
                return n
        return None

    def as_dict(self) -> dict:
        return {"sizes": self.sizes, "replicates": self.replicates, "level": self.level, "null": self.null,
                "pool_participants": self.pool_participants, "target": TARGET,
                "tests": {k: {str(n): v for n, v in per.items()} for k, per in self.tests.items()},
                "smallest_n": {k: self.smallest_n(k) for k in self.tests}}

    def table(self) -> pd.DataFrame:
        rows = [{"test": k, "n": n, **v} for k, per in self.tests.items() for n, v in per.items()]
        return pd.DataFrame(rows, columns=["test", "n", "power", "ci_low", "ci_high", "significant", "computed"])


def power(protocol: Protocol, trials: pd.DataFrame, sizes: list[int], *, replicates: int = 200, level: float = 0.05,
          seed: int = 0, null: bool = False, jobs: int = 1,
          compare: tuple[float, float] = PAPER_COMPARISON) -> PowerResult:
    """The power of every pooled test of the report at each size (see the module docstring). Replicate
    r of size N is seeded from (seed, N, r): the same call gives the same figures with any `jobs`."""
    from statsmodels.stats.proportion import proportion_confint

    sizes = sorted({int(n) for n in sizes})
    if not sizes or sizes[0] < 2:
        raise ValueError("sample sizes must be whole numbers of at least 2 participants")
    if replicates < 1:
        raise ValueError("replicates must be at least 1")
    if not 0.0 < level < 1.0:
        raise ValueError("the significance level must be in (0, 1)")
    pool = int(trials["participant_id"].nunique())
    if pool == 0:
        raise ValueError("the pool has no analysed participant")
    work = [(n, int(np.random.SeedSequence([int(seed), n, r]).generate_state(1)[0]))
            for n in sizes for r in range(replicates)]
    pool_args = (protocol, trials, null, compare)
    if jobs > 1:
        with ProcessPoolExecutor(jobs, initializer=_set_pool, initargs=pool_args) as ex:
            results = list(ex.map(_job, work, chunksize=max(1, len(work) // (8 * jobs))))
    else:
        _set_pool(*pool_args)
        results = [_job(job) for job in work]
    keys = sorted({k for _, ps in results for k in ps})
    out = PowerResult(sizes=sizes, replicates=replicates, level=level, null=null, pool_participants=pool)
    for key in keys:
        out.tests[key] = {}
        for n in sizes:
            ps = [res.get(key) for m, res in results if m == n]
            sig = sum(1 for p in ps if p is not None and p < level)
            lo, hi = proportion_confint(sig, replicates, alpha=0.05, method="beta")
            out.tests[key][n] = {"power": sig / replicates, "ci_low": float(lo), "ci_high": float(hi),
                                 "significant": sig, "computed": sum(p is not None for p in ps)}
    return out


def plot(result: PowerResult, path: Path) -> Path:
    """Power against N per test (with the 95 % intervals) and the target line, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=110)
    for key, per in result.tests.items():
        y = [per[n]["power"] for n in result.sizes]
        lo = [per[n]["power"] - per[n]["ci_low"] for n in result.sizes]
        hi = [per[n]["ci_high"] - per[n]["power"] for n in result.sizes]
        ax.errorbar(result.sizes, y, yerr=[lo, hi], marker="o", capsize=3, label=key)
    ax.axhline(result.level if result.null else TARGET, color="grey", linestyle="--", linewidth=1)
    ax.set_xlabel("participants (N)")
    ax.set_ylabel(f"share of replicates with p < {result.level:g}")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("False positives with no effect" if result.null else "Power by simulation")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write(result: PowerResult, out_dir: Path, meta: dict) -> dict[str, Path]:
    """power.json (inputs and figures), power.csv (one row per test and N) and power.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"json": out_dir / "power.json", "csv": out_dir / "power.csv", "png": out_dir / "power.png"}
    files["json"].write_text(json.dumps({**meta, **result.as_dict()}, indent=1, sort_keys=True, allow_nan=False),
                             encoding="utf-8")
    result.table().to_csv(files["csv"], index=False)
    plot(result, files["png"])
    return files
