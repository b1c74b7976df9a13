"""Placeholders in the protocol texts (study_protocol/texts.py): every shipped protocol's consent states the
number of drives its schedule gives, as the server renders it; an unknown placeholder is refused at load
with the file named; `{{` and `}}` write a literal brace."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from server.api.admin.protocols import ProtocolProblem, load_uploaded
from server.api.app import create_app
from server.db import queries
from server.db.models import Participant, Study
from server.settings import Settings
from study_protocol import ProtocolError, load_protocol
from study_protocol.texts import fill, unknown_placeholders

PROTOCOLS = Path(__file__).resolve().parents[2] / "study_protocol" / "protocols"
SHIPPED = sorted(p.parent.name for p in PROTOCOLS.glob("*/protocol.toml"))


def test_every_shipped_protocol_is_tested():
    assert {"paper", "paper-adaptive", "views"} <= set(SHIPPED)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('texts') / 'study.sqlite'}"
    application = create_app(Settings(db_url=url, pool_size=0), world="kinematic", announce=lambda _line: None)
    with TestClient(application) as client:
        yield client, application.state.db


def _numbers(html: str, pattern: str) -> list[int]:
    return [int(n) for n in re.findall(pattern, html)]


@pytest.mark.parametrize("name", SHIPPED)
def test_the_rendered_texts_state_the_counts_the_schedule_gives(app, name):
    client, db = app
    protocol = load_protocol(PROTOCOLS / name / "protocol.toml")
    for key, text in protocol.text_content.items():
        assert unknown_placeholders(text) == [], (name, key)
    # the counts are the schedule's, not written into the text
    assert not re.search(r"There\s+are\s+\d+\s+drives", protocol.text_content["consent"]), name
    with db.session() as s:
        link = queries.create_study(s, protocol, seed=11, status="open").study_link_token
    token = client.get(f"/join/{link}", follow_redirects=False).headers["location"].rsplit("/", 1)[1]
    with db.session() as s:
        p = s.scalars(select(Participant).where(Participant.token == token)).one()
        schedule = queries.schedule_of(p)
    drives, practice = len(schedule), sum(1 for spec in schedule if spec.practice)
    assert (drives, practice) == (protocol.schedule.trials + protocol.schedule.practice_trials,
                                  protocol.schedule.practice_trials)
    state = client.get(f"/api/p/{token}/state").json()
    assert state["step"] == "consent" and state["trials_total"] == drives
    assert _numbers(state["text_html"], r"There\s+are\s+(\d+)\s+drives") == [drives]
    assert "{" not in state["text_html"] and "}" not in state["text_html"]
    client.post(f"/api/p/{token}/consent", json={"agree": True})
    state = client.post(f"/api/p/{token}/demographics",
                        json={"gender": "female", "age": 30, "driving_licence": True}).json()
    assert state["step"] == "instructions"
    after = r"the\s+(\d+)\s+drives\s+after\s+(?:it|them)\s+count"
    assert _numbers(state["text_html"], after) == [drives - practice]
    assert "{" not in state["text_html"]


def _copy(tmp_path: Path, name: str = "paper") -> Path:
    folder = tmp_path / name
    shutil.copytree(PROTOCOLS / name, folder)
    return folder


@pytest.mark.parametrize(("text_file", "written"), [
    ("consent.md", "{drive}"), ("debrief.md", "{Drives}"), ("instructions.md", "{ trials }"),
    ("screened_out.md", "{0}"),
])
def test_an_unknown_placeholder_is_refused_at_load_with_the_file_named(tmp_path, text_file, written):
    folder = _copy(tmp_path)
    path = folder / text_file
    path.write_text(path.read_text() + f"\nYou do {written} things.\n")
    with pytest.raises(ProtocolError) as caught:
        load_protocol(folder / "protocol.toml")
    message = str(caught.value)
    assert message.startswith(f"{path}: texts.{text_file.removesuffix('.md')}: unknown placeholder {written}")
    assert "{drives}, {practice_drives}, {trials}" in message and len(message.splitlines()) == 1


def test_an_uploaded_protocol_with_an_unknown_placeholder_is_refused_naming_the_file():
    toml = (PROTOCOLS / "paper" / "protocol.toml").read_text()
    with pytest.raises(ProtocolProblem, match=r"consent\.md: texts\.consent: unknown placeholder \{laps\}"):
        load_uploaded(toml, {"consent.md": "There are {laps} laps."})


def test_literal_braces_and_other_braces_are_text(tmp_path):
    folder = _copy(tmp_path)
    consent = folder / "consent.md"
    consent.write_text("Write {{drives}} for the count, {{ or }} alone; {a=b} and { stay; {drives} drives.\n")
    protocol = load_protocol(folder / "protocol.toml")
    assert fill(protocol.text_content["consent"], {"drives": 19, "practice_drives": 1, "trials": 18}) == (
        "Write {drives} for the count, { or } alone; {a=b} and { stay; 19 drives.\n")


def test_a_stored_text_with_an_unknown_word_in_braces_still_renders(app):
    """A study stored before placeholders were checked keeps its text as written, never a 500."""
    client, db = app
    protocol = load_protocol()
    old = protocol.model_copy(update={"text_content": {**protocol.text_content, "consent": "Old {words} here."}})
    with db.session() as s:
        link = queries.create_study(s, old, seed=12, status="open").study_link_token
    token = client.get(f"/join/{link}", follow_redirects=False).headers["location"].rsplit("/", 1)[1]
    r = client.get(f"/api/p/{token}/state")
    assert r.status_code == 200 and "Old {words} here." in r.json()["text_html"]
    with db.session() as s:
        assert s.scalars(select(Study)).all()
