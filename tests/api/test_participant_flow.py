"""The participant's HTTP flow through the ASGI test client: every step, refreshes, wrong orders."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from server.api.app import create_app
from server.db import Database, queries
from server.db.models import Event, Participant, Response, Study, Trial
from server.runtime import flow
from server.settings import Settings


@pytest.fixture
def app_db(tmp_path):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    lines: list[str] = []
    app = create_app(Settings(db_url=url, pool_size=0), world="kinematic", announce=lines.append)
    with TestClient(app) as client:
        yield client, app.state.db, lines


def _join(client, lines, query="") -> str:
    link = lines[0].split("Participant link: ")[1].replace("http://127.0.0.1:8000", "")
    r = client.get(link + query, follow_redirects=False)
    assert r.status_code == 303
    return r.headers["location"].rsplit("/", 1)[1]


def _counts(db: Database) -> tuple:
    with db.session() as s:
        return tuple(s.scalar(select(func.count()).select_from(t)) for t in (Participant, Trial, Response, Event))


def _drive(db: Database, token: str, outcome: str = "completed") -> int:
    """Stand-in for the driving socket: the trial row is created, ended and the step moves on."""
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        trial = flow.begin_trial(s, p, planner_mode="exact", world="kinematic")
        queries.finish_trial(s, trial.id, None, outcome="aborted") if outcome == "aborted" else _finish(s, trial)
        flow.trial_over(s, p, trial.index, outcome)
        return trial.index


def _finish(s, trial):
    from server.sim.trial import AgentResult, TrialResult

    agent = AgentResult(success=True, merge_time_s=3.0, reward=5.0, exit_time_s=7.0)
    queries.finish_trial(s, trial.id, TrialResult("completed", False, 7.0, agent, agent, 36))


def test_fresh_database_gets_the_default_open_study(app_db):
    client, db, lines = app_db
    assert len(lines) == 1 and "/join/" in lines[0]
    with db.session() as s:
        study = s.scalars(select(Study)).one()
        assert study.status == "open" and "Bansal" in study.name


def test_every_step_in_order_with_a_refresh_at_each(app_db):
    client, db, lines = app_db
    token = _join(client, lines)

    def state():
        r = client.get(f"/api/p/{token}/state")
        assert r.status_code == 200
        again = client.get(f"/api/p/{token}/state").json()  # a refresh lands on the same step
        assert again["step"] == r.json()["step"] and again["trial_index"] == r.json()["trial_index"]
        return r.json()

    st = state()
    assert st["step"] == "consent" and "<h1>" in st["text_html"] and st["trials_total"] == 19
    assert client.post(f"/api/p/{token}/consent", json={"agree": True}).json()["step"] == "demographics"
    st = state()
    assert [g["value"] for g in st["demographics"]["genders"]][0] == "female"
    r = client.post(f"/api/p/{token}/demographics", json={"gender": "male", "age": 41, "driving_licence": True})
    assert r.json()["step"] == "instructions"
    assert "Controls" in state()["text_html"]
    st = client.post(f"/api/p/{token}/instructions", json={}).json()
    assert st["step"] == "trial" and st["trial_index"] == 0 and st["practice"]
    assert state()["step"] == "trial"
    for index in range(19):
        assert _drive(db, token) == index
        st = state()
        assert st["step"] == "questions" and st["trial_index"] == index
        assert [q["id"] for q in st["questions"]] == ["q1", "q2"]
        st = client.post(f"/api/p/{token}/answers",
                         json={"trial_index": index, "q1": index % 3, "q2": 2, "response_time_s": 1.5}).json()
        if index < 18:
            assert st["step"] == "trial" and st["trial_index"] == index + 1 and not st["practice"]
            assert st["analysed_done"] == index
    assert st["step"] == "debrief" and st["completion"]["code"].startswith("MS-")
    assert state()["completion"]["code"] == st["completion"]["code"]
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        assert p.gender == "male" and p.age == 41 and p.driving_licence and p.consent_at is not None
        assert [r.q1 for r in (t.response for t in p.trials)] == [i % 3 for i in range(19)]
        assert p.trials[0].practice and not any(t.practice for t in p.trials[1:])
        sched = queries.schedule_of(p)
        assert [(t.road_length_m, t.alpha) for t in p.trials] == [(t.road_length_m, t.alpha) for t in sched]


def test_wrong_order_requests_are_refused_and_change_nothing(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    before = _counts(db)
    r = client.post(f"/api/p/{token}/demographics", json={"gender": "male", "age": 41, "driving_licence": True})
    assert r.status_code == 409 and r.json()["detail"]["code"] == "wrong_step"
    assert r.json()["detail"]["step"] == "consent"
    r = client.post(f"/api/p/{token}/answers", json={"trial_index": 0, "q1": 1, "q2": 1})
    assert r.status_code == 409
    assert client.post(f"/api/p/{token}/instructions", json={}).status_code == 409
    assert _counts(db) == before
    assert client.get(f"/api/p/{token}/state").json()["step"] == "consent"


def test_bad_bodies_are_422_with_the_field_named(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    client.post(f"/api/p/{token}/consent", json={"agree": True})
    for body, field in [({"gender": "male", "age": "old", "driving_licence": True}, "age"),
                        ({"gender": "male", "age": 12, "driving_licence": True}, "age"),
                        ({"gender": "robot", "age": 30, "driving_licence": True}, "gender"),
                        ({"gender": "male", "age": 30}, "driving_licence"),
                        ({"gender": "male", "age": 30, "driving_licence": True, "x": 1}, "x")]:
        r = client.post(f"/api/p/{token}/demographics", json=body)
        assert r.status_code == 422, body
        assert r.json()["detail"]["code"] == "invalid" and field in r.json()["detail"]["message"]
    r = client.post(f"/api/p/{token}/demographics", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    with db.session() as s:
        assert queries.participant_by_token(s, token).gender is None


def test_answers_are_checked_idempotent_and_never_doubled(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    client.post(f"/api/p/{token}/consent", json={"agree": True})
    client.post(f"/api/p/{token}/demographics", json={"gender": "female", "age": 30, "driving_licence": True})
    client.post(f"/api/p/{token}/instructions", json={})
    _drive(db, token)
    r = client.post(f"/api/p/{token}/answers", json={"trial_index": 0, "q1": 7, "q2": 1})
    assert r.status_code == 422 and "q1" in r.json()["detail"]["message"]
    r = client.post(f"/api/p/{token}/answers", json={"trial_index": 3, "q1": 1, "q2": 1})
    assert r.status_code == 409 and r.json()["detail"]["code"] == "not_current_trial"
    body = {"trial_index": 0, "q1": 2, "q2": 1, "response_time_s": 2.5}
    assert client.post(f"/api/p/{token}/answers", json=body).json()["step"] == "trial"
    again = client.post(f"/api/p/{token}/answers", json=body)  # a retry after a lost reply
    assert again.status_code == 200 and again.json()["step"] == "trial" and again.json()["trial_index"] == 1
    r = client.post(f"/api/p/{token}/answers", json={**body, "q1": 0})
    assert r.status_code == 409 and r.json()["detail"]["code"] == "already_answered"
    with db.session() as s:
        rows = s.scalars(select(Response)).all()
        assert len(rows) == 1 and (rows[0].q1, rows[0].q2) == (2, 1)


def test_an_aborted_trial_skips_its_questions(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    client.post(f"/api/p/{token}/consent", json={"agree": True})
    client.post(f"/api/p/{token}/demographics", json={"gender": "female", "age": 30, "driving_licence": True})
    client.post(f"/api/p/{token}/instructions", json={})
    _drive(db, token, outcome="aborted")
    st = client.get(f"/api/p/{token}/state").json()
    assert st["step"] == "trial" and st["trial_index"] == 1


def test_declining_ends_the_study(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    assert client.post(f"/api/p/{token}/consent", json={"agree": False}).json()["step"] == "declined"
    r = client.post(f"/api/p/{token}/consent", json={"agree": True})
    assert r.status_code == 410 and r.json()["detail"]["code"] == "finished"


def test_unknown_tokens_and_links(app_db):
    client, db, lines = app_db
    r = client.get("/api/p/nope/state")
    assert r.status_code == 404 and r.json()["detail"]["code"] == "unknown_token"
    assert client.get("/p/nope").status_code == 404
    assert client.get("/join/nope", follow_redirects=False).status_code == 404


def test_study_link_takes_external_id_and_label(app_db):
    client, db, lines = app_db
    a = _join(client, lines, "?PROLIFIC_PID=5f1a&label=pilot")
    assert _join(client, lines, "?PROLIFIC_PID=5f1a") == a  # the same person again
    b = _join(client, lines)
    assert b != a
    bot = _join(client, lines, "?label=bot:keep&simulated=1")
    with db.session() as s:
        p = queries.participant_by_token(s, a)
        assert (p.external_id, p.label, p.simulated) == ("5f1a", "pilot", False)
        assert queries.participant_by_token(s, bot).simulated
        study = p.study
        queries.set_study_status(s, study, "paused")
    assert client.get(lines[0].split("8000")[1], follow_redirects=False).status_code == 409
    assert client.get(f"/p/{a}").status_code == 200


def test_oversized_body_is_413(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    r = client.post(f"/api/p/{token}/consent", content=b"{" + b" " * 20000 + b"}",
                    headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_nothing_reveals_the_condition(app_db):
    client, db, lines = app_db
    token = _join(client, lines)
    text = client.get(f"/api/p/{token}/state").text.lower()
    assert "alpha" not in text and "selfish" not in text and "autonomous" not in text
