"""The partner factor in the protocol (issue 29): `[conditions] partners` and `[pairing]`, validated;
left out of the canonical JSON at its default so the paper's protocol and its hash stay as they were;
drawn on a stream of its own (every other draw of a schedule unchanged), balanced within participants
and, between participants, over participants in join order; the consent text must say so."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from study_protocol import ProtocolError, load_protocol, protocol_hash, schedule_for
from study_protocol.loader import protocol_json
from study_protocol.schedule import between_partner
from tests.pairing.helpers import with_partners

PROTOCOLS = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols"
# the shipped protocols' SHA-256 before the partner factor existed: studies stored with them keep verifying
SHIPPED = {"paper": "1b5d7f504c8d43e615906a88c9deb827275a7718fe9e00e8db69a1b33770b573",
           "paper-adaptive": "3cd5833ffb4724e7c000d0850d59f7d80d38f6b72e9435877cd9790b72da884c",
           "views": "e14fb3c79d48393999b21b1a28fb5febe67c131835bbaf002ff3d3513868d3a4"}


@pytest.fixture(scope="module")
def paper():
    return load_protocol()


def test_the_default_is_the_robot_and_leaves_the_hashes_as_they_were(paper):
    assert paper.conditions.partners == ["robot"] and paper.pairing is None and not paper.human_partners
    data = json.loads(protocol_json(paper))
    assert "partners" not in data["conditions"] and "pairing" not in data
    for name, digest in SHIPPED.items():
        assert protocol_hash(load_protocol(PROTOCOLS / name / "protocol.toml")) == digest, name
    assert {t.partner for t in schedule_for(paper, 1, "p")} == {"robot"}


def test_human_partners_change_the_hash_and_round_trip(paper):
    p = with_partners(paper)
    assert p.human_partners and protocol_hash(p) != protocol_hash(paper)
    data = json.loads(protocol_json(p))
    assert data["conditions"]["partners"] == ["robot", "human"] and data["pairing"]["timeout_s"] == 60.0
    again = type(p).model_validate_json(protocol_json(p))
    assert protocol_hash(again) == protocol_hash(p)


def test_within_the_partners_are_balanced_and_nothing_else_of_the_schedule_moves(paper):
    p = with_partners(paper)
    for key in ("a", "b", "someone"):
        before, after = schedule_for(paper, 5, key), schedule_for(p, 5, key)
        assert [t.__class__(**{**t.as_dict(), "partner": "robot"}) for t in after] == before
        analysed = [t.partner for t in after if not t.practice]
        assert Counter(analysed) == {"robot": 9, "human": 9}  # 18 trials: each kind half
        assert all(t.partner == "robot" for t in after if t.practice)  # practice: always the robot
    # an odd count: the kinds differ by at most one
    odd = p.model_copy(update={"schedule": p.schedule.model_copy(update={"trials": 7})})
    counts = Counter(t.partner for t in schedule_for(odd, 2, "x") if not t.practice)
    assert abs(counts["robot"] - counts["human"]) == 1


def test_between_participants_by_join_order(paper):
    p = with_partners(paper, design="between")
    kinds = [between_partner(p, 11, i) for i in range(10)]
    for block in range(5):  # permuted blocks: every pair of joiners has one of each
        assert sorted(kinds[2 * block: 2 * block + 2]) == ["human", "robot"]
    sched = schedule_for(p, 11, "k", participant_partner="human")
    assert {t.partner for t in sched if not t.practice} == {"human"}
    with pytest.raises(ValueError, match="not one of the protocol's partners"):
        schedule_for(p, 11, "k", participant_partner="alien")


def test_bad_sections_are_refused_naming_the_field(paper, tmp_path):
    with pytest.raises(ValueError, match="pairing: is set but conditions.partners"):
        with_partners(paper, partners=("robot",))
    with pytest.raises(ValueError, match="conditions.partners repeat"):
        with_partners(paper, partners=("human", "human"))
    with pytest.raises(ValueError, match='design "between" needs both'):
        with_partners(paper, partners=("human",), design="between")
    with pytest.raises(ValueError, match="on_partner_lost"):
        with_partners(paper, on_partner_lost="pause")
    with pytest.raises(ValueError, match="partner_grace_s"):
        with_partners(paper, partner_grace_s=120.0)  # longer than the trial's grace period (60 s)


def test_a_consent_text_that_does_not_tell_of_human_partners_is_refused_at_load(tmp_path):
    src = PROTOCOLS / "paper"
    for f in src.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    toml = (src / "protocol.toml").read_text()
    toml = toml.replace("[conditions]\n", '[conditions]\npartners = ["robot", "human"]\n', 1)
    (tmp_path / "protocol.toml").write_text(toml + "\n[pairing]\ntimeout_s = 30\n")
    with pytest.raises(ProtocolError, match=r"texts.consent \(en\).*another person may drive the other car"):
        load_protocol(tmp_path / "protocol.toml")
    with (tmp_path / "consent.md").open("a") as f:
        f.write("\nAnother participant, a real person, may drive the other car in some of your drives.\n")
    p = load_protocol(tmp_path / "protocol.toml")
    assert p.human_partners and p.pairing.timeout_s == 30


def test_between_participants_the_partner_kind_is_stored_at_join_and_drives_the_schedule(paper, tmp_path):
    """A study with partners between participants: each participant's kind is drawn at join in permuted
    blocks of join order (stored, migration 0017), and their schedule's analysed trials all have it."""
    from server.db import Database, queries

    p = with_partners(paper, design="between")
    db = Database(f"sqlite:///{tmp_path / 'study.sqlite'}")
    db.upgrade()
    with db.session() as s:
        study = queries.create_study(s, p, seed=21, status="open")
        people = [queries.create_participant(s, study) for _ in range(6)]
        kinds = [person.partner for person in people]
        assert kinds == [between_partner(p, 21, i) for i in range(6)]
        assert all(sorted(kinds[i:i + 2]) == ["human", "robot"] for i in (0, 2, 4))
        for person in people:
            sched = queries.schedule_of(person)
            assert {t.partner for t in sched if not t.practice} == {person.partner}
        robot_only = queries.create_study(s, paper, seed=21, status="open")
        assert queries.create_participant(s, robot_only).partner is None  # the paper: nothing stored
    db.dispose()
