"""A participant screened out by the protocol's eligibility rules (step screened_out, no trial) is in
participants.csv but never analysed, and the exclusions say how many there were."""

from __future__ import annotations

import shutil
from pathlib import Path

from analysis.exclusions import apply_exclusions
from analysis.load import load_export
from study_protocol import load_protocol

FIXED = Path(__file__).parent / "data" / "fixed"


def test_screened_out_participants_are_counted_in_a_note_and_not_analysed(tmp_path):
    protocol = load_protocol()
    before = apply_exclusions(load_export(FIXED), protocol)
    assert not any("screened out" in n for n in before.notes)
    for f in FIXED.iterdir():
        shutil.copy(f, tmp_path / f.name)
    with (tmp_path / "participants.csv").open("a", encoding="utf-8") as out:
        out.write("S1,1,s1,,male,35,False,False,2024-05-01T10:00:00Z,screened_out,False\n")
        out.write("S2,1,s2,,female,30,False,False,2024-05-01T10:00:00Z,screened_out,False\n")
    after = apply_exclusions(load_export(tmp_path), protocol)
    assert after.n_participants_exported == before.n_participants_exported + 2
    assert after.n_participants == before.n_participants and after.n_trials == before.n_trials
    assert not {"S1", "S2"} & set(after.participants["participant_id"])
    assert [n for n in after.notes if "screened out" in n] == [
        "2 participant(s) were screened out after the demographics (the protocol's eligibility rules) and "
        "drove no trial; they are not analysed."]
