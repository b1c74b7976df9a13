"""Numbers and test results in words, as a results section states them; never "nan"."""

from __future__ import annotations

import math

AGENT_WORDS = {"human": "the human's", "robot": "the robot's"}
MISSING = "–"  # printed where a number does not exist (explained next to the table)


def is_number(x) -> bool:
    if x is None or isinstance(x, str):
        return False
    try:
        return not (math.isnan(float(x)) or math.isinf(float(x)))
    except (TypeError, ValueError):
        return False


def num(x, digits: int = 2) -> str:
    return f"{float(x):.{digits}f}".replace("-", "−") if is_number(x) else MISSING


def pct(x, digits: int = 0) -> str:
    return f"{100 * float(x):.{digits}f} %" if is_number(x) else MISSING


def df_text(df) -> str:
    if not is_number(df):
        return MISSING
    return f"{float(df):.0f}" if abs(float(df) - round(float(df))) < 1e-9 else f"{float(df):.1f}"


def p_text(p) -> str:
    if not is_number(p):
        return "p = " + MISSING
    if p < 0.001:
        return "p < .001"
    return "p = " + f"{p:.3f}".lstrip("0")


def alpha_text(a) -> str:
    """A robot condition in a sentence: "α = 0.6", or an adaptive condition by its label."""
    return f"the {a} robot" if isinstance(a, str) else f"α = {float(a):g}"


def road_text(road: str) -> str:
    return "both road lengths" if road == "all" else f"the {road} m road"


def significance(p, level: float) -> str:
    if not is_number(p):
        return ""
    return f"significant at the {level:g} level" if p < level else f"not significant at the {level:g} level"


def trials_text(n: int, participants: int) -> str:
    t = "trial" if n == 1 else "trials"
    p = "participant" if participants == 1 else "participants"
    return f"{n} {t} from {participants} {p}"


def ttest_sentence(student: dict, welch: dict, agent: str, level: float) -> str:
    a, b = student.get("alpha1"), student.get("alpha2")
    who = AGENT_WORDS[agent]
    if student["status"] != "ok":
        return (f"The t-test of {who} merge time at {alpha_text(a)} against {alpha_text(b)} was not computed: "
                f"{student['reason']}.")
    m1, m2 = student["mean1"], student["mean2"]
    rel = "shorter than" if m1 < m2 else ("longer than" if m1 > m2 else "the same as")
    s = (f"{who.capitalize()} merge time at {alpha_text(a)} (M = {num(m1)} s, SD = {num(student['sd1'])}, "
         f"{trials_text(student['n1'], student['n_participants1'])}) was {rel} at {alpha_text(b)} "
         f"(M = {num(m2)} s, SD = {num(student['sd2'])}, {trials_text(student['n2'], student['n_participants2'])}); "
         f"Student's unpaired t-test: t({df_text(student['df'])}) = {num(student['t'])}, {p_text(student['p'])}, "
         f"{significance(student['p'], level)}; Cohen's d = {num(student['cohen_d'])}, "
         f"Hedges' g = {num(student['hedges_g'])}; 95 % CI of the difference {num(student['ci_low'])} "
         f"to {num(student['ci_high'])} s.")
    if welch["status"] == "ok":
        s += (f" Welch's test, which does not assume equal variances: t({df_text(welch['df'])}) = "
              f"{num(welch['t'])}, {p_text(welch['p'])}.")
    return s


def anova_sentence(res: dict, welch: dict | None, what: str, level: float) -> str:
    """`what`: e.g. "the robot's merge time"; `welch` None when Welch's ANOVA was not run."""
    if res["status"] != "ok":
        return f"The one-way ANOVA of {what} across the selfishness factors was not computed: {res['reason']}."
    sig = res["p"] is not None and res["p"] < level
    s = (f"A one-way ANOVA {'found' if sig else 'did not find'} a significant effect of the selfishness factor on "
         f"{what} (at the {level:g} level): F({df_text(res['df1'])}, {df_text(res['df2'])}) = {num(res['F'])}, "
         f"{p_text(res['p'])}, η² = {num(res['eta_squared'])}, ω² = {num(res['omega_squared'])}; "
         f"{res['N']} trials in {res['k']} groups from {res.get('n_participants', 0)} participants.")
    if res.get("empty_groups"):
        s += " Factors without data, left out: " + ", ".join(f"α = {g}" for g in res["empty_groups"]) + "."
    if welch is None:
        return s
    if welch["status"] == "ok":
        s += (f" Welch's ANOVA: F({df_text(welch['df1'])}, {df_text(welch['df2'])}) = {num(welch['F'])}, "
              f"{p_text(welch['p'])}.")
    else:
        s += f" Welch's ANOVA was not computed: {welch['reason']}."
    return s


def mixed_sentence(res: dict, agent: str, level: float) -> str:
    who = AGENT_WORDS[agent]
    if res["status"] != "ok":
        return f"The mixed model of {who} merge time was not computed: {res['reason']}."
    s = (f"A linear mixed model of {who} merge time on α with a random intercept per participant "
         f"(REML, {res['n_obs']} trials from {res['n_groups']} participants) estimates a slope of "
         f"{num(res['slope'])} s per unit of α (SE = {num(res['slope_se'])}, z = {num(res['z'])}, "
         f"{p_text(res['p'])}, {significance(res['p'], level)}; 95 % CI {num(res['ci_low'])} to "
         f"{num(res['ci_high'])}); participant variance {num(res['participant_variance'], 3)} s², "
         f"residual variance {num(res['residual_variance'], 3)} s².")
    if not res.get("converged", True):
        s += " The fit did not converge; read it with care."
    elif res.get("warnings"):
        s += " Fitting warnings: " + "; ".join(res["warnings"]) + "."
    return s


def kruskal_sentence(res: dict, question: str, level: float) -> str:
    if res["status"] != "ok":
        return f"The Kruskal-Wallis test of the answers to {question} across the factors was not computed: " \
               f"{res['reason']}."
    verb = "differ significantly" if res["p"] < level else "do not differ significantly"
    return (f"The answers to {question} {verb} across the selfishness factors (at the {level:g} level; "
            f"Kruskal-Wallis H({res['df']}) = {num(res['H'])}, "
            f"{p_text(res['p'])}, {res['N']} answers).")


def versus_fixed_sentence(res: dict, level: str, what: str, level_sig: float) -> str:
    """Welch's t-test of `what` (e.g. "the human's merge time") of an adaptive condition against all
    fixed-alpha trials (analysis.results.adaptive_stats)."""
    if res["status"] != "ok":
        return f"Welch's t-test of {what} with the {level} robot against the fixed α was not computed: " \
               f"{res['reason']}."
    m1, m2 = res["mean1"], res["mean2"]
    rel = "lower than" if m1 < m2 else ("higher than" if m1 > m2 else "the same as")
    return (f"{what[0].upper()}{what[1:]} with the {level} robot (M = {num(m1)}, SD = {num(res['sd1'])}, "
            f"{trials_text(res['n1'], res['n_participants1'])}) was {rel} with the fixed α together "
            f"(M = {num(m2)}, SD = {num(res['sd2'])}, {trials_text(res['n2'], res['n_participants2'])}); "
            f"Welch's t-test: t({df_text(res['df'])}) = {num(res['t'])}, {p_text(res['p'])}, "
            f"{significance(res['p'], level_sig)}.")


def mannwhitney_sentence(res: dict, level: str, question: str, level_sig: float) -> str:
    """The Mann-Whitney U test of a question's answers with an adaptive condition against the fixed alphas."""
    if res["status"] != "ok":
        return f"The Mann-Whitney test of the answers to {question} with the {level} robot against the fixed α " \
               f"was not computed: {res['reason']}."
    return (f"The answers to {question} with the {level} robot (median {num(res['median1'])}, {res['n1']} answers) "
            f"against the fixed α (median {num(res['median2'])}, {res['n2']} answers): Mann-Whitney "
            f"U = {num(res['U'])}, {p_text(res['p'])}, {significance(res['p'], level_sig)}.")
