"""Human partners (issue 29): human-human drives beside the robot's alpha levels.

trials.csv's `partner` says who drove the other car: robot, human (a pair's drive) or fallback (a
human-partner trial driven with the robot after the lobby's timeout). A pair's drive has one row per
participant, each seen from their own side (their own car is the "human" car), both with the drive's
`drive_trial_id`. So a drive appears once per participant: n trials counts rows, n drives counts
drives, and the test clusters by drive.

- `partner_kind(trials)`: each trial's partner ("robot" where the export has no column: made before);
- `robot_partner_trials(trials)`: the trials the robot drove (robot and fallback), the ones every other
  part of the report analyses over alpha (a fallback is a robot trial at its alpha);
- `human_partner_stats(protocol, trials)`: per fixed alpha level (robot and fallback trials) and for the
  human partner: the participant's own-car merge time (mean, SE over successful trials), failure rate
  (own car not in its goal lane), collision rate and Q1/Q2 means, with n trials, n drives and the
  fallbacks among them; and Welch's t-test of the own-car merge time, human partner (one value per
  drive: the mean of its participants' merge times, so the two rows of a drive are not counted as two
  independent values) vs the robot at the fair alpha (the alpha level closest to 0.5; trials); with the
  ticks, `pair_estimates`. None when the export has no human-partner trial. stats.json's
  `human_partners` key.

- `pair_estimates(protocol, trials, ticks)`: the robot's estimator (server/planning/estimator.py, the
  protocol's grid, beta and update interval) run offline on each pair's drive's ticks for each side: the
  first participant's car is the drive's human car, the second's the robot car, each observed with the
  other as its partner, as the robot observes a human (while both cars are on the road). One row per
  participant and drive: the final E[alpha_H] and the updates it took. Nobody's estimate was shown or
  used in the drive (no robot drove); it says how the robot would have read each human.
"""

from __future__ import annotations

import pandas as pd

from analysis import stats as st
from analysis.measures import mean_se, questions, robot_condition
from server.planning.estimator import SelfishnessEstimator
from server.sim.model import CarState, TaskModel
from study_protocol.schema import Protocol

HUMAN = "human"
FAIR_ALPHA = 0.5  # the fair alpha: the robot weighs both rewards alike; the level closest to it is compared
NO_TICKS_NOTE = "not computed: the export has no ticks of the pairs' drives (ticks.csv)"


def partner_kind(trials: pd.DataFrame) -> pd.Series:
    """Each trial's partner kind: robot, human or fallback (robot where not exported: an older export)."""
    if "partner" not in trials.columns:
        return pd.Series(["robot"] * len(trials), index=trials.index, dtype=object)
    return trials["partner"].fillna("robot").astype(str)


def has_human_partners(trials: pd.DataFrame) -> bool:
    return bool((partner_kind(trials) == HUMAN).any())


def robot_partner_trials(trials: pd.DataFrame) -> pd.DataFrame:
    """The trials the robot drove the other car in (robot and fallback): the data of the tests over alpha."""
    if not has_human_partners(trials):
        return trials
    return trials[partner_kind(trials) != HUMAN]


def drive_ids(trials: pd.DataFrame) -> pd.Series:
    """Each trial's drive: a pair's drive_trial_id (shared by the pair's two rows), else the trial itself."""
    own = trials["participant_id"].astype(str) + "/" + trials["trial_index"].astype(str)
    if "drive_trial_id" not in trials.columns:
        return own
    pair = trials["drive_trial_id"].map(lambda v: None if v is None or pd.isna(v) or str(v) == "" else f"d{v}")
    return pair.where(pair.notna(), own)


def level_row(protocol: Protocol, trials: pd.DataFrame, level) -> dict:
    """One level's row: n trials, n drives, fallbacks, own-car merge time, failure and collision rates, Q means."""
    n = len(trials)
    ok = trials[trials["human_success"].astype(bool) & trials["human_merge_time_s"].notna()]
    n_ok, m, se = mean_se(ok["human_merge_time_s"].tolist())
    row = {"level": level, "n_trials": n, "n_drives": int(drive_ids(trials).nunique()) if n else 0,
           "n_participants": int(trials["participant_id"].nunique()),
           "n_fallback": int((partner_kind(trials) == "fallback").sum()),
           "merge_n": n_ok, "merge_time_mean_s": m, "merge_time_se_s": se,
           "failure_rate": float((~trials["human_success"].astype(bool)).mean()) if n else None,
           "collision_rate": float(trials["collision"].astype(bool).mean()) if n else None}
    for qcol, _ in questions(protocol):
        col = f"{qcol}_value"
        values = trials[col].dropna().tolist() if col in trials.columns else []
        k, qm, qse = mean_se(values)
        row[f"{qcol}_n"], row[f"{qcol}_mean"], row[f"{qcol}_se"] = k, qm, qse
    return row


def fair_alpha(levels: list[float]) -> float | None:
    """The alpha level closest to 0.5 (the lower one on a tie); None without levels."""
    return min(levels, key=lambda a: (abs(a - FAIR_ALPHA), a)) if levels else None


def per_drive_merge_times(trials: pd.DataFrame) -> pd.Series:
    """The own-car merge time per drive: the mean over the drive's rows whose own car merged."""
    ok = trials[trials["human_success"].astype(bool) & trials["human_merge_time_s"].notna()]
    return ok.groupby(drive_ids(ok))["human_merge_time_s"].mean()


def _car(model: TaskModel, row, car: str) -> CarState | None:
    """A car of a tick as the estimator's model holds it (None once it left the road)."""
    y = row[f"{car}_y_m"]
    if y is None or pd.isna(y):
        return None
    x, v = float(row[f"{car}_x_m"]), float(row[f"{car}_v_mps"])
    return CarState(float(y), min(max(x, model.x_min), model.x_max), min(max(v, 0.0), model.v_max))


def side_estimate(protocol: Protocol, model: TaskModel, ticks: pd.DataFrame, me: str, me_goal: int,
                  other_goal: int) -> tuple[float, int]:
    """The estimator on one side of a drive: car `me` ("human" or "robot" of the ticks) observed as the
    human, the other car as the robot. Returns (final E[alpha_H], updates)."""
    other = "robot" if me == "human" else "human"
    est = SelfishnessEstimator(protocol, model)
    updates = 0
    rows = ticks.sort_values("tick").to_dict("records")
    for before, after in zip(rows, rows[1:], strict=False):
        mb, ma, ob = _car(model, before, me), _car(model, after, me), _car(model, before, other)
        if mb is None or ma is None or ob is None or _car(model, after, other) is None:
            continue  # as the robot does: only while both cars are on the road
        updates += est.observe(mb, ma, ob, me_goal, other_goal)
    return float(est.mean), updates


def pair_estimates(protocol: Protocol, trials: pd.DataFrame, ticks: pd.DataFrame) -> list[dict]:
    """Each participant of each pair's drive with ticks in the export: the estimator's final E[alpha_H]."""
    human = trials[partner_kind(trials) == HUMAN]
    if not len(human) or not len(ticks) or "drive_trial_id" not in human.columns or "trial_id" not in ticks:
        return []
    model = TaskModel.from_protocol(protocol)
    out = []
    for drive, rows in human.groupby(human["drive_trial_id"].astype(str), sort=True):
        k = ticks[ticks["trial_id"].astype(str) == drive]
        host = rows[rows["trial_id"].astype(str) == drive] if "trial_id" in rows else rows.iloc[:0]
        if not len(k) or not len(host):
            continue
        h = host.iloc[0]
        human_goal, robot_goal = int(float(h["robot_start_lane"])), int(float(h["human_start_lane"]))
        for _, r in rows.iterrows():
            me = "human" if str(r["trial_id"]) == drive else "robot"  # the second's car: the drive's robot car
            goals = (human_goal, robot_goal) if me == "human" else (robot_goal, human_goal)
            mean, updates = side_estimate(protocol, model, k, me, *goals)
            out.append({"drive_trial_id": drive, "participant_id": str(r["participant_id"]), "car": me,
                        "estimate_mean": mean, "updates": updates})
    return out


def human_partner_stats(protocol: Protocol, trials: pd.DataFrame,
                        ticks: pd.DataFrame | None = None) -> dict | None:
    """The "Human partners" block of stats.json (see the module docstring); None without human partners."""
    if not has_human_partners(trials):
        return None
    kind = partner_kind(trials)
    human = trials[kind == HUMAN]
    robot = trials[kind != HUMAN]
    cond = robot_condition(robot)
    fixed = cond.map(lambda c: not isinstance(c, str))
    levels = sorted({float(c) for c in cond[fixed]})
    rows = [level_row(protocol, robot[fixed & (cond == a)], a) for a in levels]
    rows.append(level_row(protocol, human, HUMAN))
    fair = fair_alpha(levels)
    drives = per_drive_merge_times(human)
    estimates = pair_estimates(protocol, trials, ticks if ticks is not None else pd.DataFrame())
    if fair is None:
        test = st._not_computed("no robot trials at a fixed alpha", st.TTEST_KEYS, test="Welch")
    else:
        at_fair = robot[fixed & (cond == fair)]
        ok = at_fair[at_fair["human_success"].astype(bool) & at_fair["human_merge_time_s"].notna()]
        test = st.ttest(drives.tolist(), ok["human_merge_time_s"].tolist(), equal_var=False)
    test.update(alpha2=fair, n_drives1=int(len(drives)), n_trials2=None if fair is None else int(len(ok)),
                clustering="mean1: one value per pair's drive (the mean of its participants' own-car merge "
                           "times); mean2: the robot's trials at the fair alpha")
    return {"levels": rows, "fair_alpha": fair, "merge_welch_human_vs_fair": test,
            "n_adaptive_trials_left_out": int((~fixed).sum()),
            "note": "a pair's drive appears once per participant (n_trials: rows; n_drives: drives); fallback "
                    "trials are robot trials at their alpha (n_fallback)",
            "estimates": estimates, "estimate_mean": mean_se([e["estimate_mean"] for e in estimates])[1],
            "estimate_note": None if estimates else NO_TICKS_NOTE}
