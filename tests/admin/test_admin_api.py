"""The admin JSON API through the ASGI client: studies from protocol files, links, the dashboard,
trials and their replay data, downloads. Bad input is a 4xx with a JSON detail and changes nothing."""

from __future__ import annotations

import csv
import io
import zipfile
from pathlib import Path

import pytest
from sqlalchemy import func, select

from server.db import queries
from server.db.models import Event, Participant, Study, Trial
from study_protocol import DEFAULT_PROTOCOL_PATH, load_protocol, protocol_hash
from tests.admin.conftest import drive, reach_trial

PAPER_TOML = DEFAULT_PROTOCOL_PATH.read_text(encoding="utf-8")
PAPER_DIR = DEFAULT_PROTOCOL_PATH.parent


def small_toml(trials: int = 2) -> str:
    return (PAPER_TOML.replace("trials = 18", f"trials = {trials}")
            .replace('name = "Double lane merge (Bansal et al., IROS 2018)"', 'name = "Pilot"'))


def _counts(db) -> tuple:
    with db.session() as s:
        return tuple(s.scalar(select(func.count()).select_from(t)) for t in (Study, Participant, Trial, Event))


def _create(client, csrf, **body):
    return client.post("/api/admin/studies", json=body, headers=csrf)


# --- studies -----------------------------------------------------------------------------------
def test_a_study_from_the_shipped_protocol_keeps_its_hash_and_starts_paused(logged_in):
    app, csrf = logged_in
    shipped = app.client.get("/api/admin/protocols").json()
    # the paper's first, then the examples: adaptive robots (paper-adaptive) and the view as a factor (views)
    assert [p["source"] for p in shipped] == ["shipped: paper", "shipped: paper-adaptive", "shipped: views"]
    assert shipped[0]["hash"] == protocol_hash(load_protocol())
    r = _create(app.client, csrf, shipped="paper", name="Spring cohort", seed=42)
    assert r.status_code == 201, r.text
    st = r.json()
    assert st["status"] == "paused" and st["name"] == "Spring cohort" and st["seed"] == 42
    assert st["protocol_hash"] == shipped[0]["hash"] and st["protocol"]["schedule"]["trials"] == 18
    assert st["study_link"].startswith("http://testserver/join/")
    assert st["crowdsourcing_link"] == st["study_link"] + "?PROLIFIC_PID="
    detail = app.client.get(f"/api/admin/studies/{st['id']}").json()
    assert detail["protocol"] == st["protocol"] and "Consent" in detail["protocol"]["text_content"]["consent"]
    # a paused study turns new participants away at its study-wide link
    join = "/join/" + st["study_link"].rsplit("/", 1)[1]
    assert app.client.get(join, follow_redirects=False).status_code == 409
    r = app.client.post(f"/api/admin/studies/{st['id']}/status", json={"status": "open"}, headers=csrf)
    assert r.status_code == 200 and r.json()["status"] == "open"
    assert app.client.get(join, follow_redirects=False).status_code == 303
    listed = app.client.get("/api/admin/studies").json()
    assert [s["id"] for s in listed][0] == st["id"] and listed[0]["participants"] == 1


def test_an_uploaded_protocol_with_its_texts_and_crowdsourcing_overrides(logged_in):
    app, csrf = logged_in
    texts = {"consent.md": "# Consent\nA pilot.", "instructions.md": "# Drive\n", "debrief.md": "# Thanks\n",
             "notes.md": "not named"}
    cs = {"external_id_param": "workerId", "completion_url": "https://app.prolific.com/submissions/complete?cc={code}",
          "completion_code": "C0DE42"}
    check = app.client.post("/api/admin/protocols/check", json={"toml": small_toml(), "file_name": "pilot.toml",
                                                                "texts": texts, "crowdsourcing": cs}, headers=csrf)
    assert check.status_code == 200, check.text
    preview = check.json()
    assert preview["source"] == "uploaded: pilot.toml" and preview["toml"] == small_toml()
    assert preview["protocol"]["crowdsourcing"] == cs
    assert preview["protocol"]["text_content"]["consent"] == texts["consent.md"]
    assert any("notes.md" in n for n in preview["notes"]) and any("overridden" in n for n in preview["notes"])
    assert _counts(app.db)[0] == 1  # checking stores nothing
    r = _create(app.client, csrf, toml=small_toml(), file_name="pilot.toml", texts=texts, crowdsourcing=cs, open=True)
    assert r.status_code == 201
    st = r.json()
    assert st["protocol_hash"] == preview["hash"] != protocol_hash(load_protocol())
    assert st["crowdsourcing_link"].endswith("?workerId=") and st["status"] == "open"
    with app.db.session() as s:
        stored = queries.get_protocol(queries.study_by_id(s, st["id"]))
    assert stored.crowdsourcing.completion_code == "C0DE42" and stored.schedule.trials == 2
    assert protocol_hash(stored) == st["protocol_hash"]
    # the external id from the protocol's own parameter joins once
    join = "/join/" + st["study_link"].rsplit("/", 1)[1]
    a = app.client.get(join + "?workerId=W1", follow_redirects=False).headers["location"]
    assert app.client.get(join + "?workerId=W1", follow_redirects=False).headers["location"] == a


def test_texts_the_upload_lacks_come_from_the_paper_and_are_named(logged_in):
    app, csrf = logged_in
    r = app.client.post("/api/admin/protocols/check", json={"toml": small_toml()}, headers=csrf)
    assert r.status_code == 200
    notes = r.json()["notes"]
    assert len(notes) == 4 and all("the paper's" in n for n in notes)  # consent, instructions, debrief, screened_out
    assert r.json()["protocol"]["text_content"]["debrief"] == (PAPER_DIR / "debrief.md").read_text()
    assert r.json()["protocol"]["text_content"]["screened_out"] == (PAPER_DIR / "screened_out.md").read_text()


BAD_PROTOCOLS = [
    ({"toml": "[study]\nname = 'x'\n[schedule]\ntrials = 0\n"}, 422, ["schedule.trials", "questionnaire"]),
    ({"toml": "not = [toml"}, 422, ["not valid TOML"]),
    ({"toml": PAPER_TOML.replace("gamma = 0.3", "gamma = 3.0")}, 422, ["reward.gamma"]),
    ({"toml": PAPER_TOML.replace("v_max_mps", "v_maximum_mps")}, 422, ["v_maximum_mps"]),
    ({"toml": PAPER_TOML.replace('consent = "consent.md"', 'consent = "../../../etc/passwd"')}, 422,
     ["texts.consent", "plain file name"]),
    ({"toml": PAPER_TOML.replace('consent = "consent.md"', 'consent = "/etc/passwd"')}, 422, ["texts.consent"]),
    ({"toml": PAPER_TOML, "texts": {"../x.md": "x"}}, 422, ["plain file name"]),
    ({"shipped": "nope"}, 422, ["no shipped protocol 'nope'"]),
    ({"shipped": "paper", "toml": PAPER_TOML}, 422, ["exactly one"]),
    ({}, 422, ["exactly one"]),
    ({"shipped": "paper", "crowdsourcing": {"completion_url": "javascript:alert(1)"}}, 422,
     ["crowdsourcing.completion_url"]),
    ({"shipped": "paper", "crowdsourcing": {"external_id_param": "label"}}, 422, ["external_id_param"]),
    ({"shipped": "paper", "crowdsourcing": {"external_id_param": "a b"}}, 422, ["external_id_param"]),
    ({"shipped": "paper", "crowdsourcing": {"completion_code": "has space"}}, 422, ["completion_code"]),
    ({"shipped": "paper", "seed": -1}, 422, ["seed"]),
    ({"shipped": "paper", "colour": "red"}, 422, ["colour"]),
    ({"toml": PAPER_TOML + "\n[[questionnaire]]\nid = 'q3'\ntext = 'More?'\n"
              "options = [{value = 0, label = 'a'}, {value = 1, label = 'b'}]\n"}, 422, ["questionnaire", "exactly 2"]),
]


def test_a_bad_protocol_is_refused_naming_the_field_and_nothing_is_stored(logged_in):
    app, csrf = logged_in
    before = _counts(app.db)
    for body, status, words in BAD_PROTOCOLS:  # one app for all: a fresh one each costs a second
        for path in ("/api/admin/protocols/check", "/api/admin/studies"):
            r = app.client.post(path, json=body, headers=csrf)
            assert r.status_code == status, (body, r.text)
            message = r.json()["detail"]["message"]
            for w in words:
                assert w in message, (body, message)
            assert "/tmp" not in message and "Traceback" not in message
    assert _counts(app.db) == before


def test_status_changes_and_bad_status_requests(logged_in):
    app, csrf = logged_in
    sid = app.default_study_id()
    for status in ("paused", "closed", "open"):
        r = app.client.post(f"/api/admin/studies/{sid}/status", json={"status": status}, headers=csrf)
        assert r.status_code == 200 and r.json()["status"] == status
    for body in ({"status": "archived"}, {}, {"status": "open", "x": 1}):
        r = app.client.post(f"/api/admin/studies/{sid}/status", json=body, headers=csrf)
        assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid"
    r = app.client.post("/api/admin/studies/999/status", json={"status": "open"}, headers=csrf)
    assert r.status_code == 404 and r.json()["detail"]["code"] == "unknown_study"
    assert app.client.get("/api/admin/studies/abc").status_code == 422
    with app.db.session() as s:
        assert queries.study_by_id(s, sid).status == "open"


# --- links -------------------------------------------------------------------------------------
def test_single_links_batches_and_their_csv(logged_in):
    app, csrf = logged_in
    sid = app.default_study_id()
    one = app.client.post(f"/api/admin/studies/{sid}/links", json={"label": "Ann (lab)"}, headers=csrf).json()
    assert [link["label"] for link in one["links"]] == ["Ann (lab)"]
    batch = app.client.post(f"/api/admin/studies/{sid}/links", json={"count": 12, "label": "mon"}, headers=csrf)
    assert batch.status_code == 201
    links = batch.json()["links"]
    assert [link["label"] for link in links][:2] == ["mon-001", "mon-002"] and links[-1]["label"] == "mon-012"
    assert len({link["url"] for link in links}) == 12 and all("/p/" in link["url"] for link in links)
    # each link is a participant page of its own
    token = links[0]["url"].rsplit("/", 1)[1]
    assert app.client.get(f"/api/p/{token}/state").json()["step"] == "consent"
    listed = app.client.get(f"/api/admin/studies/{sid}/links").json()
    assert [b["count"] for b in listed["batches"]] == [12, 1] and listed["batches"][0]["started"] == 0
    assert len(listed["links"]) == 13
    r = app.client.get(f"/api/admin/studies/{sid}/links.csv?batch={batch.json()['batch']}")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [row["label"] for row in rows] == [link["label"] for link in links]
    assert [row["url"] for row in rows] == [link["url"] for link in links]
    assert len(list(csv.DictReader(io.StringIO(app.client.get(f"/api/admin/studies/{sid}/links.csv").text)))) == 13
    assert app.client.get(f"/api/admin/studies/{sid}/links.csv?batch=00000000").status_code == 404


def test_bad_link_requests_change_nothing(logged_in):
    app, csrf = logged_in
    sid = app.default_study_id()
    before = _counts(app.db)
    for body in ({"count": 0}, {"count": 501}, {"count": "ten"}, {"label": "x" * 181}, {"count": 2, "prefix": "a"}):
        r = app.client.post(f"/api/admin/studies/{sid}/links", json=body, headers=csrf)
        assert r.status_code == 422, body
    assert app.client.post("/api/admin/studies/999/links", json={}, headers=csrf).status_code == 404
    app.client.post(f"/api/admin/studies/{sid}/status", json={"status": "closed"}, headers=csrf)
    r = app.client.post(f"/api/admin/studies/{sid}/links", json={"count": 3}, headers=csrf)
    assert r.status_code == 409 and r.json()["detail"]["code"] == "study_closed"
    assert _counts(app.db) == before


# --- dashboard, trials, replay ----------------------------------------------------------------------
@pytest.fixture
def pilot(logged_in):
    """A 2-trial study with: one participant done (3 trials, answered), one without a licence (screened
    out), one who declined, one with an aborted trial, one link never opened."""
    app, csrf = logged_in
    st = _create(app.client, csrf, toml=small_toml(), open=True).json()
    made = app.client.post(f"/api/admin/studies/{st['id']}/links", json={"count": 5, "label": "p"}, headers=csrf)
    tokens = [link["url"].rsplit("/", 1)[1] for link in made.json()["links"]]
    done, unlicensed, declined, dropped, _unused = tokens
    reach_trial(app.client, done)
    for index in range(3):
        drive(app.db, done)
        r = app.client.post(f"/api/p/{done}/answers", json={"trial_index": index, "q1": 2, "q2": index % 3,
                                                            "response_time_s": 2.5})
        assert r.status_code == 200
    assert r.json()["step"] == "debrief"
    app.client.post(f"/api/p/{unlicensed}/consent", json={"agree": True})
    r = app.client.post(f"/api/p/{unlicensed}/demographics", json={"gender": "female", "age": 30,
                                                                  "driving_licence": False})
    assert r.json()["step"] == "screened_out"  # the paper's eligibility: a driving licence
    app.client.post(f"/api/p/{declined}/consent", json={"agree": False})
    reach_trial(app.client, dropped)
    aborted_id = drive(app.db, dropped, abort="not back within the grace period")
    return app, csrf, st, tokens, aborted_id


def test_the_dashboard_shows_progress_balance_and_exclusions(pilot):
    app, csrf, st, tokens, aborted_id = pilot
    d = app.client.get(f"/api/admin/studies/{st['id']}/dashboard").json()
    by_label = {p["label"]: p for p in d["participants"]}
    assert by_label["p-001"]["status"] == "completed" and by_label["p-001"]["trials_ended"] == 3
    assert by_label["p-001"]["responses"] == 3 and by_label["p-001"]["completion_code"].startswith("MS-")
    assert by_label["p-003"]["status"] == "declined consent"
    assert by_label["p-004"]["status"] == "ready to drive" and by_label["p-004"]["trial_index"] == 1
    assert by_label["p-005"]["status"] == "link not opened" and by_label["p-005"]["last_seen_at"] is None
    assert all(p["last_seen_at"] for p in d["participants"] if p["label"] != "p-005")
    # two analysed trials of p-001 (its practice is not counted), none of the aborted one
    assert d["balance"]["analysed_trials"] == 2 and d["balance"]["conditions"] == 12
    assert sum(c["completed"] + c["collision"] + c["timeout"] for c in d["conditions"] if c["in_design"]) == 2
    assert d["balance"]["chi_square"] == pytest.approx(sum(
        (c["completed"] + c["collision"] + c["timeout"] - 2 / 12) ** 2 / (2 / 12) for c in d["conditions"]))
    reasons = {(x["label"], x["kind"]): x for x in d["exclusions"]}
    assert reasons[("p-002", "participant")]["reason"] == "screened out after the demographics: no driving licence"
    assert by_label["p-002"]["status"] == "screened out" and d["screened_out"] == 1
    assert reasons[("p-003", "participant")]["reason"] == "declined consent"
    trial = reasons[("p-004", "trial")]
    assert trial["trial_id"] == aborted_id and trial["reason"] == "aborted: not back within the grace period"
    assert len(d["exclusions"]) == 3


def test_the_trial_table_filters(pilot):
    app, csrf, st, tokens, aborted_id = pilot
    url = f"/api/admin/studies/{st['id']}/trials"
    every = app.client.get(url).json()
    assert every["total"] == 4 and len(every["rows"]) == 4
    done = [t for t in every["rows"] if t["label"] == "p-001"]
    assert [t["index"] for t in done] == [0, 1, 2] and done[0]["practice"]
    assert [a["column"] for a in done[1]["answers"]] == ["q1", "q2"] and done[1]["answers"][0]["label"] == "Yes"
    assert app.client.get(url + "?outcome=aborted").json()["rows"][0]["trial_id"] == aborted_id
    assert app.client.get(url + "?practice=exclude").json()["total"] == 2
    assert app.client.get(url + "?practice=only").json()["total"] == 2  # p-001's and p-004's practice trials
    assert app.client.get(url + "?answered=true").json()["total"] == 3
    assert app.client.get(url + "?participant=p-004").json()["total"] == 1
    pid = done[0]["public_id"]
    assert app.client.get(url + f"?participant={pid[:6]}").json()["total"] == 3
    alpha = done[1]["alpha"]
    assert all(t["alpha"] == alpha for t in app.client.get(url + f"?alpha={alpha}").json()["rows"])
    page = app.client.get(url + "?limit=2&offset=2").json()
    assert page["total"] == 4 and len(page["rows"]) == 2
    for bad in ("?outcome=won", "?practice=maybe", "?alpha=2", "?limit=0", "?offset=-1"):
        r = app.client.get(url + bad)
        assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid", bad


def test_the_alpha_filter_keeps_fixed_and_adaptive_robots_apart(pilot):
    """An adaptive robot stores the alpha it started at: the alpha filter alone is the fixed-alpha
    condition, `adaptive_rule` the adaptive one (with alpha: those that started at it)."""
    app, csrf, st, tokens, aborted_id = pilot
    url = f"/api/admin/studies/{st['id']}/trials"
    rows = app.client.get(url + "?participant=p-001").json()["rows"]
    fixed, adaptive = rows[1], rows[2]
    with app.db.session() as s:  # the third trial as an adaptive robot that started at the second's alpha
        t = s.get(Trial, adaptive["trial_id"])
        t.adaptive_rule, t.alpha = "complement", fixed["alpha"]
    at = app.client.get(url + f"?alpha={fixed['alpha']}").json()["rows"]
    assert fixed["trial_id"] in [t["trial_id"] for t in at]
    assert adaptive["trial_id"] not in [t["trial_id"] for t in at] and all(t["adaptive_rule"] is None for t in at)
    rule = app.client.get(url + "?adaptive_rule=complement").json()
    assert [t["trial_id"] for t in rule["rows"]] == [adaptive["trial_id"]] and rule["total"] == 1
    both = app.client.get(url + f"?adaptive_rule=complement&alpha={fixed['alpha']}").json()
    assert [t["trial_id"] for t in both["rows"]] == [adaptive["trial_id"]]
    assert app.client.get(url + "?adaptive_rule=match").json()["total"] == 0
    r = app.client.get(url + "?adaptive_rule=sometimes")
    assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid"


def test_a_trial_replays_from_its_ticks_with_its_answers(pilot):
    app, csrf, st, tokens, aborted_id = pilot
    rows = app.client.get(f"/api/admin/studies/{st['id']}/trials?participant=p-001").json()["rows"]
    r = app.client.get(f"/api/admin/trials/{rows[1]['trial_id']}")
    assert r.status_code == 200
    d = r.json()
    with app.db.session() as s:
        ticks = queries.ticks_of(s, rows[1]["trial_id"])
        trial = s.get(Trial, rows[1]["trial_id"])
    assert d["ticks"]["tick"] == [k.tick for k in ticks] and len(ticks) > 1  # the start state and at least one step
    assert d["ticks"]["human_y"] == [k.human_y for k in ticks] and d["ticks"]["keys"] == [k.keys for k in ticks]
    assert d["config"]["road"]["length_m"] == trial.road_length_m and d["config"]["tick_s"] == 0.2
    assert d["config"]["robot"] == {"colour": trial.robot_colour, "goal_lane": trial.human_lane}
    assert d["config"]["human"]["goal_lane"] == trial.robot_lane
    assert d["trial"]["outcome"] == trial.outcome and d["trial"]["answers"][1]["value"] == 1
    aborted = app.client.get(f"/api/admin/trials/{aborted_id}").json()
    assert aborted["trial"]["outcome"] == "aborted" and aborted["trial"]["answers"] == []
    assert [e["kind"] for e in aborted["events"]][-2:] == ["abort", "abort_reason"]
    assert app.client.get("/api/admin/trials/99999").status_code == 404


# --- downloads ---------------------------------------------------------------------------------
def _zip_tables(content: bytes) -> dict[str, list[dict]]:
    z = zipfile.ZipFile(io.BytesIO(content))
    out = {}
    for name in z.namelist():
        if name.endswith(".csv"):
            out[Path(name).stem] = list(csv.DictReader(io.StringIO(z.read(name).decode())))
        elif name.endswith((".md", ".json")):
            out[Path(name).name] = z.read(name).decode()
        else:
            out[Path(name).name] = z.read(name)  # e.g. ticks.parquet
    return out


def test_export_and_report_of_a_study_without_trials_are_clear(logged_in):
    app, csrf = logged_in
    st = _create(app.client, csrf, shipped="paper").json()
    r = app.client.get(f"/api/admin/studies/{st['id']}/export.zip")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert f'study{st["id"]}-export.zip' in r.headers["content-disposition"]
    tables = _zip_tables(r.content)
    assert tables["trials"] == [] and tables["participants"] == [] and len(tables["studies"]) == 1
    assert "codebook.md" in tables and f"protocol_study{st['id']}.json" in tables
    r = app.client.get(f"/api/admin/studies/{st['id']}/report")
    assert r.status_code == 409 and r.json()["detail"]["code"] == "no_data"
    assert "no ended trials yet" in r.json()["detail"]["message"]
    assert app.client.get("/api/admin/studies/999/export.zip").status_code == 404
    assert app.client.get("/api/admin/studies/999/report").status_code == 404
    assert app.client.get(f"/api/admin/studies/{st['id']}/report?format=pdf").status_code == 422


def test_the_study_archive_needs_a_login_and_is_a_valid_package(logged_in, tmp_path):
    import frictionless
    from fastapi.testclient import TestClient

    app, csrf = logged_in
    st = _create(app.client, csrf, shipped="paper").json()
    path = f"/api/admin/studies/{st['id']}/archive.zip"
    with TestClient(app.app) as stranger:
        r = stranger.get(path)
        assert r.status_code == 401 and r.json()["detail"]["code"] == "not_logged_in"
    assert app.client.get("/api/admin/studies/999/archive.zip").status_code == 404
    r = app.client.get(path)
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert f'study{st["id"]}-archive.zip' in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        z.extractall(tmp_path)
    root = tmp_path / f"merge-study-archive-study{st['id']}"
    assert frictionless.validate(str(root / "datapackage.json")).valid
    assert (root / "report" / "NOT_MADE.md").is_file()  # no trial yet: the archive says so instead
    assert (root / "protocol" / f"study{st['id']}" / "protocol.sha256").read_text().split()[0] == st["protocol_hash"]


def test_export_and_report_of_a_study_with_trials(pilot):
    app, csrf, st, tokens, aborted_id = pilot
    tables = _zip_tables(app.client.get(f"/api/admin/studies/{st['id']}/export.zip").content)
    assert len(tables["participants"]) == 5 and len(tables["trials"]) == 4 and len(tables["responses"]) == 3
    assert {t["outcome"] for t in tables["trials"]} >= {"aborted"} and len(tables["ticks"]) > 10
    assert all(t["study_id"] == str(st["id"]) for t in tables["trials"])
    assert "token" not in tables["participants"][0]
    r = app.client.get(f"/api/admin/studies/{st['id']}/report")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "<html" in r.text.lower() and "Pilot" in r.text
    z = zipfile.ZipFile(io.BytesIO(app.client.get(f"/api/admin/studies/{st['id']}/report?format=zip").content))
    names = z.namelist()
    prefix = f"study{st['id']}-report/"
    assert prefix + "report.html" in names and prefix + "stats.json" in names
    assert any(n.startswith(prefix + "figures/") and n.endswith(".png") for n in names)
