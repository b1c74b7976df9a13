"""The trials' measured criticality (trials.csv's surrogate safety measures, server/sim/criticality.py)
and how the participants' perceived safety (the protocol's second question, Q2) tracks it.

- `distribution(protocol, trials)`: per view ("all", then each view when there are several), robot
  condition (fixed alphas, then the adaptive levels) and measure: trials, trials with the measure,
  median, quartiles, mean, min and max; and the share of trials with a min TTC below 1.5 s.
- `risk_ttc(trials)`: one number of measured risk for every trial, the **time margin** [s]: the least of
  its min TTC, min time headway and PET (each a time to a conflict, lower is riskier), capped at 10 s
  (10 s when none exists: the cars never followed one another nor shared a piece of road); 0 s for a
  trial that ended in a collision (no time margin left). NaN for a trial whose measures were not
  computed (stored before them).
- `perceived_safety(protocol, trials)`: Spearman's rank correlation of Q2's option value (options
  run from the most negative, "No", to the most positive, "Yes") with the time margin, per view
  and per (view, robot condition), with a 95 % confidence interval by Fisher's z transform with the
  standard error sqrt(1.06 / (n - 3)) of Fieller, Hartley and Pearson (1957); and the test whether
  the view changes how well perceived safety tracks measured risk: the linear mixed model
  `q2 ~ ttc * view + (1 | participant)` (REML, statsmodels MixedLM) whose interaction coefficient is
  the difference between the views' slopes of Q2 on the time margin (Wald z test). Fisher's comparison
  of two independent correlations would not do here: with the view within participants, both
  correlations rest on the same people. The model's assumptions: Q2's values as an interval scale,
  a linear relation to the time margin within each view, a normal random intercept per participant
  and normal residuals with one variance; the p value is asymptotic (z).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pandas as pd
from scipy import stats

from analysis import stats as st
from analysis.measures import condition_levels, robot_condition

# (column, label, unit, best: "low" when a low value is critical, "high" for DRAC)
MEASURES: tuple[tuple[str, str, str], ...] = (
    ("min_ttc_s", "min time to collision", "s"),
    ("min_time_headway_s", "min time headway", "s"),
    ("pet_s", "post-encroachment time at the merge", "s"),
    ("min_lateral_gap_m", "min lateral gap", "m"),
    ("min_longitudinal_gap_m", "min longitudinal gap", "m"),
    ("max_drac_mps2", "max deceleration to avoid a crash (DRAC)", "m/s²"),
)
COLUMNS = tuple(m[0] for m in MEASURES)
TTC_CRITICAL_S = 1.5  # [s] the share of trials below it (server/sim/criticality.py's threshold)
TTC_CAP_S = 10.0  # [s] a time margin above this (or none) counts as no risk
ALL = "all"
Q2 = "q2_value"
CORR_KEYS = ("rho", "p", "ci_low", "ci_high")
MODERATION_KEYS = ("interaction", "interaction_se", "z", "p", "ci_low", "ci_high", "slope_reference",
                   "slope_other")


def computed(trials: pd.DataFrame) -> pd.Series:
    """Trials whose measures were computed: every such trial has a min lateral gap (the cars start side
    by side), trials stored before the measures have none (nor do exports made before them)."""
    if "min_lateral_gap_m" not in trials.columns:
        return pd.Series(False, index=trials.index, dtype=bool)
    return trials["min_lateral_gap_m"].notna()


def views_of(trials: pd.DataFrame) -> list[str]:
    present = set(trials["view"]) if "view" in trials.columns and len(trials) else {"top-down"}
    return sorted(present, key=lambda v: (v != "top-down", v))


def _view_subsets(trials: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    views = views_of(trials)
    out = [(ALL, trials)]
    if len(views) > 1:
        out += [(v, trials[trials["view"] == v]) for v in views]
    return out


def _num(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def distribution(protocol, trials: pd.DataFrame) -> pd.DataFrame:
    """One row per (view, robot condition, measure); see the module docstring."""
    return pd.DataFrame(distribution_rows(protocol, trials))


def distribution_rows(protocol, trials: pd.DataFrame) -> list[dict]:
    """`distribution` as plain dicts (None where a number does not exist): what stats.json holds."""
    rows = []
    cond = robot_condition(trials)
    levels = condition_levels(protocol, trials)
    for view, sub in _view_subsets(trials):
        for level in [*levels, ALL]:
            t = sub if level == ALL else sub[cond.loc[sub.index] == level]
            done = t[computed(t)]
            for col, label, unit in MEASURES:
                v = done[col].dropna().to_numpy(dtype=float) if col in done.columns else np.array([])
                row = {"view": view, "alpha": level, "measure": col, "label": label, "unit": unit,
                       "n_trials": len(t), "n_computed": len(done), "n_defined": len(v),
                       "median": None, "q1": None, "q3": None, "mean": None, "min": None, "max": None,
                       "n_ttc_critical": None, "ttc_critical_share": None}
                if len(v):
                    row.update(median=float(np.median(v)), q1=float(np.quantile(v, 0.25)),
                               q3=float(np.quantile(v, 0.75)), mean=float(np.mean(v)), min=float(v.min()),
                               max=float(v.max()))
                if col == "min_ttc_s":
                    critical = int((v < TTC_CRITICAL_S).sum())
                    row["n_ttc_critical"] = critical
                    row["ttc_critical_share"] = critical / len(done) if len(done) else None
                rows.append(row)
    return rows


def risk_ttc(trials: pd.DataFrame) -> pd.Series:
    """The time margin [s] of every trial (module docstring); NaN where not computed."""
    cols = [c for c in ("min_ttc_s", "min_time_headway_s", "pet_s") if c in trials.columns]
    least = trials[cols].astype(float).min(axis=1, skipna=True) if cols else pd.Series(np.nan, index=trials.index)
    out = least.clip(upper=TTC_CAP_S).fillna(TTC_CAP_S)
    out = out.where(~trials["collision"].astype(bool), 0.0)
    return out.where(computed(trials), np.nan)


def spearman(q2, risk) -> dict:
    """Spearman's rho of Q2 with the risk, two-sided p, 95 % CI by Fisher's z (Fieller et al. 1957)."""
    q2, risk = np.asarray(q2, dtype=float), np.asarray(risk, dtype=float)
    ok = ~(np.isnan(q2) | np.isnan(risk))
    q2, risk = q2[ok], risk[ok]
    n = len(q2)
    base = {"test": "Spearman", "n": n, "ci": "Fisher z, SE = sqrt(1.06 / (n - 3))"}
    if n < 4:
        return st._not_computed(f"needs at least 4 answered trials with measures (got {n})", CORR_KEYS, **base)
    if np.ptp(q2) == 0 or np.ptp(risk) == 0:
        return st._not_computed("no variance: every answer or every risk value is the same", CORR_KEYS, **base)
    res = stats.spearmanr(q2, risk)
    rho = float(res.statistic)
    if abs(rho) >= 1:
        lo = hi = rho
    else:
        z, se = math.atanh(rho), math.sqrt(1.06 / (n - 3))
        lo, hi = math.tanh(z - 1.959963984540054 * se), math.tanh(z + 1.959963984540054 * se)
    return {"status": st.OK, "reason": "", **base, "rho": rho, "p": _num(res.pvalue), "ci_low": lo, "ci_high": hi}


def _answered(trials: pd.DataFrame) -> pd.DataFrame:
    d = trials.assign(risk_ttc_s=risk_ttc(trials))
    if Q2 not in d.columns:
        d[Q2] = np.nan
    return d[d[Q2].notna() & d["risk_ttc_s"].notna()]


def moderation(trials: pd.DataFrame) -> dict:
    """q2 ~ ttc * view + (1 | participant): does the view change the slope of Q2 on the time margin?"""
    import statsmodels.formula.api as smf

    d = _answered(trials)
    views = views_of(d) if len(d) else []
    base = {"model": "q2 ~ time_margin_s * view + (1 | participant)", "method": "REML", "n_obs": len(d),
            "n_groups": int(d["participant_id"].nunique()) if len(d) else 0, "views": views,
            "reference_view": views[0] if views else None, "converged": None, "warnings": []}
    if len(views) != 2:
        return st._not_computed(f"needs trials in exactly two views (got {len(views)})", MODERATION_KEYS, **base)
    if base["n_groups"] < 2:
        return st._not_computed("needs at least 2 participants", MODERATION_KEYS, **base)
    for v in views:
        g = d[d["view"] == v]
        if g["risk_ttc_s"].nunique() < 2 or g[Q2].nunique() < 2:
            return st._not_computed(f"no variance of the answers or the risk in the {v} view", MODERATION_KEYS,
                                    **base)
    m = pd.DataFrame({"q2": d[Q2].astype(float), "ttc": d["risk_ttc_s"].astype(float),
                      "other": (d["view"] == views[1]).astype(float), "g": d["participant_id"].astype(str)})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = smf.mixedlm("q2 ~ ttc * other", m, groups=m["g"]).fit(reml=True)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return st._not_computed(f"the model could not be fitted: {exc}", MODERATION_KEYS, **base)
    base["converged"] = bool(fit.converged)
    base["warnings"] = sorted({str(w.message).splitlines()[0] for w in caught})
    name = "ttc:other"
    if not np.isfinite(fit.fe_params[name]) or not np.isfinite(fit.bse_fe[name]):
        return st._not_computed("the fit gave no finite interaction or standard error", MODERATION_KEYS, **base)
    ci = fit.conf_int().loc[name]
    return {"status": st.OK, "reason": "", **base, "interaction": float(fit.fe_params[name]),
            "interaction_se": float(fit.bse_fe[name]), "z": float(fit.tvalues[name]), "p": _num(fit.pvalues[name]),
            "ci_low": float(ci.iloc[0]), "ci_high": float(ci.iloc[1]),
            "slope_reference": float(fit.fe_params["ttc"]),
            "slope_other": float(fit.fe_params["ttc"] + fit.fe_params[name])}


def perceived_safety(protocol, trials: pd.DataFrame) -> dict:
    """Q2 against the time margin: per view, per (view, condition), and the view's moderation test."""
    d = _answered(trials)
    cond = robot_condition(d) if len(d) else pd.Series(dtype=object)
    levels = condition_levels(protocol, trials)
    by_view, by_condition = {}, []
    for view, sub in _view_subsets(d):
        by_view[view] = {**spearman(sub[Q2], sub["risk_ttc_s"]), "n_participants": int(sub["participant_id"].nunique()),
                         "q2_mean": _num(sub[Q2].mean()) if len(sub) else None,
                         "risk_ttc_median_s": _num(sub["risk_ttc_s"].median()) if len(sub) else None}
        for level in levels:
            g = sub[cond.loc[sub.index] == level] if len(sub) else sub
            by_condition.append({"view": view, "alpha": level, **spearman(g[Q2], g["risk_ttc_s"]),
                                 "q2_mean": _num(g[Q2].mean()) if len(g) else None,
                                 "risk_ttc_median_s": _num(g["risk_ttc_s"].median()) if len(g) else None})
    return {"risk": f"time margin [s]: the least of min_ttc_s, min_time_headway_s and pet_s, capped at "
                    f"{TTC_CAP_S:g} ({TTC_CAP_S:g} without any), 0 after a collision (lower is riskier)",
            "question": "q2", "n_trials": len(d),
            "n_without_measures": int((~computed(trials)).sum()),
            "by_view": by_view, "by_condition": by_condition, "view_moderation": moderation(trials)}
