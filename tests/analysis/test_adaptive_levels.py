"""Adaptive conditions in the report: every per-alpha table and figure (failure rates, merge times,
rewards, Q1/Q2) shows each adaptive robot as a level after the fixed alphas, while the paper's tests
over alpha as a number stay on the fixed-alpha trials and each adaptive level is compared against
them (analysis/measures.py robot_condition, analysis/results.py adaptive_stats).

The data is a real virtual study of the paper-adaptive protocol (kinematic world, collaborative
simulated humans, exported from SQLite); every expected count is taken from trials.csv here."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from scipy import stats

from analysis.exclusions import apply_exclusions
from analysis.load import export_protocol, load_export
from analysis.report import write_report
from server.bots.virtual import HumanSpec, run_virtual_study
from server.db.export import export
from study_protocol import load_protocol
from study_protocol.schema import Condition

PROTOCOL = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols" / "paper-adaptive" / "protocol.toml"
ADAPTIVE = ["adaptive-complement", "adaptive-match"]
FIXED = [0.6, 1.0]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Three participants, each driving the 8 conditions once (2 roads x (2 fixed alphas + the protocol's
    2 adaptive robots)), then the export and the report with the simulated data included."""
    base = load_protocol(PROTOCOL)
    protocol = base.model_copy(update={
        "conditions": base.conditions.model_copy(update={"alphas": FIXED}),
        "schedule": base.schedule.model_copy(update={
            "trials": 8, "assignment": "balanced", "practice_trials": 0,
            "practice_condition": Condition(road_length_m=100.0, alpha=0.6)}),
        "trial": base.trial.model_copy(update={"time_cap_s": 20.0}),
    })
    tmp = tmp_path_factory.mktemp("adaptive_report")
    url = f"sqlite:///{tmp / 'study.sqlite'}"
    run_virtual_study(url, protocol, participants=3, human=HumanSpec("collaborative", {"selfishness": 0.5}),
                      world="kinematic", seed=5, jobs=2)
    export(url, tmp / "export")
    data = load_export(tmp / "export")
    stored = export_protocol(tmp / "export")[0]
    write_report(apply_exclusions(data, stored, include_simulated=True), stored, tmp / "report")
    trials = pd.read_csv(tmp / "export" / "trials.csv", keep_default_na=False)
    trials["level"] = [f"adaptive-{r}" if r else float(a) for a, r in zip(trials["alpha"], trials["adaptive_rule"],
                                                                            strict=True)]
    return tmp / "report", trials


@pytest.fixture(scope="module")
def export_dir(report) -> Path:
    return report[0].parent / "export"


def _true(col: pd.Series) -> pd.Series:
    return col.astype(str).str.lower().isin(["true", "1"])


def _level(value) -> object:
    """A table's `alpha` cell as read back from CSV: a number for a fixed alpha, the label otherwise."""
    try:
        return float(value)
    except ValueError:
        return value


def test_the_tables_hold_the_adaptive_levels_after_the_fixed_alphas_with_their_counts(report):
    out, trials = report
    assert sorted(set(trials["adaptive_rule"]) - {""}) == ["complement", "match"]
    by_alpha = pd.read_csv(out / "tables" / "by_alpha.csv", dtype={"road_length_m": str})
    fail = pd.read_csv(out / "tables" / "failure_rate.csv", dtype={"road_length_m": str})
    answers = pd.read_csv(out / "tables" / "answers.csv", dtype={"road_length_m": str})
    for road, sub in [("all", trials), *((f"{r:g}", trials[trials["road_length_m"] == r]) for r in (100.0, 200.0))]:
        block = by_alpha[by_alpha["road_length_m"] == road]
        assert [_level(a) for a in block["alpha"]] == [*FIXED, *ADAPTIVE]
        fblock = fail[(fail["road_length_m"] == road) & (fail["alpha"] != "all")]
        assert [_level(a) for a in fblock["alpha"]] == [*FIXED, *ADAPTIVE]
        for level in [*FIXED, *ADAPTIVE]:
            mine = sub[sub["level"] == level]
            row = block[block["alpha"].map(_level) == level].iloc[0]
            assert row["n_trials"] == len(mine) > 0
            for agent in ("human", "robot"):
                ok = mine[_true(mine[f"{agent}_success"])]
                assert row[f"{agent}_success_n"] == len(ok)
                assert row[f"{agent}_reward_mean"] == pytest.approx(mine[f"{agent}_reward"].astype(float).mean())
                if len(ok):
                    assert row[f"{agent}_merge_time_mean_s"] == pytest.approx(
                        ok[f"{agent}_merge_time_s"].astype(float).mean())
            frow = fblock[fblock["alpha"].map(_level) == level].iloc[0]
            assert frow["human_failed"] == (~_true(mine["human_success"])).sum()
            assert frow["robot_failed"] == (~_true(mine["robot_success"])).sum()
            assert frow["collision"] == _true(mine["collision"]).sum()
            for q in ("q1", "q2"):
                arow = answers[(answers["question"] == q) & (answers["road_length_m"] == road)
                               & (answers["alpha"].map(_level) == level)].iloc[0]
                values = pd.to_numeric(mine[f"{q}_value"], errors="coerce").dropna()
                assert arow["n_answered"] == len(values) > 0
                for v in (0, 1, 2):
                    assert arow[f"n_{v}"] == (values == v).sum()
        # the closing row of each block counts every trial, adaptive ones included
        assert fail[(fail["road_length_m"] == road) & (fail["alpha"] == "all")].iloc[0]["n_trials"] == len(sub)


def test_the_paper_tests_run_on_the_fixed_alphas_and_each_adaptive_level_is_compared_against_them(report):
    out, trials = report
    st = json.loads((out / "stats.json").read_text())
    fixed = trials[trials["adaptive_rule"] == ""]
    ok = fixed[_true(fixed["human_success"])]
    t = st["human_merge_ttest_0.6_vs_1.0"]
    assert (t["n1"], t["n2"]) == ((ok["level"] == 0.6).sum(), (ok["level"] == 1.0).sum())
    robot_ok = fixed[_true(fixed["robot_success"])]
    anova = st["robot_merge_anova_alpha"]
    assert anova["groups"] == {repr(a): int((robot_ok["level"] == a).sum()) for a in FIXED}
    assert st["human_reward_anova_alpha"]["N"] == len(fixed)
    assert st["human_merge_mixedlm_alpha"]["n_obs"] == len(ok)
    assert st["q1_kruskal_alpha"]["N"] == pd.to_numeric(fixed["q1_value"], errors="coerce").notna().sum()
    assert st["meta"]["alphas"] == FIXED and st["meta"]["adaptive_levels"] == ADAPTIVE
    assert st["adaptive_levels"] == ADAPTIVE
    for level in ADAPTIVE:
        mine = trials[trials["level"] == level]
        w = st[f"human_reward_welch_{level}_vs_fixed"]
        assert w["test"] == "Welch" and (w["n1"], w["n2"]) == (len(mine), len(fixed))
        assert w["mean1"] == pytest.approx(mine["human_reward"].astype(float).mean())
        assert w["mean2"] == pytest.approx(fixed["human_reward"].astype(float).mean())
        ref = stats.ttest_ind(mine["human_reward"].astype(float), fixed["human_reward"].astype(float),
                              equal_var=False)
        assert w["status"] == "ok" and (w["t"], w["p"]) == pytest.approx((ref.statistic, ref.pvalue))
        m = st[f"robot_merge_welch_{level}_vs_fixed"]
        assert (m["n1"], m["n2"]) == (_true(mine["robot_success"]).sum(), len(robot_ok))
        u = st[f"q2_mannwhitney_{level}_vs_fixed"]
        assert u["n1"] == pd.to_numeric(mine["q2_value"], errors="coerce").notna().sum()
        # per road length too
        for road in ("100", "200"):
            block = st["by_road_length"][road][f"human_reward_welch_{level}_vs_fixed"]
            assert block["n1"] == (mine["road_length_m"] == float(road)).sum()


def test_the_report_and_its_figures_show_the_adaptive_levels(report):
    out, trials = report
    html = (out / "report.html").read_text()
    assert "use the fixed-α trials only" in html and "adaptive-complement, adaptive-match" in html
    assert "against all fixed-α trials together" in html
    for level in ADAPTIVE:
        assert f"with the {level} robot" in html
        for cls in ("by-alpha", "failure-rate", "answers"):
            tables = html.split(f'<table class="{cls}">')[1:]
            assert tables and all(f'<td class="l">{level}</td>' in t.split("</table>")[0] for t in tables), cls
    # the figures' tick labels (SVG keeps each text as a comment) name the adaptive robots, with their counts
    for name in ("reward_by_alpha", "merge_time_by_alpha", "failure_rate", "q1_by_alpha", "q2_by_alpha",
                 "failure_rate_road100m", "q2_by_alpha_road200m"):
        svg = (out / "figures" / f"{name}.svg").read_text()
        assert "complement" in svg and "match" in svg, name
    svg = (out / "figures" / "failure_rate.svg").read_text()
    for level in ADAPTIVE:
        assert f"(n={(trials['level'] == level).sum()})" in svg
    # one trajectory per robot condition; an adaptive one says its robot's alpha only started there
    assert len(list((out / "figures").glob("trajectory_*.png"))) == len(FIXED) + len(ADAPTIVE)
    for level in ADAPTIVE:
        assert f"{level} (α 0.5 at the start)" in html


def test_a_study_of_adaptive_robots_only_gets_its_tables_and_says_why_the_tests_over_alpha_are_not_computed(
        export_dir, tmp_path):
    """No fixed-alpha trial at all: the adaptive levels are still tabled, the tests over alpha and the
    comparisons against the fixed alphas say they were not computed, and nothing raises."""
    trials = pd.read_csv(export_dir / "trials.csv", dtype=str, keep_default_na=False)
    only = tmp_path / "export"
    only.mkdir()
    for f in export_dir.iterdir():
        if f.is_file():
            (only / f.name).write_bytes(f.read_bytes())
    trials[trials["adaptive_rule"] != ""].to_csv(only / "trials.csv", index=False)
    protocol = export_protocol(only)[0]
    write_report(apply_exclusions(load_export(only), protocol, include_simulated=True), protocol, tmp_path / "r")
    by_alpha = pd.read_csv(tmp_path / "r" / "tables" / "by_alpha.csv", dtype={"road_length_m": str})
    block = by_alpha[by_alpha["road_length_m"] == "all"]
    assert list(block["alpha"]) == ["0.6", "1.0", *ADAPTIVE]
    assert list(block["n_trials"]) == [0, 0, *((trials["adaptive_rule"] == r).sum() for r in ("complement", "match"))]
    st = json.loads((tmp_path / "r" / "stats.json").read_text())
    assert st["human_merge_ttest_0.6_vs_1.0"]["status"] == "not computed"
    assert st["robot_merge_anova_alpha"]["status"] == "not computed"
    for level in ADAPTIVE:
        res = st[f"human_reward_welch_{level}_vs_fixed"]
        assert res["status"] == "not computed" and res["n2"] == 0 and "at least 2" in res["reason"]
    html = (tmp_path / "r" / "report.html").read_text()
    assert "use the fixed-α trials only" in html and "was not computed" in html
