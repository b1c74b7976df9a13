"""The report: report.html (self-contained), figures/ (PNG and SVG), tables/ and stats.json.

report.html is rendered from the Jinja2 templates of analysis/templates/ (autoescaped, translatable).

    content = build_report(study, protocol)            # tables, statistics, cross-check (no files)
    paths = write_report(study, protocol, out_dir)     # everything written; returns the paths
"""

from __future__ import annotations

import base64
import functools
import html
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import jinja2
import numpy as np
import pandas as pd

from analysis import criticality as crit
from analysis import estimate, reaction
from analysis import figures as fg
from analysis import flow as participant_flow
from analysis import text as tx
from analysis.exclusions import AnalysedStudy
from analysis.measures import (
    AGENTS,
    ALL,
    adaptive_levels,
    agent_trace,
    alpha_levels,
    answer_distribution,
    by_alpha,
    condition_label,
    condition_levels,
    cross_check,
    failure_rate,
    goal_lanes,
    is_adaptive,
    questions,
    robot_condition,
    trial_ticks,
)
from analysis.partners import human_partner_stats, robot_partner_trials
from analysis.results import PAPER_COMPARISON, adaptive_key, alpha_key, compute_stats, ttest_key
from analysis.stats import NOT_COMPUTED
from server.provenance import provenance
from study_protocol.preregistration import preregistration_sha256
from study_protocol.schema import Protocol, Question

SIGNIFICANCE_LEVEL = 0.05


@dataclass
class ReportContent:
    by_alpha: pd.DataFrame
    failure_rate: pd.DataFrame
    answers: pd.DataFrame
    stats: dict
    cross_check: dict
    trajectories: list[tuple[str, int]]
    compare: tuple[float, float]
    level: float
    protocol_source: str = ""
    warnings: list[str] = field(default_factory=list)
    # the robot's estimate of the participant's selfishness (analysis/estimate.py); None without it
    by_level: pd.DataFrame | None = None
    versus_truth: pd.DataFrame | None = None
    # the reaction time to the robot's first lateral move, per trial (analysis/reaction.py; the raw input log)
    reaction: pd.DataFrame | None = None
    # view -> the same tables and tests on that view's trials; only when the data has more than one view
    by_view: dict[str, ViewBlock] = field(default_factory=dict)
    # the measured criticality per view, condition and measure (analysis/criticality.py), and Q2 against it
    criticality: pd.DataFrame | None = None
    perceived_safety: dict | None = None
    flow: pd.DataFrame | None = None  # the participant flow (analysis/flow.py)
    # language -> the main table (by_alpha) on the trials of that language's participants; only when the
    # participants took the study in more than one language (the protocol's [languages])
    by_language: dict[str, pd.DataFrame] = field(default_factory=dict)
    language_counts: dict[str, tuple[int, int]] = field(default_factory=dict)  # language -> (trials, participants)
    # human-human drives beside each alpha (analysis/partners.py); None without human-partner trials
    human_partners: dict | None = None


@dataclass
class ViewBlock:
    """The report's tables and the paper's tests on the trials of one view."""

    by_alpha: pd.DataFrame
    failure_rate: pd.DataFrame
    answers: pd.DataFrame
    stats: dict
    n_trials: int
    n_participants: int


def views_of(trials: pd.DataFrame) -> list[str]:
    """The views the analysed trials were driven in, the paper's (top-down) first."""
    present = set(trials["view"]) if "view" in trials.columns and len(trials) else {"top-down"}
    return sorted(present, key=lambda v: (v != "top-down", v))


def _by_view(protocol: Protocol, trials: pd.DataFrame, compare: tuple[float, float]) -> dict[str, ViewBlock]:
    views = views_of(trials)
    if len(views) < 2:
        return {}  # one view: the report is the paper's, nothing added
    out = {}
    for v in views:
        t = trials[trials["view"] == v]
        out[v] = ViewBlock(by_alpha=by_alpha(protocol, t), failure_rate=failure_rate(protocol, t),
                           answers=answer_distribution(protocol, t), stats=compute_stats(protocol, t, compare=compare),
                           n_trials=len(t), n_participants=int(t["participant_id"].nunique()))
    return out


def trial_languages(study: AnalysedStudy) -> pd.Series:
    """Each analysed trial's participant's language (participants.language; "" where not recorded)."""
    parts = study.participants
    if "language" not in parts.columns or not len(study.trials):
        return pd.Series([""] * len(study.trials), index=study.trials.index, dtype=object)
    langs = parts.set_index("participant_id")["language"].fillna("").astype(str)
    return study.trials["participant_id"].map(langs).fillna("").astype(str)


def _by_language(protocol: Protocol, study: AnalysedStudy, content: ReportContent) -> None:
    lang = trial_languages(study)
    present = sorted(set(lang))
    if len(present) < 2:
        return  # one language: nothing added
    for code in present:
        t = study.trials[lang == code]
        name = code or "unknown"
        content.by_language[name] = by_alpha(protocol, t)
        content.language_counts[name] = (len(t), int(t["participant_id"].nunique()))
    content.stats["by_language"] = {k: {"trials": n, "participants": p}
                                    for k, (n, p) in content.language_counts.items()}


def simulated_only(study: AnalysedStudy) -> int:
    """How many trials the exclusion of simulated data removed when they were all there was to analyse
    (every trial simulated, e.g. a pilot with `merge-study virtual-study`); 0 otherwise."""
    if study.n_trials or study.include_simulated:
        return 0
    return sum(step.trials for step in study.exclusions if step.rule in ("simulated", "pilot"))


SIMULATED_ONLY = ("No trial analysed: all {n} trials left after the earlier exclusions are simulated (virtual "
                  "study or session bots), which the protocol's exclusion rules leave out. To analyse them, add "
                  "--include-simulated to merge-study report (on the admin page: the report with simulated "
                  "data).")


def default_trajectories(study: AnalysedStudy, protocol: Protocol) -> list[tuple[str, int]]:
    """One trial per robot condition (selfishness factor, then adaptive robot), with ticks: the first (by
    participant, index) in which both agents succeeded, else the first that completed, else the first."""
    if not len(study.ticks):
        return []
    with_ticks = set(map(tuple, study.ticks[["participant_id", "trial_index"]].drop_duplicates().to_numpy()))
    chosen = []
    cond = robot_condition(study.trials)
    for a in condition_levels(protocol, study.trials):
        rows = study.trials[cond == a]
        rows = rows[[(p, i) in with_ticks for p, i in zip(rows["participant_id"], rows["trial_index"], strict=True)]]
        if not len(rows):
            continue
        rank = (~(rows["human_success"].astype(bool) & rows["robot_success"].astype(bool))).astype(int) * 2 \
            + (rows["outcome"] != "completed").astype(int)
        best = rows.assign(_rank=rank).sort_values(["_rank", "participant_id", "trial_index"]).iloc[0]
        chosen.append((str(best["participant_id"]), int(best["trial_index"])))
    return chosen


def build_report(study: AnalysedStudy, protocol: Protocol, *, compare: tuple[float, float] = PAPER_COMPARISON,
                 trajectories: list[tuple[str, int]] | None = None, level: float = SIGNIFICANCE_LEVEL,
                 protocol_source: str = "") -> ReportContent:
    # every table holds the adaptive conditions as levels after the fixed alphas; compute_stats runs the
    # tests over alpha on the fixed-alpha trials only and compares each adaptive level against them.
    # Human-human drives (issue 29) have their own section; everything else is over the robot's trials.
    human_partners = human_partner_stats(protocol, study.trials, study.ticks)
    study = robot_study(study)
    trials = study.trials
    chosen = default_trajectories(study, protocol) if trajectories is None else list(trajectories)
    content = ReportContent(
        by_alpha=by_alpha(protocol, trials), failure_rate=failure_rate(protocol, trials),
        answers=answer_distribution(protocol, trials), stats=compute_stats(protocol, trials, compare=compare),
        cross_check=cross_check(trials, study.ticks), trajectories=chosen, compare=compare, level=level,
        protocol_source=protocol_source, by_view=_by_view(protocol, trials, compare),
    )
    if "estimate_mean" in study.ticks.columns and study.ticks["estimate_mean"].notna().any():
        content.by_level = estimate.by_level(protocol, trials)
        if "human_alpha" in study.participants.columns:
            vs = estimate.versus_truth(study.participants, study.ticks)
            content.versus_truth = vs if len(vs) else None
    if content.by_view:
        content.stats["by_view"] = {v: b.stats for v, b in content.by_view.items()}
    rows = crit.distribution_rows(protocol, trials)
    content.criticality = pd.DataFrame(rows)
    content.perceived_safety = crit.perceived_safety(protocol, trials)
    content.stats["criticality"] = {"distribution": rows,
                                    "perceived_safety": content.perceived_safety}
    content.flow = participant_flow.flow_table(study)
    _by_language(protocol, study, content)
    content.stats["meta"] = _meta(study, protocol, content)
    content.stats["meta"]["flow"] = content.flow.astype(object).where(content.flow.notna(), None).to_dict("records")
    _reaction(study, protocol, content)
    _mark_planned(protocol, content.stats)
    if human_partners is not None:  # a new key: a robot-only export's stats.json is as before
        content.human_partners = human_partners
        content.stats["human_partners"] = human_partners
    return content


def robot_study(study: AnalysedStudy) -> AnalysedStudy:
    """The study's trials the robot drove the other car in (robot and fallback: analysis/partners.py); the
    study itself when it has no human-human drive."""
    trials = robot_partner_trials(study.trials)
    return study if trials is study.trials else replace(study, trials=trials.reset_index(drop=True))


def _reaction(study: AnalysedStudy, protocol: Protocol, content: ReportContent) -> None:
    """The reaction time to the robot's first lateral move (analysis/reaction.py), per trial and per alpha."""
    events = reaction.read_key_events(study.source)
    content.reaction = reaction.reaction_times(study.trials, study.ticks, events)
    table = reaction.by_condition(content.reaction, condition_levels(protocol, study.trials))
    content.stats["reaction_time"] = {
        "definition": "from the tick of the robot's first lateral move to the participant's first key event after "
                      "it, on the trial's clock [s] (analysis/reaction.py)",
        "key_events": int(len(events)),
        "by_condition": table.astype(object).where(table.notna(), None).to_dict("records"),
    }


def _mark_planned(protocol: Protocol, stats: dict) -> None:
    """With a preregistration, every test gets `analysis`: "planned" (a pooled test the preregistration
    names) or "exploratory" (every other, the per-road-length and per-view ones included), and stats.json
    a `preregistration` block. Without one nothing is marked: no test was planned in the protocol."""
    pre = protocol.preregistration
    if pre is None:
        stats["preregistration"] = None
        return
    planned = set(pre.planned_tests)

    def mark(block: dict, pooled: bool) -> None:
        for key, value in block.items():
            if isinstance(value, dict) and "status" in value:
                value["analysis"] = "planned" if pooled and key in planned else "exploratory"

    mark(stats, True)
    for block in stats.get("by_road_length", {}).values():
        mark(block, False)
    for block in stats.get("by_view", {}).values():
        mark(block, False)
        for sub in block.get("by_road_length", {}).values():
            mark(sub, False)
    stats["preregistration"] = {
        "planned_tests": list(pre.planned_tests),
        "not_computed": [t for t in pre.planned_tests if t not in stats],
        "sha256": preregistration_sha256(protocol),
        "sample_size": pre.sample_size, "power": pre.power, "alpha": pre.alpha,
    }


def test_rows(content: ReportContent) -> list[dict]:
    """One row per pooled test of stats.json (tables/tests.csv): its key, the mark (planned, exploratory;
    empty without a preregistration), status and p."""
    return [{"test": key, "analysis": value.get("analysis", ""), "status": value["status"], "p": value.get("p")}
            for key, value in content.stats.items() if isinstance(value, dict) and "status" in value]


def _estimate_paths(study: AnalysedStudy) -> list[tuple[str, pd.DataFrame]]:
    """E[alpha_H] over the first drive (with an estimate) of each alpha level."""
    lv = robot_condition(study.trials)
    out = []
    for level in dict.fromkeys(lv):
        for _, tr in study.trials[lv == level].iterrows():
            path = estimate.trajectory(study.ticks, tr["trial_id"]) if "trial_id" in study.trials.columns else []
            if len(path):
                name = level if isinstance(level, str) else f"α {float(level):g}"
                out.append((f"{name} (participant {str(tr['participant_id'])[:8]}, trial {tr['trial_index']})", path))
                break
    return out


def _levels(content: ReportContent) -> dict:
    """The section of the robot's estimate: measures per alpha level (adaptive ones beside the fixed
    alphas) and, for simulated participants of known alpha_H, the estimate against the truth."""
    rows = []
    for r in content.by_level.to_dict("records"):  # not iterrows: it makes a row of numbers all floats
        level = r["level"] if isinstance(r["level"], str) else f"{float(r['level']):g}"
        rows.append([level, _count(r["n_trials"]), _mse(r["human_reward_mean"], r["human_reward_se"]),
                     _mse(r["robot_reward_mean"], r["robot_reward_se"]),
                     _mse(r["human_merge_time_mean_s"], r["human_merge_time_se_s"], " s"),
                     _mse(r["robot_merge_time_mean_s"], r["robot_merge_time_se_s"], " s"),
                     _count(r["collision"])])
    out = {"by_level": Table(["α level", "trials", "human reward", "robot reward", "human merge time",
                              "robot merge time", "collisions"], rows, cls="by-level"), "versus_truth": None}
    if content.versus_truth is not None:
        rows = [[f"{r['human_alpha']:g}", _count(r["n_drives"]), f"{r['estimate_mean']:.2f}",
                 "–" if r["estimate_sd"] is None or pd.isna(r["estimate_sd"]) else f"{r['estimate_sd']:.2f}",
                 f"{100 * r['within']:.0f} %"] for r in content.versus_truth.to_dict("records")]
        out["versus_truth"] = Table(["true αH", "drives", f"mean E[αH] at {estimate.AT_S:g} s", "SD",
                                     f"within {estimate.WITHIN:g}"], rows, cls="estimate-truth")
    return out


def _meta(study: AnalysedStudy, protocol: Protocol, content: ReportContent) -> dict:
    return {
        "study": protocol.study.name,
        "protocol": content.protocol_source,
        "source": study.source,
        "generated_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "n_participants_exported": study.n_participants_exported,
        "n_trials_exported": study.n_trials_exported,
        "n_participants_analysed": study.n_participants,
        "n_trials_analysed": study.n_trials,
        "exclusions": [s.__dict__ for s in study.exclusions],
        "include_simulated": study.include_simulated,
        "require_driving_licence": study.require_driving_licence,
        "alphas": [float(a) for a in alpha_levels(protocol, study.trials)],
        **({"adaptive_levels": adaptive, "n_adaptive_trials": int(is_adaptive(study.trials).sum())}
           if (adaptive := adaptive_levels(protocol, study.trials)) else {}),
        "comparison_alphas": list(content.compare),
        "significance_level": content.level,
        "merge_times": "of the agent's successful, analysed trials (server.sim.measures)",
        "standard_errors": "over trials",
        "cross_check": {"checked": content.cross_check["checked"],
                        "mismatches": len(content.cross_check["mismatches"]),
                        "without_ticks": content.cross_check["without_ticks"]},
        "provenance": _provenance(study),
        "safety": _safety_layers(study),
        "views": views_of(study.trials),
        "collisions": "a collision ends the trial and is a failure of both agents; collided trials have no "
                      "merge time and so leave the merge-time tests",
    }


_LAYER_WORDS = {"none": "off (the planner as published)", "unrecorded": "not recorded (trials stored before the layer)",
                "viable": "viable (the robot keeps a way out whatever the human does)",
                "one-step": "one-step (collision-free for one planner step)"}


def _safety_layers(study: AnalysedStudy) -> list[str]:
    """The safety layers the analysed trials ran with ("unrecorded": trials stored before the layer)."""
    if "safety" not in study.trials:
        return ["unrecorded"] if len(study.trials) else []
    return sorted({str(s) if isinstance(s, str) and s else "unrecorded" for s in study.trials["safety"]})


def _provenance(study: AnalysedStudy) -> dict:
    """The code that made this report, and the code that created each study of the data (studies.csv;
    None where the export does not say)."""
    def cell(row, col: str) -> str | None:
        value = row.get(col)
        return None if value is None or (isinstance(value, float) and np.isnan(value)) else str(value)

    return {"report": provenance(),
            "studies": [{"study_id": cell(r, "study_id"), "software_version": cell(r, "software_version"),
                         "software_commit": cell(r, "software_commit")}
                        for r in study.studies.to_dict("records")]}


# --- files -----------------------------------------------------------------------------------------

def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o):
    """Replace NaN/inf floats anywhere in a nested structure by None (stats.json has no NaN)."""
    if isinstance(o, dict):
        return {str(k): _finite(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_finite(v) for v in o]
    if isinstance(o, float | np.floating):
        return float(o) if np.isfinite(o) else None
    return o


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)[:60]


def _road_suffix(road: str) -> str:
    return "" if road == ALL else f"_road{road}m"


def _road_title(road: str) -> str:
    return "both roads" if road == ALL else f"{road} m road"


def _make_figures(study: AnalysedStudy, protocol: Protocol, content: ReportContent, fig_dir: Path
                  ) -> dict[str, list[fg.SavedFigure]]:
    """Figures grouped by report section."""
    out: dict[str, list[fg.SavedFigure]] = {"measures": [], "failure": [], "answers": [], "trajectories": [],
                                            "estimate": [], "criticality": [], "flow": []}
    t = "Participant flow: joined, left (and why), drove, excluded (by rule) and analysed"
    out["flow"].append(fg.save(fg.flow_figure(content.flow, t), fig_dir, "participant_flow", t))
    t = "Perceived safety (Q2) against the time margin (least of min TTC, headway and PET), per view"
    d = study.trials.assign(risk_ttc_s=crit.risk_ttc(study.trials))
    out["criticality"].append(fg.save(fg.perceived_safety_figure(d, crit.views_of(study.trials), t,
                                                                 q2_options=questions(protocol)[1][1].options
                                                                 if len(questions(protocol)) > 1 else []),
                                      fig_dir, "q2_vs_ttc", t))
    if content.by_level is not None:
        t = "The robot's estimate of the participant's selfishness over a drive (first drive per α level)"
        out["estimate"].append(fg.save(fg.estimate_figure(_estimate_paths(study), t), fig_dir,
                                       "estimate_trajectories", t))
    roads = list(dict.fromkeys(content.by_alpha["road_length_m"]))
    for road in roads:
        block = content.by_alpha[content.by_alpha["road_length_m"] == road]
        sfx, rt = _road_suffix(road), _road_title(road)
        t = f"Reward per selfishness factor ({rt}; mean ± SE over trials)"
        out["measures"].append(fg.save(fg.measure_by_alpha(block, "reward", "trial reward", t), fig_dir,
                                       f"reward_by_alpha{sfx}", t))
        t = f"Merge time per selfishness factor ({rt}; successful trials, mean ± SE)"
        out["measures"].append(fg.save(fg.measure_by_alpha(block, "merge_time", "merge time [s]", t), fig_dir,
                                       f"merge_time_by_alpha{sfx}", t))
        fblock = content.failure_rate[content.failure_rate["road_length_m"] == road]
        t = f"Failure rate per selfishness factor ({rt})"
        out["failure"].append(fg.save(fg.failure_rate_figure(fblock, t), fig_dir, f"failure_rate{sfx}", t))
        for col, q in questions(protocol):
            ablock = content.answers[(content.answers["question"] == col) & (content.answers["road_length_m"] == road)]
            t = f"{col.upper()}: {q.text} ({rt})"
            out["answers"].append(fg.save(fg.answers_figure(ablock, q, t), fig_dir, f"{col}_by_alpha{sfx}", t))
    for pid, idx in content.trajectories:
        row = study.trials[(study.trials["participant_id"] == pid) & (study.trials["trial_index"] == idx)]
        tk = trial_ticks(study.ticks, pid, idx)
        if not len(row) or not len(tk):
            content.warnings.append(f"Trajectory of participant {pid}, trial {idx}: no analysed trial with ticks.")
            continue
        tr = row.iloc[0]
        goals = goal_lanes(tr)
        if goals is None:
            content.warnings.append(f"Trajectory of participant {pid}, trial {idx}: start lanes not exported.")
            continue
        traces = {a: agent_trace(tk, a, goals[a], float(tr["road_length_m"])) for a in AGENTS}
        cond = robot_condition(row).iloc[0]
        robot = (f"{cond} (α {float(tr['alpha']):g} at the start)" if isinstance(cond, str)
                 else f"α = {float(tr['alpha']):g}")
        t = f"Participant {pid}, trial {idx}: {robot}, {float(tr['road_length_m']):g} m road, outcome {tr['outcome']}"
        fig = fg.trajectory_figure(traces, protocol.road.lane_width_m, protocol.road.lanes, t)
        out["trajectories"].append(fg.save(fig, fig_dir, f"trajectory_{_safe_name(pid)}_{idx}", t))
    return out


def write_report(study: AnalysedStudy, protocol: Protocol, out_dir: str | Path, *,
                 compare: tuple[float, float] = PAPER_COMPARISON, trajectories: list[tuple[str, int]] | None = None,
                 level: float = SIGNIFICANCE_LEVEL, protocol_source: str = "",
                 gettext: Callable[[str], str] | None = None,
                 ngettext: Callable[[str, str, int], str] | None = None) -> dict[str, Path]:
    """Write report.html, figures/, tables/*.csv and stats.json under out_dir; return their paths.

    Images left in out_dir/figures by an earlier report are removed first. `gettext` / `ngettext`
    translate report.html's template text (`render_html`; default: English)."""
    out = Path(out_dir)
    (out / "tables").mkdir(parents=True, exist_ok=True)
    content = build_report(study, protocol, compare=compare, trajectories=trajectories, level=level,
                           protocol_source=protocol_source)
    study = robot_study(study)  # the figures and the page's other sections: the robot's trials
    for stale in [*(out / "figures").glob("*.png"), *(out / "figures").glob("*.svg")]:
        stale.unlink()  # figures of an earlier report into the same directory would mislead
    figs = _make_figures(study, protocol, content, out / "figures")
    paths = {
        "by_alpha": out / "tables" / "by_alpha.csv",
        "failure_rate": out / "tables" / "failure_rate.csv",
        "answers": out / "tables" / "answers.csv",
        "exclusions": out / "tables" / "exclusions.csv",
        "stats": out / "stats.json",
        "report": out / "report.html",
        "figures": out / "figures",
    }
    if content.by_view:
        for name in ("by_alpha", "failure_rate", "answers"):
            paths[f"{name}_by_view"] = out / "tables" / f"{name}_by_view.csv"
            pd.concat([getattr(b, name).assign(view=v) for v, b in content.by_view.items()],
                      ignore_index=True).to_csv(paths[f"{name}_by_view"], index=False)
    if content.by_language:
        paths["by_alpha_by_language"] = out / "tables" / "by_alpha_by_language.csv"
        pd.concat([b.assign(language=k) for k, b in content.by_language.items()],
                  ignore_index=True).to_csv(paths["by_alpha_by_language"], index=False)
    paths["flow"] = out / "tables" / "flow.csv"
    content.flow.to_csv(paths["flow"], index=False)
    paths["tests"] = out / "tables" / "tests.csv"
    pd.DataFrame(test_rows(content), columns=["test", "analysis", "status", "p"]).to_csv(paths["tests"], index=False)
    paths["criticality"] = out / "tables" / "criticality.csv"
    content.criticality.to_csv(paths["criticality"], index=False)
    paths["perceived_safety"] = out / "tables" / "perceived_safety.csv"
    pd.DataFrame(content.perceived_safety["by_condition"]).to_csv(paths["perceived_safety"], index=False)
    content.by_alpha.to_csv(paths["by_alpha"], index=False)
    content.failure_rate.to_csv(paths["failure_rate"], index=False)
    content.answers.to_csv(paths["answers"], index=False)
    paths["reaction_time"] = out / "tables" / "reaction_time.csv"
    content.reaction.to_csv(paths["reaction_time"], index=False)
    pd.DataFrame([s.__dict__ for s in study.exclusions],
                 columns=["rule", "description", "participants", "trials"]).to_csv(paths["exclusions"], index=False)
    paths["stats"].write_text(json.dumps(_finite(content.stats), indent=2, allow_nan=False, default=_json_default)
                              + "\n", encoding="utf-8")
    paths["report"].write_text(render_html(study, protocol, content, figs, gettext=gettext, ngettext=ngettext),
                               encoding="utf-8")
    return paths


# --- HTML ------------------------------------------------------------------------------------------
# report.html is rendered from the Jinja2 templates in analysis/templates/ (report.html.j2 and the macros
# of _macros.html.j2); this part gives them the report's numbers as text (tables as rows of cells, the
# sentences of analysis/text.py). Escaping is on for every template (autoescape), with html.escape's
# entities (`&quot;`, `&#x27;`): what the data holds (a participant's id, a study's name, a label) is
# text, never markup. The templates' own text is marked for translation (the i18n extension); the
# gettext callables default to English (the msgid itself).

TEMPLATES = "templates"  # analysis/templates/, shipped as package data (pyproject.toml)


class _Html(str):
    """Markup the templates must not escape again (a rendered macro's output is one already)."""

    def __html__(self) -> str:
        return self


def _finalize(value):
    """Every `{{ value }}` of the templates: markup stays, anything else is escaped as `html.escape` does."""
    return value if hasattr(value, "__html__") else _Html(html.escape(str(value), quote=True))


def _png64(f: fg.SavedFigure) -> str:
    return base64.b64encode(f.png.read_bytes()).decode("ascii")


@functools.cache
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.PackageLoader("analysis", TEMPLATES),
                             autoescape=jinja2.select_autoescape(default=True, default_for_string=True),
                             finalize=_finalize, extensions=["jinja2.ext.i18n"], trim_blocks=True,
                             lstrip_blocks=True, undefined=jinja2.StrictUndefined, keep_trailing_newline=False)
    env.filters["png64"] = _png64
    env.filters["text"] = _finalize  # a value for a {% trans %} block's variables, escaped as above
    return env


def _english(message: str) -> str:
    return message


def _english_plural(singular: str, plural: str, n: int) -> str:
    return singular if n == 1 else plural


@dataclass
class Table:
    """One table of the page: its header, its rows of cells (text), how many columns are left-aligned
    and its class."""

    header: list[str]
    rows: list[list[str]]
    left: int = 1
    cls: str = ""


def _count(n) -> str:
    """A count as a table prints it: a whole number ("4", never "4.0"), "–" where there is none."""
    return tx.MISSING if n is None or (isinstance(n, float) and np.isnan(n)) else str(int(n))


def _mse(m, se, unit: str = "") -> str:
    if not tx.is_number(m):
        return tx.MISSING
    return f"{tx.num(m)} ± {tx.num(se)}{unit}" if tx.is_number(se) else f"{tx.num(m)}{unit} (no SE)"


def _by_alpha_table(block: pd.DataFrame) -> Table:
    header = ["α", "trials", "participants", "human reward", "robot reward",
              "human merge time [s] (trials/participants)", "robot merge time [s] (trials/participants)"]
    rows = []
    for r in block.itertuples(index=False):
        r = r._asdict()
        rows.append([condition_label(r["alpha"]), _count(r["n_trials"]), _count(r["n_participants"]),
                     _mse(r["human_reward_mean"], r["human_reward_se"]), _mse(r["robot_reward_mean"],
                                                                              r["robot_reward_se"]),
                     *[f"{_mse(r[f'{a}_merge_time_mean_s'], r[f'{a}_merge_time_se_s'])} "
                       f"({_count(r[f'{a}_success_n'])}/{_count(r[f'{a}_merge_participants'])})"
                       for a in AGENTS]])
    return Table(header, rows, cls="by-alpha")


def _failure_table(block: pd.DataFrame) -> Table:
    header = ["α", "trials", "participants", "human failed", "robot failed", "both failed", "collision",
              "caused by robot / human / both"]
    rows = []
    for r in block.itertuples(index=False):
        r = r._asdict()
        a = "all" if r["alpha"] == ALL else condition_label(r["alpha"])
        cells = [f"{tx.pct(r[f'{k}_rate'])} ({_count(r[k])})" if r["n_trials"] else tx.MISSING
                 for k in ("human_failed", "robot_failed", "both_failed", "collision")]
        causes = " / ".join(_count(r.get(f"collision_{w}", 0)) for w in ("robot", "human", "both"))
        rows.append([a, _count(r["n_trials"]), _count(r["n_participants"]), *cells, causes])
    return Table(header, rows, cls="failure-rate")


def _answers_table(block: pd.DataFrame, q: Question) -> Table:
    header = ["α", "answered", "participants", *[o.label for o in q.options]]
    rows = []
    for r in block.itertuples(index=False):
        r = r._asdict()
        n = r["n_answered"]
        cells = [f"{_count(r[f'n_{o.value}'])} ({tx.pct(r[f'n_{o.value}'] / n)})" if n else tx.MISSING
                 for o in q.options]
        rows.append([condition_label(r["alpha"]), _count(n), _count(r["n_participants"]), *cells])
    return Table(header, rows, cls="answers")


def condition_notes(block: pd.DataFrame, road: str) -> list[str]:
    """What a reader must know about the numbers of one road block: empty or thin conditions."""
    notes = []
    where = tx.road_text(road)
    for r in block.itertuples(index=False):
        r = r._asdict()
        a = tx.alpha_text(r["alpha"])
        if r["n_trials"] == 0:
            notes.append(f"{a} on {where}: no analysed trials, so no reward, merge time or failure rate.")
            continue
        if r["n_participants"] == 1:
            trials = "1 trial" if r["n_trials"] == 1 else f"{r['n_trials']} trials"
            notes.append(f"{a} on {where}: every number rests on a single participant ({trials}).")
        if r["n_trials"] == 1:
            notes.append(f"{a} on {where}: a single trial, so the reward has no standard error.")
        for agent in AGENTS:
            n_ok = r[f"{agent}_success_n"]
            if n_ok == 0:
                notes.append(f"{a} on {where}: no successful trials of the {agent}, so no {agent} merge time.")
            elif n_ok == 1:
                notes.append(f"{a} on {where}: a single successful trial of the {agent}, so its merge time has "
                             "no standard error.")
    return notes


def _answers_notes(block: pd.DataFrame, q: Question, col: str, road: str) -> list[str]:
    qid = col
    notes = []
    answered = block[block["n_answered"] > 0]
    if not len(answered):
        return [f"{qid.upper()} on {tx.road_text(road)}: no answers."]
    totals = {o.label: int(answered[f"n_{o.value}"].sum()) for o in q.options}
    used = [label for label, n in totals.items() if n]
    if len(used) == 1:
        notes.append(f"{qid.upper()} on {tx.road_text(road)}: all {sum(totals.values())} answers were "
                     f"“{used[0]}”.")
    if int(block["n_other"].sum()):
        notes.append(f"{qid.upper()} on {tx.road_text(road)}: {int(block['n_other'].sum())} answers are not "
                     "options of the protocol and are not shown.")
    return notes


def _results_text(stats_block: dict, protocol: Protocol, content: ReportContent) -> list[str]:
    level = content.level
    paras = []
    for a, b in dict.fromkeys([PAPER_COMPARISON, tuple(content.compare)]):
        for agent in ("human", "robot"):
            paras.append(tx.ttest_sentence(stats_block[ttest_key(agent, a, b)],
                                           stats_block[ttest_key(agent, a, b, True)], agent, level))
    for agent in ("robot", "human"):
        paras.append(tx.anova_sentence(stats_block[f"{agent}_merge_anova_alpha"],
                                       stats_block[f"{agent}_merge_welch_anova_alpha"],
                                       f"{tx.AGENT_WORDS[agent]} merge time", level))
    for agent in AGENTS:
        paras.append(tx.anova_sentence(stats_block[f"{agent}_reward_anova_alpha"], None,
                                       f"{tx.AGENT_WORDS[agent]} trial reward", level))
    for agent in AGENTS:
        paras.append(tx.mixed_sentence(stats_block[f"{agent}_merge_mixedlm_alpha"], agent, level))
    for col, q in questions(protocol):
        paras.append(tx.kruskal_sentence(stats_block[f"{col}_kruskal_alpha"], f"{col.upper()} (“{q.text}”)",
                                         level))
    paras.extend(_adaptive_text(stats_block, protocol, content))
    return paras


def _adaptive_text(stats_block: dict, protocol: Protocol, content: ReportContent) -> list[str]:
    """With adaptive conditions: which tests leave them out, and each one against the fixed alphas."""
    levels = content.stats.get("adaptive_levels", [])
    if not levels:
        return []
    paras = [f"The tests above are over α as a number, so they use the fixed-α trials only; the adaptive "
             f"condition{'s' if len(levels) > 1 else ''} {', '.join(levels)} (whose robot's α followed its "
             "estimate of the participant's selfishness) are left out of them. Each adaptive condition is "
             "compared below against all fixed-α trials together: Welch's t-test of merge time and reward, the "
             "Mann-Whitney U test of the answers."]
    for lv in levels:
        for agent in AGENTS:
            for kind, what in (("merge", "merge time"), ("reward", "trial reward")):
                key = adaptive_key(f"{agent}_{kind}_welch", lv)
                if key in stats_block:
                    paras.append(tx.versus_fixed_sentence(stats_block[key], lv,
                                                          f"{tx.AGENT_WORDS[agent]} {what}", content.level))
        for col, _ in questions(protocol):
            key = adaptive_key(f"{col}_mannwhitney", lv)
            if key in stats_block:
                paras.append(tx.mannwhitney_sentence(stats_block[key], lv, col.upper(), content.level))
    return paras


def _exclusions(study: AnalysedStudy) -> dict:
    rows = [[s.description, s.rule, _count(s.trials), _count(s.participants)] for s in study.exclusions]
    return {"table": Table(["rule", "id", "trials excluded", "participants excluded entirely"], rows, left=2,
                           cls="exclusions"),
            "exported": tx.trials_text(study.n_trials_exported,
                                       study.n_participants_exported).replace(" from ", " of "),
            "analysed": tx.trials_text(study.n_trials, study.n_participants).replace(" from ", " of "),
            "verb": "is" if study.n_trials == 1 else "are", "notes": list(study.notes)}


def _cross_check(cc: dict) -> dict:
    rows = [[str(m["participant_id"]), str(m["trial_index"]), m["agent"], str(m["exported_success"]),
             str(m["ticks_success"]), tx.num(m["exported_merge_time_s"]), tx.num(m["ticks_merge_time_s"])]
            for m in cc["mismatches"][:20]]
    return {"cc": cc, "n_mismatches": len(cc["mismatches"]),
            "table": Table(["participant", "trial", "agent", "success (export)", "success (ticks)",
                            "merge (export)", "merge (ticks)"], rows, left=3)}


_VIEW_TITLES = {"top-down": "Top-down view", "first-person": "First-person view"}


def _view_title(view: str) -> str:
    return _VIEW_TITLES.get(view, view)


def _stat(x, digits: int = 2) -> str:
    return tx.num(x, digits) if tx.is_number(x) else tx.MISSING


def _criticality(content: ReportContent, figs: list[fg.SavedFigure]) -> dict:
    """Measured criticality per view and condition, and Q2 (perceived safety) against it."""
    dist, ps = content.criticality, content.perceived_safety
    views = []
    for view in dict.fromkeys(dist["view"]):
        block = dist[dist["view"] == view]
        header = ["α", "trials (with measures)", *[f"{label} [{unit}]" for _, label, unit in crit.MEASURES],
                  f"TTC < {crit.TTC_CRITICAL_S:g} s"]
        rows = []
        for level in dict.fromkeys(block["alpha"]):
            rs = {r["measure"]: r for r in block[block["alpha"] == level].to_dict("records")}
            first = rs[crit.COLUMNS[0]]
            cells = []
            for col in crit.COLUMNS:
                r = rs[col]
                cells.append(tx.MISSING if not r["n_defined"] else
                             f"{_stat(r['median'])} [{_stat(r['q1'])}, {_stat(r['q3'])}] ({_count(r['n_defined'])})")
            share = first.get("ttc_critical_share")
            rows.append([ALL if level == crit.ALL else condition_label(level),
                         f"{_count(first['n_trials'])} ({_count(first['n_computed'])})", *cells,
                         f"{tx.pct(share)} ({_count(first['n_ttc_critical'])})" if tx.is_number(share) else tx.MISSING])
        views.append({"title": None if view == crit.ALL else _view_title(view),
                      "table": Table(header, rows, cls="criticality")})
    rows = []
    for view, r in ps["by_view"].items():
        rows.append([ALL if view == crit.ALL else _view_title(view), _count(r["n"]),
                     _count(r["n_participants"]), _stat(r["rho"], 3),
                     f"[{_stat(r['ci_low'], 3)}, {_stat(r['ci_high'], 3)}]", _stat(r["p"], 4), _stat(r["q2_mean"]),
                     _stat(r["risk_ttc_median_s"]), r["reason"] or ""])
    by_view = Table(["view", "trials", "participants", "Spearman ρ", "95 % CI", "p", "mean Q2",
                     "median time margin [s]", "note"], rows, cls="perceived-safety")
    rows = [[ALL if r["view"] == crit.ALL else _view_title(r["view"]), condition_label(r["alpha"]),
             _count(r["n"]), _stat(r["rho"], 3), f"[{_stat(r['ci_low'], 3)}, {_stat(r['ci_high'], 3)}]",
             _stat(r["p"], 4), _stat(r["q2_mean"]), _stat(r["risk_ttc_median_s"])] for r in ps["by_condition"]]
    by_condition = Table(["view", "α", "trials", "Spearman ρ", "95 % CI", "p", "mean Q2", "median time margin [s]"],
                         rows, left=2, cls="perceived-safety-by-alpha")
    m = ps["view_moderation"]
    moderation = {"m": m}
    if m["status"] == "ok":
        ref, other = m["views"]
        moderation.update(
            ref=ref, other=other,
            verdict="does" if m["p"] is not None and m["p"] < content.level else "does not detectably",
            slope_reference=_stat(m["slope_reference"], 3), slope_other=_stat(m["slope_other"], 3),
            interaction=_stat(m["interaction"], 3), interaction_se=_stat(m["interaction_se"], 3),
            ci_low=_stat(m["ci_low"], 3), ci_high=_stat(m["ci_high"], 3), z=_stat(m["z"]), p=_stat(m["p"], 4))
    return {"ps": ps, "views": views, "by_view": by_view, "by_condition": by_condition, "moderation": moderation,
            "figs": figs}


def _reaction_section(content: ReportContent) -> dict:
    info = content.stats.get("reaction_time") or {}
    rows = [[r["condition"], _count(r["trials_with_move"]), _count(r["responses"]), _stat(r["median_s"], 3),
             _stat(r["mean_s"], 3), _stat(r["sd_s"], 3)] for r in info.get("by_condition", [])]
    return {"key_events": bool(info.get("key_events")),
            "table": Table(["α level", "trials with a move", "responses", "median [s]", "mean [s]", "SD [s]"], rows,
                           cls="reaction-time")}


def _by_view_blocks(protocol: Protocol, content: ReportContent) -> dict:
    """The split by view: each view's measures, failure rates and answers per alpha, and the paper's tests
    run on that view's trials alone."""
    counts = Table(["view", "trials", "participants"],
                   [[_view_title(v), _count(b.n_trials), _count(b.n_participants)] for v, b in content.by_view.items()],
                   cls="counts")
    blocks = [{"view": v, "title": _view_title(v),
               "by_alpha": _by_alpha_table(b.by_alpha[b.by_alpha["road_length_m"] == ALL]),
               "failure": _failure_table(b.failure_rate[b.failure_rate["road_length_m"] == ALL]),
               "questions": [{"col": col, "q": q, "table": _answers_table(
                   b.answers[(b.answers["road_length_m"] == ALL) & (b.answers["question"] == col)], q)}
                   for col, q in questions(protocol)],
               "tests": _results_text(b.stats, protocol, content)} for v, b in content.by_view.items()]
    return {"counts": counts, "blocks": blocks}


def _by_language_blocks(content: ReportContent) -> dict:
    """The main table split by the participants' language (exploratory: no test is run on the split)."""
    return {"counts": Table(["language", "trials", "participants"],
                            [[k, _count(n), _count(p)] for k, (n, p) in content.language_counts.items()], cls="counts"),
            "blocks": [{"language": k, "by_alpha": _by_alpha_table(b[b["road_length_m"] == ALL])}
                       for k, b in content.by_language.items()]}


def _preregistration(protocol: Protocol, content: ReportContent) -> dict | None:
    pre = protocol.preregistration
    if pre is None:
        return None
    info = content.stats["preregistration"]
    rows = [[r["test"], r["analysis"], r["status"], "" if r["p"] is None else f"{r['p']:.4g}"]
            for r in test_rows(content)]
    return {"hypotheses": pre.hypotheses, "info": info,
            "table": Table(["test (stats.json key)", "analysis", "status", "p"], rows, left=3, cls="tests")}


def _by_road(protocol: Protocol, content: ReportContent, figs: dict[str, list[fg.SavedFigure]]) -> list[dict]:
    out = []
    for road, block_stats in content.stats["by_road_length"].items():
        block = content.by_alpha[content.by_alpha["road_length_m"] == road]
        sfx = _road_suffix(road)
        qs = []
        for col, q in questions(protocol):
            ab = content.answers[(content.answers["road_length_m"] == road) & (content.answers["question"] == col)]
            qs.append({"figs": [f for f in figs["answers"] if f.name == f"{col}_by_alpha{sfx}"],
                       "table": _answers_table(ab, q), "notes": _answers_notes(ab, q, col, road)})
        out.append({"title": _road_title(road),
                    "figs": [f for f in figs["measures"] if f.name in (f"reward_by_alpha{sfx}",
                                                                        f"merge_time_by_alpha{sfx}")],
                    "by_alpha": _by_alpha_table(block), "notes": condition_notes(block, road),
                    "failure": _failure_table(content.failure_rate[content.failure_rate["road_length_m"] == road]),
                    "failure_figs": [f for f in figs["failure"] if f.name == f"failure_rate{sfx}"],
                    "questions": qs, "tests": _results_text(block_stats, protocol, content)})
    return out


def _human_partners(protocol: Protocol, block: dict) -> dict:
    """The "Human partners" section: one row per alpha level and the human partner, and the test."""
    qs = [col for col, _ in questions(protocol)]
    header = ["partner", "trials", "drives", "fallback", "own merge time [s] (merged)", "failed", "collision",
              *[f"{col.upper()} mean" for col in qs]]
    rows = []
    for r in block["levels"]:
        who = "human" if r["level"] == "human" else f"robot α = {tx.num(r['level'])}"
        rows.append([who, _count(r["n_trials"]), _count(r["n_drives"]), _count(r["n_fallback"]),
                     f"{_mse(r['merge_time_mean_s'], r['merge_time_se_s'])} ({_count(r['merge_n'])})",
                     tx.pct(r["failure_rate"]) if r["n_trials"] else tx.MISSING,
                     tx.pct(r["collision_rate"]) if r["n_trials"] else tx.MISSING,
                     *[_mse(r[f"{col}_mean"], r[f"{col}_se"]) for col in qs]])
    t = block["merge_welch_human_vs_fair"]
    if t.get("status") == NOT_COMPUTED:
        test = f"not computed: {t['reason']}"
    else:
        test = (f"Welch's t({tx.num(t['df'])}) = {tx.num(t['t'])}, p = {_stat(t['p'], 3)}: human partner "
                f"{tx.num(t['mean1'])} s (per-drive means of {t['n_drives1']} drives) vs robot α = "
                f"{tx.num(block['fair_alpha'])} {tx.num(t['mean2'])} s ({t['n_trials2']} trials)")
    return {"table": Table(header, rows, left=1, cls="human-partners"), "test": test,
            "fair_alpha": "–" if block["fair_alpha"] is None else tx.num(block["fair_alpha"]),
            "adaptive_left_out": block["n_adaptive_trials_left_out"], "estimate_note": block["estimate_note"],
            "estimates": Table(["drive", "participant", "car in the drive's ticks", "E[α_H] at the end", "updates"],
                               [[e["drive_trial_id"], e["participant_id"], e["car"], tx.num(e["estimate_mean"]),
                                 _count(e["updates"])] for e in block["estimates"]], left=3, cls="pair-estimates")}


def render_html(study: AnalysedStudy, protocol: Protocol, content: ReportContent,
                figs: dict[str, list[fg.SavedFigure]], *, gettext: Callable[[str], str] | None = None,
                ngettext: Callable[[str, str, int], str] | None = None) -> str:
    """report.html, from analysis/templates/report.html.j2. `gettext` / `ngettext` translate the
    templates' text (default: English, the text itself)."""
    st = content.stats
    a, b = content.compare
    pooled = content.by_alpha[content.by_alpha["road_length_m"] == ALL]
    answers_pooled = content.answers[content.answers["road_length_m"] == ALL]
    per_road = content.failure_rate[content.failure_rate["alpha"] == ALL]
    context = {
        "name": protocol.study.name, "source": study.source or "export",
        "protocol_source": content.protocol_source or protocol.study.name,
        "generated_at": st["meta"]["generated_at"], "alphas": ", ".join(f"{x:g}" for x in st["meta"]["alphas"]),
        "level": f"{content.level:g}",
        "safety": ", ".join(_LAYER_WORDS.get(s, s) for s in st["meta"]["safety"]) or "not recorded",
        "simulated_only": SIMULATED_ONLY.format(n=n_sim) if (n_sim := simulated_only(study)) else None,
        "exclusions": _exclusions(study), "figs": figs,
        "flow": Table(["stage", "part of", "participants", "trials", "from"],
                      [[r["stage"], r["part_of"] or "", _count(r["participants"]),
                        "" if pd.isna(r["trials"]) else _count(int(r["trials"])), r["source"]]
                       for r in content.flow.to_dict("records")], left=2, cls="flow"),
        "has_flow_csv": bool(len(study.flow)),
        "preregistration": _preregistration(protocol, content),
        "per_road": Table(["road", "trials", "participants"],
                          [[_road_title(r.road_length_m), _count(r.n_trials), _count(r.n_participants)]
                           for r in per_road.itertuples(index=False)], cls="counts"),
        "paper": [f"{x:g}" for x in PAPER_COMPARISON],
        "asked": "" if (a, b) == PAPER_COMPARISON else
                 f" This report also compares α = {a:g} with α = {b:g}, as asked.",
        "results": _results_text(st, protocol, content), "warnings": content.warnings,
        "by_alpha": _by_alpha_table(pooled), "missing": tx.MISSING, "condition_notes": condition_notes(pooled, ALL),
        "levels": _levels(content) if content.by_level is not None else None,
        "failure": _failure_table(content.failure_rate[content.failure_rate["road_length_m"] == ALL]),
        "criticality": _criticality(content, figs["criticality"]), "reaction": _reaction_section(content),
        "questions": [{"col": col, "q": q, "figs": [f for f in figs["answers"] if f.name == f"{col}_by_alpha"],
                       "table": _answers_table(answers_pooled[answers_pooled["question"] == col], q),
                       "notes": _answers_notes(answers_pooled[answers_pooled["question"] == col], q, col, ALL)}
                      for col, q in questions(protocol)],
        "by_road": _by_road(protocol, content, figs),
        "by_view": _by_view_blocks(protocol, content) if content.by_view else None,
        "by_language": _by_language_blocks(content) if content.by_language else None,
        "cross_check": _cross_check(content.cross_check), "alpha_key": alpha_key(a),
        "human_partners": _human_partners(protocol, content.human_partners) if content.human_partners else None,
    }
    env = _environment()
    template = env.get_template("report.html.j2")
    translations = {"gettext": gettext or _english, "ngettext": ngettext or _english_plural}
    return template.render(context, **translations)
