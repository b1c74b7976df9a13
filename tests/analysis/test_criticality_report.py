"""The report's criticality section on a real virtual study of the views protocol (top-down and
first-person within participants; kinematic world, gap-accepting simulated humans), exported from
SQLite: every number of the section equals an independent computation here, with scipy and
statsmodels straight on the exported trials.csv. And every count in every table of the report
prints as a whole number (issue 23: "4.0")."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import statsmodels.formula.api as smf
from scipy import stats

from analysis.exclusions import apply_exclusions
from analysis.load import export_protocol, load_export
from analysis.report import write_report
from server.bots.virtual import HumanSpec, run_virtual_study
from server.db.export import export
from study_protocol import load_protocol
from study_protocol.schema import Condition

PROTOCOL = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols" / "views" / "protocol.toml"
MEASURES = ["min_ttc_s", "min_time_headway_s", "pet_s", "min_lateral_gap_m", "min_longitudinal_gap_m",
            "max_drac_mps2"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Four participants, each driving 2 alphas x 2 views twice on the 100 m road; export; report."""
    base = load_protocol(PROTOCOL)
    protocol = base.model_copy(update={
        "conditions": base.conditions.model_copy(update={"alphas": [0.0, 1.0], "road_lengths_m": [100.0]}),
        "schedule": base.schedule.model_copy(update={
            "trials": 8, "practice_trials": 0, "practice_condition": Condition(road_length_m=100.0, alpha=0.0)}),
        "trial": base.trial.model_copy(update={"time_cap_s": 20.0}),
    })
    tmp = tmp_path_factory.mktemp("criticality_report")
    url = f"sqlite:///{tmp / 'study.sqlite'}"
    run_virtual_study(url, protocol, participants=4, human=HumanSpec("gap"), world="kinematic", seed=3, jobs=2)
    export(url, tmp / "export")
    stored = export_protocol(tmp / "export")[0]
    paths = write_report(apply_exclusions(load_export(tmp / "export"), stored, include_simulated=True), stored,
                         tmp / "report")
    trials = pd.read_csv(tmp / "export" / "trials.csv")
    trials = trials[~trials["practice"] & (trials["outcome"] != "aborted")]
    return paths, trials, json.loads(paths["stats"].read_text())["criticality"]


def capped_ttc(t: pd.DataFrame) -> np.ndarray:
    """The report's risk, written again: the least of min TTC, min headway and PET, at most 10 s (10 s
    without any), 0 after a collision."""
    out = []
    for c, *times in zip(t["collision"], t["min_ttc_s"], t["min_time_headway_s"], t["pet_s"], strict=True):
        present = [x for x in times if not math.isnan(x)]
        out.append(0.0 if c else min([10.0, *present]))
    return np.array(out)


def test_the_study_has_both_views_and_the_measures(made):
    _, trials, _ = made
    assert set(trials["view"]) == {"top-down", "first-person"} and len(trials) == 32
    assert trials["min_lateral_gap_m"].notna().all()  # computed for every trial
    assert trials["min_time_headway_s"].notna().any() and trials["pet_s"].notna().any()


def test_the_distribution_per_view_and_alpha(made):
    paths, trials, st = made
    dist = st["distribution"]
    table = pd.read_csv(paths["criticality"])
    assert len(table) == len(dist) == 3 * 3 * 6  # (all, two views) x (two alphas, all) x six measures
    for row in dist:
        t = trials if row["view"] == "all" else trials[trials["view"] == row["view"]]
        if row["alpha"] != "all":
            t = t[t["alpha"] == row["alpha"]]
        v = t[row["measure"]].dropna().to_numpy()
        assert (row["n_trials"], row["n_computed"], row["n_defined"]) == (len(t), len(t), len(v))
        if len(v):
            assert row["median"] == pytest.approx(np.median(v), rel=1e-12)
            assert row["q1"] == pytest.approx(np.percentile(v, 25), rel=1e-12)
            assert row["q3"] == pytest.approx(np.percentile(v, 75), rel=1e-12)
            assert (row["min"], row["max"]) == (v.min(), v.max())
        else:
            assert row["median"] is None
        if row["measure"] == "min_ttc_s":
            assert row["n_ttc_critical"] == int((v < 1.5).sum())
            assert row["ttc_critical_share"] == pytest.approx((v < 1.5).sum() / len(t))


def _fisher_ci(rho: float, n: int) -> tuple[float, float]:
    se = math.sqrt(1.06 / (n - 3))
    z, q = math.atanh(rho), stats.norm.ppf(0.975)
    return math.tanh(z - q * se), math.tanh(z + q * se)


def test_q2_against_measured_risk_per_view_and_alpha(made):
    _, trials, st = made
    ps = st["perceived_safety"]
    assert ps["n_trials"] == trials["q2_value"].notna().sum() and ps["n_without_measures"] == 0
    checked = 0
    for view, r in ps["by_view"].items():
        t = trials if view == "all" else trials[trials["view"] == view]
        t = t[t["q2_value"].notna()]
        assert r["n"] == len(t)
        ref = stats.spearmanr(t["q2_value"], capped_ttc(t))
        if r["status"] == "ok":
            checked += 1
            assert r["rho"] == pytest.approx(ref.statistic, rel=1e-9) and r["p"] == pytest.approx(ref.pvalue, rel=1e-9)
            lo, hi = _fisher_ci(ref.statistic, len(t))
            assert (r["ci_low"], r["ci_high"]) == (pytest.approx(lo, rel=1e-9), pytest.approx(hi, rel=1e-9))
        else:
            assert np.isnan(ref.statistic)
    assert checked >= 1
    for r in ps["by_condition"]:
        t = trials if r["view"] == "all" else trials[trials["view"] == r["view"]]
        t = t[(t["alpha"] == r["alpha"]) & t["q2_value"].notna()]
        assert r["n"] == len(t)
        if r["status"] == "ok":
            assert r["rho"] == pytest.approx(stats.spearmanr(t["q2_value"], capped_ttc(t)).statistic, rel=1e-9)
        assert r["q2_mean"] == (pytest.approx(t["q2_value"].mean()) if len(t) else None)


def test_the_views_moderation_test(made):
    paths, trials, st = made
    m = st["perceived_safety"]["view_moderation"]
    t = trials[trials["q2_value"].notna()]
    d = pd.DataFrame({"q2": t["q2_value"].astype(float), "ttc": capped_ttc(t),
                      "fp": (t["view"] == "first-person").astype(float), "g": t["participant_id"].astype(str)})
    fit = smf.mixedlm("q2 ~ ttc + fp + ttc:fp", d, groups=d["g"]).fit(reml=True)
    assert m["status"] == "ok", m["reason"]
    assert m["views"] == ["top-down", "first-person"] and m["n_obs"] == len(d) and m["n_groups"] == 4
    assert m["interaction"] == pytest.approx(fit.fe_params["ttc:fp"], rel=1e-6, abs=1e-9)
    assert m["interaction_se"] == pytest.approx(fit.bse_fe["ttc:fp"], rel=1e-6)
    assert m["p"] == pytest.approx(fit.pvalues["ttc:fp"], rel=1e-6)
    assert m["slope_other"] == pytest.approx(fit.fe_params["ttc"] + fit.fe_params["ttc:fp"], rel=1e-6, abs=1e-9)
    html = paths["report"].read_text(encoding="utf-8")
    assert 'id="criticality"' in html and 'id="view-moderation"' in html
    assert "Does the view change how well perceived safety tracks measured risk?" in html
    assert 'data-figure="q2_vs_ttc"' in html and (paths["figures"] / "q2_vs_ttc.png").is_file()


def test_every_count_in_the_reports_tables_is_a_whole_number(made):
    paths, _, _ = made
    html = paths["report"].read_text(encoding="utf-8")
    cells = re.findall(r"<td[^>]*>(.*?)</td>", html)
    assert len(cells) > 200
    assert 'class="by-level"' in html  # the estimate's table per alpha level, where "4.0" was printed
    floats = [c for c in cells if re.search(r"(?<![\d.])\d+\.0(?!\d)", c)]
    assert floats == []
