"""A pair's drive in the export, the codebook and the study archive (issue 29): two session bots paired
through a real `merge-study serve` (SUMO world, real uvicorn on loopback), then exported. Each
participant's trials.csv row names the other by public id (never the internal id), both rows carry the
drive's id (the first's trial_id, whose row holds the ticks), ticks.csv holds the second's keys in
partner_keys, participants.csv has the partner column, every new column has its codebook entry, and the
archive's Frictionless package validates."""

from __future__ import annotations

import asyncio
import csv
import json
import zipfile

import frictionless
import pytest
from sqlalchemy import select

from analysis.load import load_export
from analysis.partners import human_partner_stats, pair_estimates, side_estimate
from server.bots.client import BotResult, run_bots
from server.bots.virtual import HumanSpec
from server.db.archive import write_archive
from server.db.export import TABLES, export, table_schema
from server.db.models import Participant, Tick, Trial
from server.sim.model import TaskModel
from tests.integration.live_server import live_server
from tests.pairing.helpers import pair_protocol

pytestmark = pytest.mark.integration

HUMAN = HumanSpec("collaborative", {"selfishness": 0.5})
NEW_TRIAL_COLUMNS = ("partner", "partner_public_id", "drive_trial_id", "partner_left_tick", "left_tick",
                     "lobby_wait_s")


def _rows(path) -> list[dict]:
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def paired(tmp_path_factory):
    """A study with one pair's drive of two bots, run through the real server: (db url, tmp dir, stored rows)."""
    tmp = tmp_path_factory.mktemp("pair_export")
    with live_server(tmp, protocol=pair_protocol(timeout_s=60.0)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        results = asyncio.run(run_bots(srv.base, [HUMAN, HUMAN], study_link=link, seed=5))
        for r in results:
            assert isinstance(r, BotResult), r
            assert r.step == "debrief" and r.trials[0].partner == "human", (r.step, r.trials)
        db = srv.db()
        with db.session() as s:
            trials = s.scalars(select(Trial)).all()
            people = {p.id: p.public_id for p in s.scalars(select(Participant)).all()}
            stored = {"trials": [(t.id, t.participant_id, t.partner_participant_id, t.drive_trial_id,
                                  t.human_merge_time_s, t.robot_merge_time_s, t.lobby_wait_s) for t in trials],
                      "people": people,
                      "partner_keys": {t.id: [k.partner_keys for k in s.scalars(
                          select(Tick).where(Tick.trial_id == t.id).order_by(Tick.tick))] for t in trials}}
        db.dispose()
        url = srv.db_url
    return url, tmp, stored


def test_the_pair_is_exported_with_both_ids_and_one_drive(paired, tmp_path):
    url, _, stored = paired
    files = export(url, tmp_path / "out")
    trials = {int(r["trial_id"]): r for r in _rows(files["trials"])}
    assert list(next(iter(trials.values()))) == [c.name for c in TABLES["trials"]]
    assert len(trials) == 2
    people = stored["people"]
    [host] = [t for t in stored["trials"] if t[3] is None]
    [guest] = [t for t in stored["trials"] if t[3] is not None]
    for own, other in ((host, guest), (guest, host)):
        row = trials[own[0]]
        assert row["partner"] == "human"
        assert row["participant_id"] == people[own[1]]
        assert row["partner_public_id"] == people[other[1]] and len(row["partner_public_id"]) == 32
        assert row["partner_public_id"] != str(own[2])  # the public id, never the internal one
        assert row["drive_trial_id"] == str(host[0])  # both rows name the drive by the first's row
        assert float(row["lobby_wait_s"]) == own[6]
        assert row["partner_left_tick"] == "" and row["left_tick"] == ""  # both stayed
    # each row seen from its own side: the second's own car is the drive's robot car
    assert trials[guest[0]]["human_merge_time_s"] == ("" if host[5] is None else repr(host[5]))
    assert trials[host[0]]["n_ticks"] != "0" and trials[guest[0]]["n_ticks"] == "0"
    ticks = _rows(files["ticks"])
    assert list(ticks[0]) == [c.name for c in TABLES["ticks"]]
    assert {r["trial_id"] for r in ticks} == {str(host[0])}  # the drive's ticks, once
    assert [r["partner_keys"] for r in ticks] == [k or "" for k in stored["partner_keys"][host[0]]]
    assert any(r["partner_keys"] for r in ticks)
    participants = _rows(files["participants"])
    assert [r["partner"] for r in participants] == ["", ""]  # partners within participants: no between kind
    codebook = files["codebook"].read_text(encoding="utf-8")
    trials_section = codebook.split("## `trials.csv`")[1].split("\n## ")[0]
    for col in NEW_TRIAL_COLUMNS:
        assert f"| `{col}` |" in trials_section, col
    assert "| `partner_keys` |" in codebook.split("## `ticks.csv`")[1].split("\n## ")[0]
    assert "| `partner` |" in codebook.split("## `participants.csv`")[1].split("\n## ")[0]
    fields = {f["name"]: f for f in table_schema("trials")["fields"]}
    assert fields["lobby_wait_s"]["unit"] == "s" and fields["drive_trial_id"]["type"] == "integer"


def test_the_estimator_reads_each_human_of_the_drive(paired, tmp_path):
    """The report's offline estimate: one row per participant, each car observed as the human's; the
    second's side is the first's with the two cars swapped in the ticks (the same code path, mirrored)."""
    url, _, stored = paired
    export(url, tmp_path / "out")
    data = load_export(tmp_path / "out")
    protocol = pair_protocol(timeout_s=60.0)
    rows = pair_estimates(protocol, data.trials, data.ticks)
    [host] = [t for t in stored["trials"] if t[3] is None]
    assert sorted((r["participant_id"], r["car"]) for r in rows) == sorted(
        (stored["people"][t[1]], "human" if t[3] is None else "robot") for t in stored["trials"])
    assert all(0.0 <= r["estimate_mean"] <= 1.0 and r["updates"] > 0 for r in rows)
    ticks = data.ticks[data.ticks["trial_id"] == str(host[0])]
    swapped = ticks.rename(columns={f"{a}_{c}": f"{b}_{c}" for a, b in (("human", "robot"), ("robot", "human"))
                                    for c in ("y_m", "x_m", "v_mps")})
    h = data.trials[data.trials["trial_id"] == str(host[0])].iloc[0]
    hg, rg = int(h["robot_start_lane"]), int(h["human_start_lane"])
    model = TaskModel.from_protocol(protocol)
    guest = next(r for r in rows if r["car"] == "robot")
    assert side_estimate(protocol, model, swapped, "human", rg, hg) == (guest["estimate_mean"], guest["updates"])
    block = human_partner_stats(protocol, data.trials, data.ticks)
    assert block["estimates"] == rows and block["estimate_note"] is None
    assert [r["n_trials"] for r in block["levels"] if r["level"] == "human"] == [2]
    assert [r["n_drives"] for r in block["levels"] if r["level"] == "human"] == [1]


def test_the_archive_of_a_pair_validates(paired):
    url, tmp, stored = paired
    result = write_archive(url, tmp / "pair.zip", study_id=1)
    with zipfile.ZipFile(result.path) as z:
        z.extractall(tmp / "x")
    [root] = (tmp / "x").iterdir()
    report = frictionless.validate(str(root / "datapackage.json"))
    assert report.valid, report.flatten(["type", "note"])[:5]
    package = json.loads((root / "datapackage.json").read_text())
    trials = next(r for r in package["resources"] if r["name"] == "trials")
    assert {"partner", "partner_public_id", "drive_trial_id"} <= {f["name"] for f in trials["schema"]["fields"]}
    measured = {v["name"] for v in json.loads((root / "dataset_description.json").read_text())["variableMeasured"]}
    assert {"partner_public_id", "partner_keys", "lobby_wait_s"} <= measured
