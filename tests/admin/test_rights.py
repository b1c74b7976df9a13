"""Participants' rights, the quota, the client's measurements and the pilot through the HTTP API (ASGI
test client, a real SQLite database; the trials are scripted as the worker would store them):
withdrawal under both `rights.on_withdraw` rules, the experimenter's deletion with its audit row
(and no route that alters the audit), the "study is full" join link, the page's measurements stored
once per ended trial, exported and used by the protocol's exclusion rules, and the pilot left out of
the analysis like simulated data."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from analysis.exclusions import apply_exclusions
from analysis.load import load_export
from server.api.app import create_app
from server.auth import hash_password
from server.db import queries
from server.db.export import export
from server.db.models import ClientMeasurement, Deletion, Event, Participant, Response, Study, Tick, Trial
from server.settings import Settings
from study_protocol import load_protocol
from tests.admin.conftest import PASSWORD, SECRET, USERNAME, AdminApp, drive, reach_trial

CLIENT = {"user_agent": "Mozilla/5.0 test", "viewport_w": 1280, "viewport_h": 720, "device_pixel_ratio": 2.0,
          "tz_offset_min": -60, "keyboard_used": True, "touch_only": False, "frames": 600, "fps_median": 60.0,
          "fps_p5": 48.5, "frame_gaps": 1, "max_frame_gap_ms": 140.0, "rtt_median_ms": 3.2, "rtt_max_ms": 9.0,
          "rtt_samples": 5, "blur_count": 1, "blur_s": 0.5, "hidden_s": 0.0,
          "focus_events": [{"kind": "blur", "t_s": 3.0}, {"kind": "focus", "t_s": 3.5}]}


@pytest.fixture(scope="module")
def logged_in(tmp_path_factory):
    """One app and logged-in client for the module (each test makes studies of its own): the app's
    start-up costs seconds, the tests milliseconds."""
    url = f"sqlite:///{tmp_path_factory.mktemp('rights') / 'study.sqlite'}"
    app = create_app(Settings(db_url=url, pool_size=0, secret_key=SECRET), world="kinematic", announce=lambda _: None)
    with TestClient(app) as client:
        with app.state.db.session() as s:
            queries.create_admin(s, USERNAME, hash_password(PASSWORD))
        admin = AdminApp(app, client, app.state.db, [])
        yield admin, {"X-CSRF-Token": admin.login()}


def _study(app, practice_trials: int = 1, **updates) -> tuple[int, str]:
    """A study of the paper's protocol (2 trials) with some tables replaced; returns its id and join path."""
    p = load_protocol()
    sched = p.schedule.model_copy(update={"trials": 2, "practice_trials": practice_trials})
    p = p.model_copy(update={"schedule": sched,
                             **{k: getattr(p, k).model_copy(update=v) for k, v in updates.items()}})
    with app.db.session() as s:
        study = queries.create_study(s, p, seed=11, status="open")
        return study.id, f"/join/{study.study_link_token}"


def _join(client, path: str, query: str = "") -> str:
    r = client.get(path + query, follow_redirects=False)
    assert r.status_code == 303, r.text
    return r.headers["location"].rsplit("/", 1)[1]


def _answer(client, token: str, index: int) -> dict:
    r = client.post(f"/api/p/{token}/answers", json={"trial_index": index, "q1": 2, "q2": 1, "response_time_s": 2.0})
    assert r.status_code == 200, r.text
    return r.json()


def _count(db, model, **where) -> int:
    with db.session() as s:
        q = select(func.count()).select_from(model)
        for k, v in where.items():
            q = q.where(getattr(model, k) == v)
        return s.scalar(q)


def _participant(db, token: str) -> Participant:
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        s.expunge(p)
        return p


def _export(db, tmp_path, study_id: int):
    out = tmp_path / f"export-{study_id}-{len(list(tmp_path.iterdir()))}"
    export(db, out, study_id=study_id)
    return out, load_export(out)


def test_a_flagged_withdrawal_keeps_the_data_out_of_the_export_and_the_page_says_so(logged_in, tmp_path):
    app, csrf = logged_in
    client = app.client
    study_id, join = _study(app, rights={"on_withdraw": "flag"})
    stays, leaves = _join(client, join, "?label=stays"), _join(client, join, "?label=leaves")
    for token in (stays, leaves):
        reach_trial(client, token)
        drive(app.db, token)
        _answer(client, token, 0)
    assert client.post(f"/api/p/{leaves}/withdraw", json={}).status_code == 422  # no confirmation, no withdrawal
    r = client.post(f"/api/p/{leaves}/withdraw", json={"confirm": True})
    assert r.status_code == 200 and r.json()["step"] == "withdrawn" and r.json()["on_withdraw"] == "flag"
    # kept, flagged: trials, ticks and answers still in the database, no deletion logged
    p = _participant(app.db, leaves)
    assert p.withdrawn_at is not None and p.data_deleted_at is None and p.gender == "female"
    assert _count(app.db, Trial, participant_id=p.id) == 1 and _count(app.db, Deletion) == 0
    # from then on: the same state, every other step refused, the socket's step check too
    assert client.get(f"/api/p/{leaves}/state").json()["step"] == "withdrawn"
    assert client.post(f"/api/p/{leaves}/withdraw", json={"confirm": True}).json()["step"] == "withdrawn"
    assert client.post(f"/api/p/{leaves}/answers", json={"trial_index": 1, "q1": 1, "q2": 1}).status_code == 410
    # never exported, never analysed; the other participant is
    _, data = _export(app.db, tmp_path, study_id)
    assert set(data.participants["label"]) == {"stays"}
    assert set(data.trials["participant_id"]) == {_participant(app.db, stays).public_id}
    # the dashboard names the withdrawal
    d = client.get(f"/api/admin/studies/{study_id}/dashboard").json()
    row = next(x for x in d["participants"] if x["public_id"] == p.public_id)
    assert row["withdrawn"] and not row["data_deleted"] and row["status"] == "withdrawn"


def test_deletions_by_withdrawal_and_by_the_experimenter_are_audited_and_the_audit_cannot_be_changed(logged_in,
                                                                                                    tmp_path):
    app, csrf = logged_in
    client = app.client
    study_id, join = _study(app)  # the paper's rule: a withdrawal deletes
    a, b, c = (_join(client, join, f"?PROLIFIC_PID=pid-{n}") for n in "abc")
    for token in (a, b, c):
        reach_trial(client, token)
        drive(app.db, token)
    pa, pb = _participant(app.db, a), _participant(app.db, b)
    with app.db.session() as s:
        tid = queries.trial_by_index(s, queries.participant_by_token(s, b), 0).id
    assert client.post(f"/api/p/{b}/trials/0/client", json=CLIENT).status_code == 201
    before = {m: _count(app.db, m) for m in (Trial, Tick, Response, Event, ClientMeasurement)}

    assert client.post(f"/api/p/{a}/withdraw", json={"confirm": True}).json()["step"] == "withdrawn"
    # the experimenter's deletion needs the CSRF token and a reason
    url = f"/api/admin/participants/{pb.public_id}/delete"
    assert client.post(url, json={"reason": "duplicate"}).status_code == 403
    assert client.post(url, json={"reason": ""}, headers=csrf).status_code == 422
    r = client.post(url, json={"reason": "took part twice"}, headers=csrf)
    assert r.status_code == 200, r.text
    assert r.json()["actor"] == "alice" and r.json()["kind"] == "experimenter" and r.json()["trials_deleted"] == 1
    assert client.post(url, json={"reason": "again"}, headers=csrf).json()["detail"]["code"] == "already_deleted"
    assert client.post(f"/api/admin/participants/{'0' * 32}/delete", json={"reason": "x"},
                       headers=csrf).status_code == 404

    # nothing of theirs is left but the tombstone; the third participant is untouched
    for p in (pa, pb):
        gone = _participant(app.db, p.token)
        assert gone.data_deleted_at is not None and gone.external_id is None and gone.age is None
        assert _count(app.db, Trial, participant_id=p.id) == 0 and _count(app.db, Event, participant_id=p.id) <= 1
    assert _count(app.db, ClientMeasurement, trial_id=tid) == 0
    assert _count(app.db, Trial) == before[Trial] - 2 and _count(app.db, Tick) < before[Tick]
    assert client.get(f"/api/p/{a}/state").json()["step"] == "withdrawn"
    assert client.get(f"/api/p/{b}/state").json()["step"] == "removed"

    # one audit row per deletion: who, when, whose public id, why; never the data
    audit = client.get(f"/api/admin/studies/{study_id}/deletions").json()
    assert [(d["participant_public_id"], d["kind"], d["actor"]) for d in audit] == [
        (pa.public_id, "withdrawal", "participant"), (pb.public_id, "experimenter", "alice")]
    assert audit[1]["reason"] == "took part twice" and all(d["at"] for d in audit)
    assert "pid-a" not in str(audit) and "female" not in str(audit)
    # no route alters it: every route under the audit's path only reads, other methods are refused
    paths = {path: set(ops) for path, ops in client.app.openapi()["paths"].items() if "deletion" in path}
    assert paths == {"/api/admin/studies/{study_id}/deletions": {"get"}}
    for method in ("PUT", "PATCH", "DELETE", "POST"):
        r = client.request(method, f"/api/admin/studies/{study_id}/deletions", headers=csrf, json={})
        assert r.status_code == 405
    assert len(client.get(f"/api/admin/studies/{study_id}/deletions").json()) == 2

    _, data = _export(app.db, tmp_path, study_id)
    assert set(data.participants["external_id"]) == {"pid-c"}
    # a withdrawn participant joining again with their id is a new participant (their data are gone)
    assert _join(client, join, "?PROLIFIC_PID=pid-a") != a


def test_the_quota_stops_new_participants_and_lets_the_others_finish(logged_in):
    app, csrf = logged_in
    client = app.client
    study_id, join = _study(app, recruitment={"max_completed": 1})
    first, second = _join(client, join, "?PROLIFIC_PID=first"), _join(client, join, "?PROLIFIC_PID=second")
    pilot = client.post(f"/api/admin/studies/{study_id}/pilot", headers=csrf).json()
    bot = _join(client, join, "?simulated=1")
    for token in (first, second, bot, pilot["url"].rsplit("/", 1)[1]):
        reach_trial(client, token)
    for token in (bot, pilot["url"].rsplit("/", 1)[1], first):  # bots and pilots do not fill the quota
        for index in range(3):
            drive(app.db, token)
            state = _answer(client, token, index)
        assert state["step"] == "debrief"
        if token != first:
            assert client.get(join, follow_redirects=False).status_code == 303, "not full yet"
    d = client.get(f"/api/admin/studies/{study_id}/dashboard").json()
    assert d["quota"] == {"completed": 1, "max_completed": 1, "full": True}
    r = client.get(join + "?PROLIFIC_PID=third", follow_redirects=False)
    assert r.status_code == 409 and "This study is full" in r.text
    with app.db.session() as s:
        assert s.scalar(select(func.count()).where(Participant.external_id == "third")) == 0
    # already in: the second participant drives on, and comes back through the link with their cookie
    drive(app.db, second)
    assert _answer(client, second, 0)["step"] == "trial"
    assert client.get(join + "?PROLIFIC_PID=second", follow_redirects=False).status_code == 303
    # a withdrawal frees the place: deleted or withdrawn participants are not counted
    client.post(f"/api/p/{first}/withdraw", json={"confirm": True})
    assert client.get(f"/api/admin/studies/{study_id}/dashboard").json()["quota"]["full"] is False
    assert client.get(join + "?PROLIFIC_PID=third", follow_redirects=False).status_code == 303


def test_client_measurements_are_stored_once_exported_and_exclude_by_the_protocols_rule(logged_in, tmp_path):
    app, csrf = logged_in
    client = app.client
    study_id, join = _study(app, practice_trials=0, exclusions={"min_fps": 30.0, "max_blur_s": 2.0})
    smooth, slow, away, unmeasured = (_join(client, join, f"?label={n}") for n in ("smooth", "slow", "away", "none"))
    for token in (smooth, slow, away, unmeasured):
        reach_trial(client, token)
        drive(app.db, token)
        _answer(client, token, 0)
    # the next trial has not started: nothing to attach the measurements to; it is not ended yet
    assert client.post(f"/api/p/{smooth}/trials/1/client", json=CLIENT).json()["detail"]["code"] == "unknown_trial"
    with app.db.session() as s:
        p = queries.participant_by_token(s, smooth)
        queries.start_trial(s, p, queries.schedule_of(p)[1], planner_mode="exact", world="kinematic")
    assert client.post(f"/api/p/{smooth}/trials/1/client", json=CLIENT).json()["detail"]["code"] == "not_ended"

    assert client.post(f"/api/p/{smooth}/trials/0/client", json=CLIENT).status_code == 201
    again = client.post(f"/api/p/{smooth}/trials/0/client", json={**CLIENT, "fps_median": 1.0})
    assert again.status_code == 409 and again.json()["detail"]["code"] == "already_recorded"
    # bounded and validated: a clear 422, nothing stored
    for bad in ({**CLIENT, "focus_events": [{"kind": "blur", "t_s": 1.0}] * 201}, {**CLIENT, "fps_median": -1},
                {**CLIENT, "user_agent": "x" * 513}, {**CLIENT, "extra": 1}, {**CLIENT, "viewport_w": "wide"}):
        r = client.post(f"/api/p/{slow}/trials/0/client", json=bad)
        assert r.status_code == 422, bad
    assert _count(app.db, ClientMeasurement) == 1
    assert client.post(f"/api/p/{slow}/trials/0/client",
                       json={**CLIENT, "fps_median": 12.0, "fps_p5": 8.0}).status_code == 201
    assert client.post(f"/api/p/{away}/trials/0/client",
                       json={**CLIENT, "blur_s": 1.0, "hidden_s": 6.5}).status_code == 201
    with app.db.session() as s:
        row = s.scalars(select(ClientMeasurement).order_by(ClientMeasurement.trial_id)).first()
        assert (row.viewport_w, row.viewport_h, row.device_pixel_ratio, row.rtt_median_ms) == (1280, 720, 2.0, 3.2)
        assert '"kind":"blur"' in row.focus_events

    out, data = _export(app.db, tmp_path, study_id)
    client_csv = (out / "client.csv").read_text()
    assert client_csv.count("\n") == 4 and "Mozilla/5.0 test" in client_csv
    assert "## `client.csv`" in (out / "codebook.md").read_text()
    by_label = dict(zip(data.participants["participant_id"], data.participants["label"], strict=True))
    assert sorted(data.trials["client_fps_median"].dropna()) == [12.0, 60.0, 60.0]
    analysed = apply_exclusions(data, load_export_protocol(study_id, app))
    kept = {by_label[pid] for pid in analysed.trials["participant_id"]}
    assert kept == {"smooth", "none"}
    steps = {e.rule: e.trials for e in analysed.exclusions}
    assert steps["low_fps"] == 1 and steps["lost_focus"] == 1
    assert any("no measurements" in n for n in analysed.notes)
    # the dashboard flags both, and says the protocol's rules exclude them
    flags = client.get(f"/api/admin/studies/{study_id}/dashboard").json()["client_flags"]
    assert sorted((f["fps_median"], f["hidden_s"], f["excluded"]) for f in flags) == [(12.0, 0.0, True),
                                                                                      (60.0, 6.5, True)]


def load_export_protocol(study_id: int, app):
    with app.db.session() as s:
        return queries.get_protocol(s.get(Study, study_id))


def test_the_pilot_takes_the_participant_pages_and_is_left_out_like_simulated_data(logged_in, tmp_path):
    app, csrf = logged_in
    client = app.client
    study_id, _ = _study(app)
    with app.db.session() as s:
        queries.set_study_status(s, s.get(Study, study_id), "paused")  # a pilot before the study opens
    assert client.post(f"/api/admin/studies/{study_id}/pilot", headers={"X-CSRF-Token": "forged"}).status_code == 403
    r = client.post(f"/api/admin/studies/{study_id}/pilot", headers=csrf)
    assert r.status_code == 201
    url = r.json()["url"]
    token = url.rsplit("/", 1)[1]
    assert client.get(f"/p/{token}").status_code == 200
    assert client.get(f"/api/p/{token}/state").json()["step"] == "consent"
    reach_trial(client, token)
    drive(app.db, token)
    _answer(client, token, 0)
    drive(app.db, token)
    _answer(client, token, 1)
    p = _participant(app.db, token)
    assert p.pilot and not p.simulated and p.label == "pilot by alice"
    _, data = _export(app.db, tmp_path, study_id)
    assert data.participants["pilot"].tolist() == [True]
    protocol = load_export_protocol(study_id, app)
    analysed = apply_exclusions(data, protocol)
    assert analysed.n_trials == 0 and {e.rule: e.trials for e in analysed.exclusions}["pilot"] == 1
    assert apply_exclusions(data, protocol, include_simulated=True).n_trials == 1
    d = client.get(f"/api/admin/studies/{study_id}/dashboard").json()
    assert d["participants"][0]["pilot"] and sum(c["ended"] for c in d["conditions"]) == 0
    assert any(x["reason"] == "the experimenter's pilot" for x in d["exclusions"])


@pytest.mark.parametrize("field", ["max_completed"])
def test_a_quota_below_one_is_refused_by_the_protocol(field):
    from pydantic import ValidationError

    from study_protocol.schema import Recruitment, Rights

    with pytest.raises(ValidationError):
        Recruitment(**{field: 0})
    with pytest.raises(ValidationError):
        Rights(on_withdraw="forget")
