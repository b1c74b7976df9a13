"""The paper's tests and the ones beyond it, computed with scipy and statsmodels.

Every function returns a plain dict that goes into stats.json as it is: `status` is "ok" or
"not computed", `reason` says why not, and numbers that do not exist are None (JSON null), never NaN.
- Student's unpaired t-test (the paper's), with Welch's test as a check, Cohen's d and Hedges' g;
- one-way ANOVA with F(df1, df2), p, eta squared and omega squared; Welch's ANOVA as a check;
- a linear mixed model `y ~ alpha` with a random intercept per participant (REML);
- the Kruskal-Wallis test of the ordinal answers across the selfishness factors;
- the Mann-Whitney U test of the ordinal answers of one group against another (an adaptive condition
  against the fixed alphas).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats
from statsmodels.stats.oneway import anova_oneway

OK = "ok"
NOT_COMPUTED = "not computed"


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) or math.isinf(x) else x


def _clean(values) -> np.ndarray:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    return v[~np.isnan(v)]


def _constant(v: np.ndarray) -> bool:
    """All values equal (exactly: 0.8 three times has a float variance of about 1e-32, not 0)."""
    return len(v) == 0 or float(np.ptp(v)) == 0.0


@contextlib.contextmanager
def _exact_zero_variance(groups: Sequence[np.ndarray]):
    """scipy warns of "precision loss ... catastrophic cancellation" for a sample whose values are all
    equal: their float mean is rounded, so the computed variance is about 1e-32 instead of 0, which is
    harmless here. Only that warning is silenced, and only when a group is exactly constant."""
    with warnings.catch_warnings():
        if any(_constant(v) for v in groups):
            warnings.filterwarnings("ignore", message="Precision loss occurred in moment calculation",
                                    category=RuntimeWarning)
        yield


def _not_computed(reason: str, keys: Sequence[str], **extra) -> dict:
    return {"status": NOT_COMPUTED, "reason": reason, **{k: None for k in keys}, **extra}


TTEST_KEYS = ("t", "df", "p", "mean1", "mean2", "sd1", "sd2", "mean_difference", "ci_low", "ci_high",
              "cohen_d", "hedges_g")


def ttest(a, b, *, equal_var: bool = True) -> dict:
    """Unpaired t-test of mean(a) - mean(b): Student's (equal_var) or Welch's; 95 % CI of the difference."""
    a, b = _clean(a), _clean(b)
    n1, n2 = len(a), len(b)
    name = "Student" if equal_var else "Welch"
    base = {"test": name, "n1": n1, "n2": n2}
    if n1 < 2 or n2 < 2:
        return _not_computed(f"needs at least 2 values in each group (got {n1} and {n2})", TTEST_KEYS, **base)
    if _constant(a) and _constant(b):
        return _not_computed("no variance: all values in each group are equal", TTEST_KEYS, **base,
                             mean1=float(a.mean()), mean2=float(b.mean()))
    with _exact_zero_variance((a, b)):
        res = stats.ttest_ind(a, b, equal_var=equal_var)
    if not np.isfinite(res.statistic):
        return _not_computed("the test statistic is not finite", TTEST_KEYS, **base)
    ci = res.confidence_interval(0.95)
    sd1, sd2 = float(np.std(a, ddof=1)), float(np.std(b, ddof=1))
    pooled = math.sqrt(((n1 - 1) * sd1**2 + (n2 - 1) * sd2**2) / (n1 + n2 - 2))
    d = (a.mean() - b.mean()) / pooled if pooled > 0 else None
    # Hedges' small-sample correction J = 1 - 3 / (4 (n1 + n2) - 9)
    g = None if d is None else d * (1 - 3 / (4 * (n1 + n2) - 9))
    return {"status": OK, "reason": "", **base, "t": _num(res.statistic), "df": _num(res.df),
            "p": _num(res.pvalue), "mean1": float(a.mean()), "mean2": float(b.mean()), "sd1": sd1, "sd2": sd2,
            "mean_difference": float(a.mean() - b.mean()), "ci_low": _num(ci.low), "ci_high": _num(ci.high),
            "cohen_d": _num(d), "hedges_g": _num(g)}


ANOVA_KEYS = ("F", "df1", "df2", "p", "eta_squared", "omega_squared")


def one_way_anova(groups: Mapping[str, Sequence[float]], *, welch: bool = False) -> dict:
    """One-way ANOVA across the groups that have data (Welch's when `welch`), with effect sizes."""
    data = {k: _clean(v) for k, v in groups.items()}
    used = {k: v for k, v in data.items() if len(v)}
    empty = sorted(k for k, v in data.items() if not len(v))
    n_total, k = sum(len(v) for v in used.values()), len(used)
    base = {"test": "Welch" if welch else "Fisher", "k": k, "N": n_total,
            "groups": {g: len(v) for g, v in data.items()}, "empty_groups": empty}
    if k < 2:
        return _not_computed(f"needs at least 2 groups with data (got {k})", ANOVA_KEYS, **base)
    if n_total - k < 1:
        return _not_computed(f"needs more values than groups (got {n_total} in {k} groups)", ANOVA_KEYS, **base)
    if all(_constant(v) for v in used.values()):
        return _not_computed("no variance within the groups: all values in each group are equal", ANOVA_KEYS,
                             **base)
    if welch and any(len(v) < 2 for v in used.values()):
        return _not_computed("Welch's ANOVA needs at least 2 values in every group", ANOVA_KEYS, **base)
    if welch and any(_constant(v) for v in used.values()):
        return _not_computed("Welch's ANOVA needs variance in every group (a group's values are all equal)",
                             ANOVA_KEYS, **base)
    within = sum(float(np.sum((v - v.mean()) ** 2)) for v in used.values())
    if welch:
        res = anova_oneway(list(used.values()), use_var="unequal", welch_correction=True)
        f_value, df1, df2, p = res.statistic, res.df_num, res.df_denom, res.pvalue
    else:
        with _exact_zero_variance(list(used.values())):
            res = stats.f_oneway(*used.values())
        f_value, df1, df2, p = res.statistic, k - 1, n_total - k, res.pvalue
    if not np.isfinite(f_value):
        return _not_computed("the F statistic is not finite", ANOVA_KEYS, **base)
    grand = np.concatenate(list(used.values())).mean()
    between = sum(len(v) * (v.mean() - grand) ** 2 for v in used.values())
    ms_within = within / (n_total - k)
    eta2 = between / (between + within)
    omega2 = (between - (k - 1) * ms_within) / (between + within + ms_within)
    return {"status": OK, "reason": "", **base, "F": _num(f_value), "df1": _num(df1),
            "df2": _num(df2), "p": _num(p), "eta_squared": _num(eta2),
            "omega_squared": _num(omega2)}


MIXED_KEYS = ("slope", "slope_se", "z", "p", "ci_low", "ci_high", "intercept", "participant_variance",
              "residual_variance", "log_likelihood")


def mixed_model(df: pd.DataFrame, y: str, x: str = "alpha", group: str = "participant_id") -> dict:
    """REML fit of `y ~ x` with a random intercept per `group` (statsmodels MixedLM)."""
    import statsmodels.formula.api as smf
    from statsmodels.tools.sm_exceptions import ConvergenceWarning

    d = df[[y, x, group]].dropna()
    n_obs, n_groups = len(d), int(d[group].nunique())
    base = {"model": f"{y} ~ {x} + (1 | {group})", "method": "REML", "n_obs": n_obs, "n_groups": n_groups,
            "converged": None, "warnings": []}
    if n_groups < 2:
        return _not_computed(f"needs at least 2 participants (got {n_groups})", MIXED_KEYS, **base)
    if d[x].nunique() < 2:
        return _not_computed(f"needs at least 2 values of {x}", MIXED_KEYS, **base)
    if _constant(d[y].to_numpy(dtype=float)):
        return _not_computed(f"no variance: every {y} is the same", MIXED_KEYS, **base)
    if n_obs < n_groups + 3:
        return _not_computed(f"too few observations ({n_obs}) for {n_groups} participants", MIXED_KEYS, **base)
    d = d.rename(columns={y: "y_", x: "x_", group: "g_"})
    d["g_"] = d["g_"].astype(str)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = smf.mixedlm("y_ ~ x_", d, groups=d["g_"]).fit(reml=True)
        except (ValueError, np.linalg.LinAlgError) as exc:
            return _not_computed(f"the model could not be fitted: {exc}", MIXED_KEYS, **base)
    notes = sorted({str(w.message).splitlines()[0] for w in caught
                    if issubclass(w.category, ConvergenceWarning | RuntimeWarning | UserWarning)})
    if not np.isfinite(fit.fe_params["x_"]) or not np.isfinite(fit.bse_fe["x_"]):
        return _not_computed("the fit gave no finite slope or standard error", MIXED_KEYS,
                             **{**base, "converged": bool(fit.converged), "warnings": notes})
    ci = fit.conf_int().loc["x_"]
    re_var = float(fit.cov_re.iloc[0, 0])
    return {"status": OK, "reason": "", **base, "converged": bool(fit.converged), "warnings": notes,
            "slope": _num(fit.fe_params["x_"]), "slope_se": _num(fit.bse_fe["x_"]),
            "z": _num(fit.tvalues["x_"]), "p": _num(fit.pvalues["x_"]),
            "ci_low": _num(ci.iloc[0]), "ci_high": _num(ci.iloc[1]),
            "intercept": _num(fit.fe_params["Intercept"]), "participant_variance": _num(re_var),
            "residual_variance": _num(fit.scale), "log_likelihood": _num(fit.llf)}


KRUSKAL_KEYS = ("H", "df", "p")


def kruskal(groups: Mapping[str, Sequence[float]]) -> dict:
    """Kruskal-Wallis H test of ordinal answers across groups (ties corrected)."""
    data = {k: _clean(v) for k, v in groups.items()}
    used = {k: v for k, v in data.items() if len(v)}
    base = {"test": "Kruskal-Wallis", "k": len(used), "N": sum(len(v) for v in used.values()),
            "groups": {g: len(v) for g, v in data.items()}}
    if len(used) < 2:
        return _not_computed(f"needs at least 2 groups with answers (got {len(used)})", KRUSKAL_KEYS, **base)
    if len(np.unique(np.concatenate(list(used.values())))) == 1:
        return _not_computed("all answers are equal", KRUSKAL_KEYS, **base)
    res = stats.kruskal(*used.values())
    return {"status": OK, "reason": "", **base, "H": _num(res.statistic), "df": len(used) - 1,
            "p": _num(res.pvalue)}


MANNWHITNEY_KEYS = ("U", "p", "median1", "median2")


def mannwhitney(a, b) -> dict:
    """Two-sided Mann-Whitney U test of ordinal answers, group a against group b (ties corrected)."""
    a, b = _clean(a), _clean(b)
    base = {"test": "Mann-Whitney", "n1": len(a), "n2": len(b)}
    if not len(a) or not len(b):
        return _not_computed(f"needs answers in both groups (got {len(a)} and {len(b)})", MANNWHITNEY_KEYS, **base)
    if len(np.unique(np.concatenate([a, b]))) == 1:
        return _not_computed("all answers are equal", MANNWHITNEY_KEYS, **base)
    res = stats.mannwhitneyu(a, b, alternative="two-sided")
    return {"status": OK, "reason": "", **base, "U": _num(res.statistic), "p": _num(res.pvalue),
            "median1": float(np.median(a)), "median2": float(np.median(b))}
