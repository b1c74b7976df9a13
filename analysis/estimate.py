"""The robot's online estimate of the participant's selfishness in the data (docs/task_model.md,
"The estimate of the human's selfishness"): estimate against the truth for simulated participants of
known alpha_H, the estimate's trajectory over a drive, and the paper's measures per alpha level with
the adaptive conditions beside the fixed alphas.

Inputs are the export's tables as `analysis.load.load_export` reads them (trials.csv, ticks.csv,
participants.csv; the estimate columns `estimate_mean`, `robot_alpha`, `adaptive_rule`, `human_alpha`).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from analysis.measures import failure_row, robot_condition, summary_row
from study_protocol.schema import Protocol

AT_S = 5.0  # [s] the estimate is judged after this much driving
WITHIN = 0.2  # an estimate this close to the truth counts as found


def level_order(protocol: Protocol, trials: pd.DataFrame) -> list:
    """The protocol's levels (fixed alphas, then adaptive labels), then any others in the data."""
    known = list(protocol.conditions.levels())
    seen = list(dict.fromkeys(robot_condition(trials)))
    return known + sorted((v for v in seen if v not in known), key=lambda v: (isinstance(v, str), str(v)))


def by_level(protocol: Protocol, trials: pd.DataFrame) -> pd.DataFrame:
    """Per alpha level (adaptive ones included): rewards, merge times, success and failure rates."""
    lv = robot_condition(trials)
    rows = []
    for level in level_order(protocol, trials):
        sub = trials[lv == level]
        rows.append({"level": level, **summary_row(sub), **failure_row(sub)})
    return pd.DataFrame(rows)


def _numeric(df: pd.DataFrame, *cols: str) -> pd.DataFrame:
    df = df.copy()
    for c in cols:
        df[c] = pd.to_numeric(df[c].replace("", np.nan), errors="coerce")
    return df


def trajectory(ticks: pd.DataFrame, trial_id) -> pd.DataFrame:
    """E[alpha_H] and the robot's alpha over one drive (ticks with a robot decision)."""
    ticks = _numeric(ticks, "estimate_mean", "robot_alpha", "t_s")
    k = ticks[(ticks["trial_id"] == trial_id) & ticks["estimate_mean"].notna()].sort_values("tick")
    return k[["tick", "t_s", "estimate_mean", "robot_alpha"]].reset_index(drop=True)


def estimate_at(ticks: pd.DataFrame, at_s: float = AT_S) -> pd.DataFrame:
    """Per trial: the estimate at `at_s` seconds (or at its last estimate, for a shorter drive)."""
    ticks = _numeric(ticks, "estimate_mean", "t_s")
    k = ticks[ticks["estimate_mean"].notna()].sort_values(["trial_id", "tick"])
    rows = []
    for tid, g in k.groupby("trial_id", sort=False):
        later = g[g["t_s"] >= at_s - 1e-9]
        row = later.iloc[0] if len(later) else g.iloc[-1]
        rows.append({"trial_id": tid, "participant_id": row["participant_id"], "t_s": float(row["t_s"]),
                     "estimate_mean": float(row["estimate_mean"])})
    return pd.DataFrame(rows, columns=["trial_id", "participant_id", "t_s", "estimate_mean"])


def versus_truth(participants: pd.DataFrame, ticks: pd.DataFrame, at_s: float = AT_S) -> pd.DataFrame:
    """Per known alpha_H of simulated participants: drives, mean estimate at `at_s`, its SD, and the
    share within 0.2 of the truth."""
    truth = _numeric(participants, "human_alpha").dropna(subset=["human_alpha"])[["participant_id", "human_alpha"]]
    est = estimate_at(ticks, at_s).merge(truth, on="participant_id")
    rows = []
    for alpha, g in est.groupby("human_alpha"):
        e = g["estimate_mean"].to_numpy(dtype=float)
        rows.append({"human_alpha": float(alpha), "n_drives": len(e), "estimate_mean": float(np.mean(e)),
                     "estimate_sd": float(np.std(e, ddof=1)) if len(e) > 1 else None,
                     "within": float(np.mean(np.abs(e - alpha) <= WITHIN + 1e-12))})
    return pd.DataFrame(rows, columns=["human_alpha", "n_drives", "estimate_mean", "estimate_sd", "within"])
