"""Screen-out: the protocol's [eligibility] rules, checked on the demographics answers. A participant
who does not meet them is thanked and ends there (step `screened_out`), never reaching a drive."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.api.app import create_app
from server.db import queries
from server.db.models import Event, Participant, Study, Trial
from server.runtime import flow
from server.settings import Settings
from study_protocol import load_protocol
from study_protocol.schema import Protocol


def _app(tmp_path, protocol: Protocol | None = None):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    app = create_app(Settings(db_url=url, pool_size=0), world="kinematic", announce=lambda _line: None)
    client = TestClient(app)
    client.__enter__()
    db = app.state.db
    with db.session() as s:
        study = s.scalars(select(Study)).one()
        if protocol is not None:  # a second study with this protocol; its link is the one used
            study = queries.create_study(s, protocol, seed=3, status="open")
        link = study.study_link_token
    return client, db, link


@pytest.fixture
def paper(tmp_path):
    client, db, link = _app(tmp_path)
    yield client, db, link
    client.__exit__(None, None, None)


def _to_demographics(client, link: str, query: str = "") -> str:
    r = client.get(f"/join/{link}{query}", follow_redirects=False)
    token = r.headers["location"].rsplit("/", 1)[1]
    assert client.post(f"/api/p/{token}/consent", json={"agree": True}).json()["step"] == "demographics"
    return token


def test_the_paper_protocol_requires_a_driving_licence():
    protocol = load_protocol()
    assert protocol.eligibility.driving_licence is True and protocol.eligibility.active
    assert "driving licence" in protocol.text_content["screened_out"]


def test_no_licence_is_screened_out_after_the_demographics_and_never_drives(paper):
    client, db, link = paper
    token = _to_demographics(client, link)
    st = client.post(f"/api/p/{token}/demographics",
                     json={"gender": "female", "age": 30, "driving_licence": False}).json()
    assert st["step"] == "screened_out"
    assert "<h1>" in st["text_html"] and "driving licence" in st["text_html"]
    code = st["completion"]["code"]
    assert code.startswith(flow.SCREENED_OUT_PREFIX) and st["completion"]["url"] is None
    assert client.get(f"/api/p/{token}/state").json() == st  # a refresh lands here again
    # every later step is refused as finished, and nothing is created
    for action, body in [("instructions", {}), ("answers", {"trial_index": 0, "q1": 1, "q2": 1}),
                         ("demographics", {"gender": "female", "age": 30, "driving_licence": True}),
                         ("consent", {"agree": True})]:
        r = client.post(f"/api/p/{token}/{action}", json=body)
        assert r.status_code == 410 and r.json()["detail"]["code"] == "finished", action
        assert r.json()["detail"]["step"] == "screened_out"
    from starlette.websockets import WebSocketDisconnect

    with client.websocket_connect(f"/ws/p/{token}") as ws:
        assert ws.receive_json()["code"] == "finished"
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
    assert closed.value.code == 4410
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        assert p.step == "screened_out" and p.driving_licence is False and p.completion_code == code
        assert p.completed_at is None
        assert s.scalar(select(func.count(Trial.id)).where(Trial.participant_id == p.id)) == 0
        events = [(e.kind, e.detail) for e in s.scalars(select(Event).where(Event.participant_id == p.id))]
        assert ("screened_out", "no driving licence") in events


def test_a_licence_holder_goes_on_to_the_instructions_with_their_picture(paper):
    client, db, link = paper
    token = _to_demographics(client, link)
    st = client.post(f"/api/p/{token}/demographics",
                     json={"gender": "male", "age": 41, "driving_licence": True}).json()
    assert st["step"] == "instructions" and st["completion"] is None
    protocol = load_protocol()
    pv = st["preview"]
    assert pv["robot"]["colour"] in protocol.start.robot_palette
    assert pv["human"]["colour"] == protocol.start.human_colour
    assert pv["road"]["lane_width_m"] == protocol.road.lane_width_m
    # the first-person view's settings and the sound flag, as in hello
    assert pv["view_options"] == {**protocol.view.first_person.model_dump(), "sound": protocol.view.sound}
    # the other car signals towards its goal lane, which is the participant's lane
    frame = pv["frame"]
    assert frame["robot"]["lane"] == pv["human"]["goal_lane"] and pv["robot"]["goal_lane"] == frame["human"]["lane"]
    assert frame["robot_signal"] == ("right" if pv["robot"]["goal_lane"] < frame["robot"]["lane"] else "left")
    assert "indicator" in st["text_html"]
    assert client.post(f"/api/p/{token}/instructions", json={}).json()["step"] == "trial"


def _protocol(**eligibility) -> Protocol:
    p = load_protocol()
    return p.model_copy(update={"eligibility": p.eligibility.model_copy(update=eligibility)})


def test_age_rules_and_a_fixed_code_and_redirect(tmp_path):
    protocol = _protocol(driving_licence=None, age_min=21, age_max=40, completion_code="SCREENED1",
                         completion_url="https://example.org/done?cc={code}")
    client, db, link = _app(tmp_path, protocol)
    try:
        young = _to_demographics(client, link, "?PROLIFIC_PID=young")
        st = client.post(f"/api/p/{young}/demographics",
                         json={"gender": "female", "age": 19, "driving_licence": True}).json()
        assert st["step"] == "screened_out"
        assert st["completion"] == {"code": "SCREENED1", "url": "https://example.org/done?cc=SCREENED1"}
        old = _to_demographics(client, link)
        st = client.post(f"/api/p/{old}/demographics",
                         json={"gender": "male", "age": 41, "driving_licence": False}).json()
        assert st["step"] == "screened_out"
        ok = _to_demographics(client, link)
        st = client.post(f"/api/p/{ok}/demographics",
                         json={"gender": "male", "age": 40, "driving_licence": False}).json()
        assert st["step"] == "instructions"  # no licence rule in this protocol
        # joining again with the same crowdsourcing id lands on the screened-out page, not a new start
        r = client.get(f"/join/{link}?PROLIFIC_PID=young", follow_redirects=False)
        assert r.headers["location"].endswith(young)
        with db.session() as s:
            details = {p.external_id or p.token: d for p, d in s.execute(
                select(Participant, Event.detail).join(Event, Event.participant_id == Participant.id)
                .where(Event.kind == "screened_out"))}
        assert details == {"young": "younger than 21", old: "older than 40"}
    finally:
        client.__exit__(None, None, None)


def test_a_protocol_without_rules_screens_nobody_out(tmp_path):
    client, db, link = _app(tmp_path, _protocol(driving_licence=None))
    try:
        token = _to_demographics(client, link)
        st = client.post(f"/api/p/{token}/demographics",
                         json={"gender": "female", "age": 30, "driving_licence": False}).json()
        assert st["step"] == "instructions"
    finally:
        client.__exit__(None, None, None)


@pytest.mark.parametrize("table, message", [
    ("[eligibility]\ncompletion_code = \"C0DE42\"\n[crowdsourcing]\ncompletion_code = \"C0DE42\"\n",
     "must differ from crowdsourcing.completion_code"),
    ("[eligibility]\nage_min = 50\nage_max = 40\n", "age_min exceeds age_max"),
    ("[eligibility]\ndriving_licence = \"maybe\"\n", "eligibility.driving_licence"),
    ("[eligibility]\nlicence = true\n", "eligibility.licence"),
])
def test_bad_eligibility_tables_are_refused_with_the_field_named(tmp_path, table, message):
    from study_protocol import ProtocolError

    toml = (load_protocol.__globals__["DEFAULT_PROTOCOL_PATH"]).read_text()
    # drop the paper's own [eligibility] and [crowdsourcing] tables, then add the one under test
    lines, out, skip = toml.splitlines(), [], False
    for line in lines:
        if line.startswith("["):
            skip = line.strip() in ("[eligibility]", "[crowdsourcing]")
        if not skip:
            out.append(line)
    folder = tmp_path / "proto"
    folder.mkdir()
    for name in ("consent.md", "instructions.md", "debrief.md", "screened_out.md"):
        (folder / name).write_text("# text\n")
    (folder / "protocol.toml").write_text("\n".join(out) + "\n" + table)
    with pytest.raises(ProtocolError, match=message):
        load_protocol(folder / "protocol.toml")


def test_a_missing_screened_out_text_is_named(tmp_path):
    from study_protocol import ProtocolError

    folder = tmp_path / "proto"
    folder.mkdir()
    paper_dir = load_protocol.__globals__["DEFAULT_PROTOCOL_PATH"].parent
    for name in ("protocol.toml", "consent.md", "instructions.md", "debrief.md"):
        (folder / name).write_text((paper_dir / name).read_text())
    with pytest.raises(ProtocolError, match="texts.screened_out: file .*screened_out.md not found"):
        load_protocol(folder / "protocol.toml")
