"""The view as a factor of the report: with trials in two views, Q1/Q2 distributions, failure rates and
merge times by view and alpha, and the paper's tests within each view (checked against scipy on the
trials of that view); with one view the paper's report is unchanged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from scipy import stats as sps

from analysis.exclusions import apply_exclusions
from analysis.load import ExportError, load_export
from analysis.report import build_report, write_report

FIXED = Path(__file__).parent / "data" / "fixed"
FIRST_PERSON = {"P1", "P3"}  # these participants' trials are marked first-person, the others top-down


def _export_with_views(tmp_path: Path, views: dict[str, str] | None) -> Path:
    out = tmp_path / "export"
    shutil.copytree(FIXED, out)
    if views is not None:
        trials = pd.read_csv(out / "trials.csv", keep_default_na=False)
        trials["view"] = trials["participant_id"].map(lambda p: views.get(p, "top-down"))
        trials.to_csv(out / "trials.csv", index=False)
    return out


@pytest.fixture(scope="module")
def two_views(tmp_path_factory, protocol):
    d = _export_with_views(tmp_path_factory.mktemp("views"), {p: "first-person" for p in FIRST_PERSON})
    study = apply_exclusions(load_export(d), protocol)
    return study, build_report(study, protocol)


def test_each_view_gets_the_papers_tests_on_its_own_trials(two_views):
    study, content = two_views
    assert list(content.by_view) == ["top-down", "first-person"]
    assert set(content.stats["by_view"]) == {"top-down", "first-person"}
    for view, block in content.by_view.items():
        t = study.trials[study.trials["view"] == view]
        assert block.n_trials == len(t) and block.n_participants == t["participant_id"].nunique()
        ok = t[t["human_success"]]
        a, b = (ok.loc[ok["alpha"] == x, "human_merge_time_s"].to_numpy() for x in (0.6, 1.0))
        ref = sps.ttest_ind(a, b)
        got = block.stats["human_merge_ttest_0.6_vs_1.0"]
        assert got["t"] == pytest.approx(ref.statistic, rel=1e-9) and got["p"] == pytest.approx(ref.pvalue, rel=1e-9)
        robot = t[t["robot_success"]]
        groups = [g["robot_merge_time_s"].to_numpy() for _, g in robot.groupby("alpha") if len(g)]
        anova = sps.f_oneway(*groups)
        assert block.stats["robot_merge_anova_alpha"]["F"] == pytest.approx(anova.statistic, rel=1e-9)


def test_failure_rates_answers_and_merge_times_by_view_and_alpha(two_views):
    study, content = two_views
    for view, block in content.by_view.items():
        t = study.trials[study.trials["view"] == view]
        for alpha, g in t.groupby("alpha"):
            fr = block.failure_rate
            r = fr[(fr["road_length_m"] == "all") & (fr["alpha"] == alpha)].iloc[0]
            assert (r["n_trials"], r["human_failed"], r["robot_failed"]) == (
                len(g), int((~g["human_success"]).sum()), int((~g["robot_success"]).sum()))
            ba = block.by_alpha
            m = ba[(ba["road_length_m"] == "all") & (ba["alpha"] == alpha)].iloc[0]
            ok = g.loc[g["human_success"], "human_merge_time_s"]
            assert m["human_success_n"] == len(ok)
            if len(ok):
                assert m["human_merge_time_mean_s"] == pytest.approx(ok.mean(), rel=1e-12)
            ans = block.answers
            for q in ("q1", "q2"):
                row = ans[(ans["question"] == q) & (ans["road_length_m"] == "all") & (ans["alpha"] == alpha)].iloc[0]
                values = g[f"{q}_value"].dropna().astype(int).tolist()
                assert row["n_answered"] == len(values)
                assert [row["n_0"], row["n_1"], row["n_2"]] == [values.count(v) for v in (0, 1, 2)]
    # the two views split the pooled trials between them
    pooled = content.failure_rate
    total = pooled[(pooled["road_length_m"] == "all") & (pooled["alpha"] == "all")]["n_trials"].item()
    assert sum(b.n_trials for b in content.by_view.values()) == total


def test_the_report_shows_the_split_and_writes_its_tables(two_views, protocol, tmp_path):
    study, content = two_views
    paths = write_report(study, protocol, tmp_path / "report")
    html = paths["report"].read_text(encoding="utf-8")
    assert 'id="by-view"' in html and 'id="view-first-person"' in html and "Tests on the first-person view" in html
    table = pd.read_csv(paths["failure_rate_by_view"])
    assert set(table["view"]) == {"top-down", "first-person"}
    assert set(json.loads(paths["stats"].read_text())["by_view"]) == {"top-down", "first-person"}


def test_with_one_view_the_papers_report_is_unchanged(tmp_path, protocol):
    plain = apply_exclusions(load_export(_export_with_views(tmp_path / "a", None)), protocol)
    marked = apply_exclusions(load_export(_export_with_views(tmp_path / "b", {})), protocol)  # all top-down
    a, b = build_report(plain, protocol), build_report(marked, protocol)
    assert a.by_view == {} and b.by_view == {} and "by_view" not in a.stats
    strip = {k: v for k, v in a.stats.items() if k != "meta"}
    assert strip == {k: v for k, v in b.stats.items() if k != "meta"}
    assert a.stats["meta"]["views"] == ["top-down"]
    paths = write_report(plain, protocol, tmp_path / "report")
    assert 'id="by-view"' not in paths["report"].read_text(encoding="utf-8")
    assert not any(name.endswith("_by_view") for name in paths)


def test_an_unknown_view_is_a_clear_error(tmp_path):
    d = _export_with_views(tmp_path, {"P1": "helicopter"})
    with pytest.raises(ExportError, match="column view: unknown value"):
        load_export(d)
