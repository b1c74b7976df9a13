"""The criticality measures reach the experimenter: each trial's in the trial list, each condition's
summary on the dashboard (median min TTC, share below 1.5 s, ...), and the safety layer's proper
response per tick in the replay's ticks."""

from __future__ import annotations

import statistics

from sqlalchemy import select, update

from server.db import queries
from server.db.models import Participant, Tick, Trial
from server.sim.criticality import MEASURES, TTC_CRITICAL_S
from tests.admin.conftest import drive, reach_trial
from tests.admin.test_admin_api import _create, small_toml


def test_trial_list_dashboard_and_replay_show_the_measures(logged_in):
    app, csrf = logged_in
    st = _create(app.client, csrf, toml=small_toml(3), open=True).json()
    made = app.client.post(f"/api/admin/studies/{st['id']}/links", json={"count": 3, "label": "k"}, headers=csrf)
    tokens = [link["url"].rsplit("/", 1)[1] for link in made.json()["links"]]
    ids = []
    for token in tokens:
        reach_trial(app.client, token)
        for index in range(4):  # the practice drive and three analysed ones
            ids.append(drive(app.db, token))
            assert app.client.post(f"/api/p/{token}/answers",
                                   json={"trial_index": index, "q1": 1, "q2": 1}).status_code == 200
    with app.db.session() as s:
        stored = {t.id: t for t in s.scalars(select(Trial).where(Trial.id.in_(ids)))}
        assert all(t.min_lateral_gap_m is not None for t in stored.values())
        # the planner's record of one tick says the layer responded (the lead's safety layer writes it)
        s.execute(update(Tick).where(Tick.trial_id == ids[1], Tick.tick == 3).values(safety_response="brake"))
        expected = {k: {m: getattr(t, m) for m in MEASURES} for k, t in stored.items()}
        conditions: dict[tuple, list[Trial]] = {}
        for t in stored.values():
            if not t.practice:
                conditions.setdefault((t.road_length_m, t.alpha, t.adaptive_rule), []).append(t)

    rows = {t["trial_id"]: t for t in app.client.get(f"/api/admin/studies/{st['id']}/trials").json()["rows"]}
    for tid, want in expected.items():
        assert {m: rows[tid][m] for m in MEASURES} == want

    d = app.client.get(f"/api/admin/studies/{st['id']}/dashboard").json()
    seen = 0
    for c in d["conditions"]:
        trials = conditions.get((c["road_length_m"], c["alpha"], c["adaptive_rule"]), [])
        if not trials:
            assert c["criticality"] is None
            continue
        seen += len(trials)
        got = c["criticality"]
        ttc = [t.min_ttc_s for t in trials if t.min_ttc_s is not None]
        assert got["trials"] == len(trials) and got["ttc_trials"] == len(ttc)
        assert got["min_ttc_median_s"] == (statistics.median(ttc) if ttc else None)
        critical = sum(x < 1.5 for x in ttc)
        assert got["ttc_critical"] == critical and got["ttc_critical_share"] == critical / len(trials)
        assert got["ttc_critical_s"] == TTC_CRITICAL_S == 1.5
        pet = [t.pet_s for t in trials if t.pet_s is not None]
        assert got["pet_median_s"] == (statistics.median(pet) if pet else None)
    assert seen == 9  # every analysed trial is in one condition's summary; the practice drives in none

    detail = app.client.get(f"/api/admin/trials/{ids[1]}").json()
    assert detail["ticks"]["safety_response"][3] == "brake"
    assert {m: detail["trial"][m] for m in MEASURES} == expected[ids[1]]
    assert set(detail["ticks"]["safety_response"][:3]) == {None}


def test_trials_stored_before_the_measures_have_none(logged_in):
    app, csrf = logged_in
    st = _create(app.client, csrf, toml=small_toml(1), open=True).json()
    made = app.client.post(f"/api/admin/studies/{st['id']}/links", json={"count": 1}, headers=csrf)
    token = made.json()["links"][0]["url"].rsplit("/", 1)[1]
    reach_trial(app.client, token)
    drive(app.db, token)
    assert app.client.post(f"/api/p/{token}/answers", json={"trial_index": 0, "q1": 1, "q2": 1}).status_code == 200
    tid = drive(app.db, token)
    with app.db.session() as s:
        s.execute(update(Trial).values(**dict.fromkeys(MEASURES)))
        assert s.scalar(select(Participant.id).where(Participant.token == token)) is not None
    d = app.client.get(f"/api/admin/studies/{st['id']}/dashboard").json()
    assert all(c["criticality"] is None for c in d["conditions"])
    [row] = [r for r in app.client.get(f"/api/admin/studies/{st['id']}/trials").json()["rows"] if r["trial_id"] == tid]
    assert all(row[m] is None for m in MEASURES)
    with app.db.session() as s:
        assert queries.backfill_criticality(s) == 2
    d = app.client.get(f"/api/admin/studies/{st['id']}/dashboard").json()
    assert sum((c["criticality"] or {}).get("trials", 0) for c in d["conditions"]) == 1
