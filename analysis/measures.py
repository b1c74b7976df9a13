"""The paper's measures per condition, from the analysed trials.

Success and merge time arrive in trials.csv computed by `server.sim.measures`; where they are needed
from the tick records (the cross-check, the trajectory plots) they are computed with the same
functions, never re-implemented. Reward is each agent's trial reward (the sum over its steps).
Standard errors are over trials (the paper's unit), with how many participants each mean rests on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from server.sim.measures import agent_merge_time, merge_time, success
from study_protocol.schema import Protocol, Question

AGENTS = ("human", "robot")
ALL = "all"  # the road-length label of rows that pool both road lengths


def questions(protocol: Protocol) -> list[tuple[str, Question]]:
    """The export's answer columns and their questions, by position: q1 = first question, q2 = second
    (the `{col}` label and `{col}_value` option value columns of trials.csv)."""
    return [(f"q{i + 1}", q) for i, q in enumerate(protocol.questionnaire)]


def is_adaptive(trials: pd.DataFrame) -> pd.Series:
    """Trials of adaptive conditions: their robot's alpha followed its estimate of the participant's
    selfishness by `adaptive_rule`, so their stored `alpha` (the robot's alpha at the start) is no level."""
    if "adaptive_rule" not in trials.columns:
        return pd.Series(False, index=trials.index, dtype=bool)
    rule = trials["adaptive_rule"]
    return (rule.notna() & (rule.astype(str).str.strip() != "")).astype(bool)


def _condition(alpha, rule) -> float | str:
    if rule is None or (isinstance(rule, float) and math.isnan(rule)) or str(rule).strip() == "":
        return round(float(alpha), 9)
    rule = str(rule).strip()
    # the label of study_protocol.schema.Adaptive: adaptive-<rule>, the fixed rule with its alpha
    return f"adaptive-{rule}" + (f"-{float(alpha):g}" if rule == "fixed" else "")


def robot_condition(trials: pd.DataFrame) -> pd.Series:
    """Each trial's robot condition, the level of the alpha factor: its alpha (a float) for a fixed
    robot, or the adaptive condition's label (`adaptive-complement`, `adaptive-match`,
    `adaptive-fixed-<alpha>`) from trials.csv's `adaptive_rule`."""
    rule = trials["adaptive_rule"] if "adaptive_rule" in trials.columns else pd.Series(None, index=trials.index)
    return pd.Series([_condition(a, r) for a, r in zip(trials["alpha"], rule, strict=True)], index=trials.index,
                     dtype=object)


def fixed_trials(trials: pd.DataFrame) -> pd.DataFrame:
    """The trials of fixed-alpha robots: what the paper's tests over alpha as a number are run on."""
    return trials[~is_adaptive(trials)]


def alpha_levels(protocol: Protocol, trials: pd.DataFrame) -> list[float]:
    """The protocol's selfishness factors, then any others found in the fixed-alpha trials (sorted)."""
    levels = [round(float(a), 9) for a in protocol.conditions.alphas]
    extra = sorted({round(float(a), 9) for a in fixed_trials(trials)["alpha"].dropna()} - set(levels))
    return levels + extra


def adaptive_levels(protocol: Protocol, trials: pd.DataFrame) -> list[str]:
    """The protocol's adaptive conditions that are in the data, then any others found there (sorted)."""
    found = set(robot_condition(trials[is_adaptive(trials)]))
    known = [a.label for a in protocol.conditions.adaptive if a.label in found]
    return known + sorted(found - set(known))


def condition_levels(protocol: Protocol, trials: pd.DataFrame) -> list[float | str]:
    """Every level of the robot condition: the fixed alphas (alpha_levels), then the adaptive conditions
    found in the data. Without adaptive trials these are exactly the paper's alpha levels."""
    return alpha_levels(protocol, trials) + adaptive_levels(protocol, trials)


def condition_label(level: float | str) -> str:
    """A level as the tables and figures print it: 0.6 -> "0.6", adaptive labels as they are."""
    return level if isinstance(level, str) else f"{float(level):g}"


def road_levels(protocol: Protocol, trials: pd.DataFrame) -> list[float]:
    levels = [float(r) for r in protocol.conditions.road_lengths_m]
    extra = sorted({float(r) for r in trials["road_length_m"].dropna()} - set(levels))
    return levels + extra


def road_label(road: float | str) -> str:
    return ALL if road == ALL else f"{float(road):g}"


def road_subsets(protocol: Protocol, trials: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """("all", every trial), then one subset per road length."""
    out = [(ALL, trials)]
    for r in road_levels(protocol, trials):
        out.append((road_label(r), trials[trials["road_length_m"] == r]))
    return out


def _none_if_nan(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) or math.isinf(x) else x


def mean_se(values) -> tuple[int, float | None, float | None]:
    """(n, mean, standard error of the mean); the SE needs two values, the mean one."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    if len(v) == 0:
        return 0, None, None
    se = _none_if_nan(stats.sem(v, ddof=1)) if len(v) > 1 else None
    return len(v), float(np.mean(v)), se


def merge_times(trials: pd.DataFrame, agent: str) -> pd.DataFrame:
    """The successful trials of `agent` with their merge time (rows: participant, alpha, road, time)."""
    col = f"{agent}_merge_time_s"
    ok = trials[trials[f"{agent}_success"].astype(bool) & trials[col].notna()]
    return ok[["participant_id", "trial_index", "alpha", "road_length_m", col]].assign(
        robot_condition=robot_condition(ok)).rename(
        columns={col: "merge_time_s"})


def summary_row(trials: pd.DataFrame) -> dict:
    """Counts, mean and SE of reward and merge time of both agents over these trials."""
    row: dict = {"n_trials": len(trials), "n_participants": int(trials["participant_id"].nunique())}
    for agent in AGENTS:
        n, m, se = mean_se(trials[f"{agent}_reward"].tolist())
        row[f"{agent}_reward_mean"], row[f"{agent}_reward_se"] = m, se
        ok = merge_times(trials, agent)
        n_ok, m_ok, se_ok = mean_se(ok["merge_time_s"].tolist())
        row[f"{agent}_success_n"] = n_ok
        row[f"{agent}_success_rate"] = n_ok / len(trials) if len(trials) else None
        row[f"{agent}_merge_time_mean_s"], row[f"{agent}_merge_time_se_s"] = m_ok, se_ok
        row[f"{agent}_merge_participants"] = int(ok["participant_id"].nunique())
    return row


def by_alpha(protocol: Protocol, trials: pd.DataFrame) -> pd.DataFrame:
    """One row per (road length or "all", robot condition): the paper's reward and merge-time table.
    `alpha` holds the condition: a fixed alpha, or an adaptive label after the fixed ones."""
    rows = []
    cond = robot_condition(trials)
    for road, sub in road_subsets(protocol, trials):
        for a in condition_levels(protocol, trials):
            rows.append({"road_length_m": road, "alpha": a, **summary_row(sub[cond.loc[sub.index] == a])})
    return pd.DataFrame(rows)


def failure_row(trials: pd.DataFrame) -> dict:
    n = len(trials)
    h = ~trials["human_success"].astype(bool)
    r = ~trials["robot_success"].astype(bool)
    c = trials["collision"].astype(bool)
    counts = {"human_failed": int(h.sum()), "robot_failed": int(r.sum()), "both_failed": int((h & r).sum()),
              "collision": int(c.sum())}
    # who caused each collision (server/sim/attribution.py); exports made before it have no column
    cause = trials["collision_cause"] if "collision_cause" in trials else pd.Series([None] * n, index=trials.index)
    for who in ("robot", "human", "both"):
        counts[f"collision_{who}"] = int((c & (cause == who)).sum())
    row: dict = {"n_trials": n, "n_participants": int(trials["participant_id"].nunique()), **counts}
    for k, v in counts.items():
        row[f"{k}_rate"] = v / n if n else None
    return row


def failure_rate(protocol: Protocol, trials: pd.DataFrame) -> pd.DataFrame:
    """Per (road length or "all", alpha): fraction of analysed trials where the human failed, the robot
    failed, both failed, and the cars collided; an "all" alpha row closes each road block. Adaptive
    conditions are levels after the fixed alphas (robot_condition)."""
    rows = []
    cond = robot_condition(trials)
    for road, sub in road_subsets(protocol, trials):
        for a in condition_levels(protocol, trials):
            rows.append({"road_length_m": road, "alpha": a, **failure_row(sub[cond.loc[sub.index] == a])})
        rows.append({"road_length_m": road, "alpha": ALL, **failure_row(sub)})
    return pd.DataFrame(rows)


def answer_distribution(protocol: Protocol, trials: pd.DataFrame) -> pd.DataFrame:
    """Per question, road length (or "all") and robot condition (fixed alphas, then adaptive ones): how
    many trials got each answer option."""
    rows = []
    cond = robot_condition(trials)
    for qcol, q in questions(protocol):
        col = f"{qcol}_value"
        values = trials[col] if col in trials.columns else pd.Series(np.nan, index=trials.index)
        for road, sub in road_subsets(protocol, trials):
            for a in condition_levels(protocol, trials):
                v = values.loc[sub.index[cond.loc[sub.index] == a]]
                answered = v.dropna()
                row = {"question": qcol, "road_length_m": road, "alpha": a, "n_trials": len(v),
                       "n_answered": len(answered),
                       "n_participants": int(sub.loc[answered.index, "participant_id"].nunique())}
                for opt in q.options:
                    row[f"n_{opt.value}"] = int((answered == opt.value).sum())
                known = {o.value for o in q.options}
                row["n_other"] = int((~answered.isin(known)).sum())
                rows.append(row)
    return pd.DataFrame(rows)


# --- from the tick records -------------------------------------------------------------------------

@dataclass(frozen=True)
class AgentTrace:
    t: np.ndarray  # [s]
    y: np.ndarray  # longitudinal position [m]; NaN once the car left the road
    x: np.ndarray  # lateral position [m]
    v: np.ndarray  # speed [m/s]
    lane: list[int | None]
    goal_lane: int
    exited: bool
    lane_at_exit: int | None

    @property
    def success(self) -> bool:
        return success(self.exited, self.lane_at_exit, self.goal_lane)

    @property
    def merge_time_s(self) -> float | None:
        return agent_merge_time(self.t.tolist(), self.lane, self.goal_lane, self.exited, self.lane_at_exit)

    @property
    def last_entry_s(self) -> float | None:
        """Last entry into the goal lane whether or not the agent succeeded (for plots)."""
        return merge_time(self.t.tolist(), self.lane, self.goal_lane)


def goal_lanes(trial: pd.Series) -> dict[str, int] | None:
    """Each agent's goal lane is the other's start lane (None when the start lanes are not exported)."""
    try:
        return {"human": int(float(trial["robot_start_lane"])), "robot": int(float(trial["human_start_lane"]))}
    except (KeyError, TypeError, ValueError):
        return None


def agent_trace(ticks: pd.DataFrame, agent: str, goal_lane: int, road_length_m: float) -> AgentTrace:
    """One agent's trace from a trial's ticks (sorted by tick), exactly as the trial runner saw it."""
    tk = ticks.sort_values("tick")
    y = tk[f"{agent}_y_m"].to_numpy(dtype=float)
    on_road = ~np.isnan(y)
    lanes = [None if (not on or math.isnan(lv)) else int(lv)
             for on, lv in zip(on_road, tk[f"{agent}_lane"].to_numpy(dtype=float), strict=True)]
    exit_idx = np.flatnonzero(on_road & (y >= road_length_m - 1e-9))
    exited = len(exit_idx) > 0
    # The runner stops recording a car at the tick it reaches the end of the road.
    upto = int(exit_idx[0]) + 1 if exited else len(y)
    t = tk["t_s"].to_numpy(dtype=float)
    return AgentTrace(
        t=t[:upto], y=y[:upto], x=tk[f"{agent}_x_m"].to_numpy(dtype=float)[:upto],
        v=tk[f"{agent}_v_mps"].to_numpy(dtype=float)[:upto], lane=lanes[:upto], goal_lane=goal_lane,
        exited=exited, lane_at_exit=lanes[int(exit_idx[0])] if exited else None,
    )


def trial_ticks(ticks: pd.DataFrame, participant_id: str, trial_index: int) -> pd.DataFrame:
    return ticks[(ticks["participant_id"] == str(participant_id)) & (ticks["trial_index"] == int(trial_index))]


def cross_check(trials: pd.DataFrame, ticks: pd.DataFrame, tolerance_s: float = 1e-6) -> dict:
    """Success and merge time recomputed from the ticks with server.sim.measures, against trials.csv."""
    checked, mismatches, no_ticks = 0, [], 0
    if not len(ticks):
        return {"checked": 0, "mismatches": [], "without_ticks": len(trials)}
    groups = dict(iter(ticks.groupby(["participant_id", "trial_index"], sort=False)))
    for _, tr in trials.iterrows():
        tk = groups.get((tr["participant_id"], int(tr["trial_index"])))
        goals = goal_lanes(tr)
        if tk is None or not len(tk) or goals is None:
            no_ticks += 1
            continue
        checked += 1
        for agent in AGENTS:
            trace = agent_trace(tk, agent, goals[agent], float(tr["road_length_m"]))
            exported_t = _none_if_nan(tr[f"{agent}_merge_time_s"])
            ticks_t = trace.merge_time_s
            same_success = trace.success == bool(tr[f"{agent}_success"])
            same_time = (exported_t is None and ticks_t is None) or (
                exported_t is not None and ticks_t is not None and abs(exported_t - ticks_t) <= tolerance_s)
            if not (same_success and same_time):
                mismatches.append({"participant_id": tr["participant_id"], "trial_index": int(tr["trial_index"]),
                                   "agent": agent, "exported_success": bool(tr[f"{agent}_success"]),
                                   "ticks_success": trace.success, "exported_merge_time_s": exported_t,
                                   "ticks_merge_time_s": ticks_t})
    return {"checked": checked, "mismatches": mismatches, "without_ticks": no_ticks}
