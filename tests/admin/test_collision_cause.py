"""Who caused a collision reaches the experimenter: the trial list, the dashboard and the export."""

from __future__ import annotations

import csv
import dataclasses
import io
import zipfile

from server.db import queries
from server.runtime import flow
from server.sim.model import Action, TaskModel
from server.sim.trial import Trial
from server.sim.world import HUMAN, ROBOT, KinematicWorld
from tests.admin.conftest import drive, reach_trial
from tests.admin.test_admin_api import _create, small_toml


def _collide(db, token: str, who: str) -> int:
    """Store the participant's current trial as a drive in which `who` turns into the other car."""
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        protocol = flow.protocol_of(p)
        # both cars at the same speed (the drawn start speeds differ by up to several m/s, and a car
        # turning toward one that pulls away can miss it): side by side, a turn into the other car hits
        spec = dataclasses.replace(flow.current_spec(p), robot_speed_mps=flow.current_spec(p).human_speed_mps)
        trial_row = flow.begin_trial(s, p, planner_mode="exact", world="kinematic", safety="none")
        trial_row.robot_speed_mps = spec.robot_speed_mps  # the row says the start the ticks start from
        model = TaskModel.from_protocol(protocol)
        trial = Trial(protocol, spec, KinematicWorld(model), model)
        trial.start()
        while not trial.done:
            h, r = trial.state.human, trial.state.robot
            assert h is not None and r is not None, "a car left the road before the cars touched"
            toward_h = Action.LEFT if r.x > h.x else Action.RIGHT
            toward_r = Action.LEFT if h.x > r.x else Action.RIGHT
            trial.step(toward_h if who == HUMAN else Action.STAY, toward_r if who == ROBOT else Action.STAY)
        result = trial.result()
        assert result.collision and model.collide(trial.state.human, trial.state.robot)
        queries.add_ticks(s, trial_row.id, trial.ticks)
        queries.finish_trial(s, trial_row.id, result)
        flow.trial_over(s, p, trial_row.index, result.outcome)
        return trial_row.id


def test_collision_causes_in_the_trial_list_dashboard_and_export(logged_in):
    app, csrf = logged_in
    st = _create(app.client, csrf, toml=small_toml(), open=True).json()
    made = app.client.post(f"/api/admin/studies/{st['id']}/links", json={"count": 2, "label": "c"}, headers=csrf)
    tokens = [link["url"].rsplit("/", 1)[1] for link in made.json()["links"]]
    ids = {}
    for token, who in zip(tokens, (ROBOT, HUMAN), strict=True):
        reach_trial(app.client, token)
        drive(app.db, token)  # the practice drive
        assert app.client.post(f"/api/p/{token}/answers", json={"trial_index": 0, "q1": 1, "q2": 1}).status_code == 200
        ids[who] = _collide(app.db, token, who)

    rows = {t["trial_id"]: t for t in app.client.get(f"/api/admin/studies/{st['id']}/trials").json()["rows"]}
    assert rows[ids[ROBOT]]["collision_cause"] == "robot" and rows[ids[HUMAN]]["collision_cause"] == "human"
    assert rows[ids[ROBOT]]["safety"] == "none"
    assert all(t["collision_cause"] is None for t in rows.values() if not t["collision"])

    d = app.client.get(f"/api/admin/studies/{st['id']}/dashboard").json()
    assert sum(c["collision_robot"] for c in d["conditions"]) == 1
    assert sum(c["collision_human"] for c in d["conditions"]) == 1
    assert sum(c["collision"] for c in d["conditions"]) == 2

    r = app.client.get(f"/api/admin/studies/{st['id']}/export.zip")
    assert r.status_code == 200
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        name = next(n for n in z.namelist() if n.endswith("trials.csv"))
        trials = list(csv.DictReader(io.StringIO(z.read(name).decode())))
        codebook = z.read(next(n for n in z.namelist() if n.endswith("codebook.md"))).decode()
    by_id = {int(t["trial_id"]): t for t in trials}
    assert by_id[ids[ROBOT]]["collision_cause"] == "robot" and by_id[ids[HUMAN]]["collision_cause"] == "human"
    assert by_id[ids[ROBOT]]["safety"] == "none"
    assert "collision_cause" in codebook and "safety_override" in codebook
