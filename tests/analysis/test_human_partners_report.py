"""The report's "Human partners" section (issue 29) on a fixed export with human-partner trials.

The export is tests/analysis/data/fixed copied, with trials.csv given the issue-29 columns and some
analysed trials marked as pairs' drives: three drives of two rows each (partner human, both rows sharing
drive_trial_id = the first's trial_id, partner_public_id the other's id) and two fallback trials (partner
fallback: robot trials at their alpha). The fixed numbers are not a physically consistent drive seen from
both sides; the section's arithmetic does not need one. The numbers are checked against a hand
computation with pandas and scipy here; the robot-only part of the report is checked against the same
report on the export without the human-partner rows, and the unmarked export has no section at all."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as scipy_stats

from analysis.exclusions import apply_exclusions
from analysis.load import ExportError, load_export
from analysis.partners import human_partner_stats
from analysis.report import write_report
from tests.analysis.report_checks import visible_text

FIXED = Path(__file__).parent / "data" / "fixed"
# (host, guest): (participant, trial index) of each pair's drive's two rows; the host's row holds the drive
DRIVES = [(("P1", 7), ("P3", 7)), (("P2", 8), ("P3", 8)), (("P1", 5), ("P2", 5))]
FALLBACKS = [("P4", 7), ("P4", 4)]


def _mark(trials: pd.DataFrame) -> pd.DataFrame:
    t = trials.copy()
    t["partner"] = "robot"
    t["partner_public_id"] = ""
    t["drive_trial_id"] = ""
    t["lobby_wait_s"] = ""
    key = list(zip(t["participant_id"], t["trial_index"].astype(int), strict=True))
    row = {k: i for i, k in zip(t.index, key, strict=True)}
    for host, guest in DRIVES:
        drive = t.loc[row[host], "trial_id"]
        for own, other in ((host, guest), (guest, host)):
            t.loc[row[own], ["partner", "partner_public_id", "drive_trial_id", "lobby_wait_s"]] = \
                ["human", other[0], drive, "1.5"]
    for fb in FALLBACKS:
        t.loc[row[fb], ["partner", "lobby_wait_s"]] = ["fallback", "60.0"]
    return t


@pytest.fixture(scope="module")
def marked(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pairs") / "export"
    shutil.copytree(FIXED, d)
    trials = pd.read_csv(d / "trials.csv", dtype=str, keep_default_na=False)
    _mark(trials).to_csv(d / "trials.csv", index=False)
    return d


@pytest.fixture(scope="module")
def study(marked, protocol):
    return apply_exclusions(load_export(marked), protocol)


@pytest.fixture(scope="module")
def report(study, protocol, tmp_path_factory):
    out = tmp_path_factory.mktemp("pairs_report")
    write_report(study, protocol, out)
    return out, json.loads((out / "stats.json").read_text()), (out / "report.html").read_text(encoding="utf-8")


def _mse(values):
    v = np.asarray(values, dtype=float)
    return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v)))


def test_the_section_matches_a_hand_computation(study, protocol, report):
    _, stats, _ = report
    block = stats["human_partners"]
    t = study.trials
    human = t[t["partner"] == "human"]
    assert len(human) == 6 and human["drive_trial_id"].nunique() == 3  # every pair's two rows analysed
    rows = {r["level"]: r for r in block["levels"]}
    h = rows["human"]
    assert (h["n_trials"], h["n_drives"], h["n_participants"], h["n_fallback"]) == (6, 3, 3, 0)
    merged = human.loc[human["human_success"] & human["human_merge_time_s"].notna(), "human_merge_time_s"]
    assert h["merge_n"] == len(merged) == 5  # P3's trial 8: its own car failed
    m, se = _mse(merged)
    assert h["merge_time_mean_s"] == pytest.approx(m) and h["merge_time_se_s"] == pytest.approx(se)
    assert h["failure_rate"] == pytest.approx(1 / 6) and h["collision_rate"] == 0.0
    for q in ("q1", "q2"):
        assert h[f"{q}_mean"] == pytest.approx(human[f"{q}_value"].dropna().mean())
    robot = t[t["partner"] != "human"]
    assert sorted(k for k in rows if k != "human") == sorted(robot["alpha"].unique())
    for a, r in rows.items():
        if a == "human":
            continue
        sub = robot[robot["alpha"] == a]
        ok = sub.loc[sub["human_success"] & sub["human_merge_time_s"].notna(), "human_merge_time_s"]
        assert (r["n_trials"], r["n_drives"], r["merge_n"]) == (len(sub), len(sub), len(ok)), a
        assert r["n_fallback"] == int((sub["partner"] == "fallback").sum()), a
        assert r["merge_time_mean_s"] == pytest.approx(ok.mean()), a
        assert r["failure_rate"] == pytest.approx((~sub["human_success"]).mean()), a
        assert r["collision_rate"] == pytest.approx(sub["collision"].mean()), a
        assert r["q1_mean"] == pytest.approx(sub["q1_value"].dropna().mean()), a
    assert sum(r["n_fallback"] for r in rows.values()) == 2
    # the test: one value per drive (its rows' mean own-car merge time) vs the robot at the fair alpha
    assert block["fair_alpha"] == 0.4  # 0.4 and 0.6 are as close to 0.5: the lower one
    ok = human[human["human_success"] & human["human_merge_time_s"].notna()]
    per_drive = ok.groupby("drive_trial_id")["human_merge_time_s"].mean()
    assert sorted(per_drive.round(9)) == [3.0, 3.5, 3.6]
    fair = robot[(robot["alpha"] == 0.4) & robot["human_success"] & robot["human_merge_time_s"].notna()]
    want = scipy_stats.ttest_ind(per_drive, fair["human_merge_time_s"], equal_var=False)
    test = block["merge_welch_human_vs_fair"]
    assert test["t"] == pytest.approx(want.statistic) and test["p"] == pytest.approx(want.pvalue)
    assert (test["n_drives1"], test["n_trials2"]) == (3, len(fair))
    # the fixed export has no ticks: the estimator's estimate of each human is not computed, and says so
    assert block["estimates"] == [] and "not computed" in block["estimate_note"]


def test_the_page_shows_the_section(report):
    _, _, html = report
    text = visible_text(html)
    assert "Human partners" in text and 'class="human-partners"' in html
    assert "Welch's t(" in text and "per-drive means of 3 drives" in text
    assert "robot α = 0.4" in text and "once per participant" in text


def test_the_robot_part_is_the_report_without_the_human_rows(study, protocol, report, tmp_path):
    """Every other section is over the robot's trials (robot and fallback): the same as a report on the
    export without the pairs' rows, key for key; the new key is the only addition."""
    _, stats, _ = report
    import dataclasses

    robot_only = dataclasses.replace(study, trials=study.trials[study.trials["partner"] != "human"]
                                     .reset_index(drop=True))
    write_report(robot_only, protocol, tmp_path)
    plain = json.loads((tmp_path / "stats.json").read_text())
    assert "human_partners" not in plain
    for key in plain:
        if key != "meta":
            assert stats[key] == plain[key], key
    assert set(stats) - set(plain) == {"human_partners"}


def test_an_export_without_human_partners_has_no_section(protocol, tmp_path):
    out = tmp_path / "r"
    study = apply_exclusions(load_export(FIXED), protocol)
    assert human_partner_stats(protocol, study.trials) is None
    write_report(study, protocol, out)
    assert "human_partners" not in json.loads((out / "stats.json").read_text())
    assert "Human partners" not in (out / "report.html").read_text(encoding="utf-8")


def test_an_unknown_partner_names_the_file_and_column(marked, tmp_path):
    d = tmp_path / "bad"
    shutil.copytree(marked, d)
    t = pd.read_csv(d / "trials.csv", dtype=str, keep_default_na=False)
    t.loc[0, "partner"] = "alien"
    t.to_csv(d / "trials.csv", index=False)
    with pytest.raises(ExportError, match=r"trials.csv: column partner: unknown value\(s\) \['alien'\]"):
        load_export(d)
