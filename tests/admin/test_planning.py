"""The dashboard's planning jobs (server/api/admin/planning.py): the power curve of a study's protocol
with a shipped or the study's fitted population, and fitting the study's participants, each a real
`merge-study` subprocess; the errors for bad requests and a second job while one runs."""

from __future__ import annotations

import subprocess
import sys
import time
import tomllib

from server.bots.population import parse_population

JOB_TIMEOUT_S = 900  # a bound for a stuck job only: the tests wait on the job's state


def _wait(client, path: str) -> dict:
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while True:
        r = client.get(path)
        assert r.status_code == 200, r.text
        job = r.json()
        if job["state"] != "running":
            return job
        assert time.monotonic() < deadline, f"the job did not end: {job}"
        time.sleep(0.5)


def test_the_shipped_populations_are_offered_and_say_whether_they_are_fitted(logged_in):
    app, _ = logged_in
    r = app.client.get("/api/admin/populations")
    assert r.status_code == 200
    pops = {p["id"]: p for p in r.json()}
    assert pops["paper"]["fitted"] is True and pops["example"]["fitted"] is False


def test_power_and_fit_jobs_run_to_their_figures(logged_in, tmp_path):
    app, csrf = logged_in
    jobs = app.app.state.admin.jobs
    assert jobs.nice == 10  # below the drives on a node
    jobs.nice = 0  # here: the test suite's other processes must not starve the job
    sid = app.default_study_id()
    base = f"/api/admin/studies/{sid}"
    assert app.client.get(f"{base}/power").json()["state"] == "none"
    # the fit of a study nobody has driven in: the job fails and says why
    r = app.client.post(f"{base}/fit", json={}, headers=csrf)
    assert r.status_code == 202 and r.json()["state"] == "running"
    failed = _wait(app.client, f"{base}/fit")
    assert failed["state"] == "failed" and "no finished drive" in failed["message"]
    assert app.client.get(f"{base}/fit/population.toml").status_code == 404
    # two simulated participants in the study, then the fit of them
    db_url = app.app.state.admin.settings.db_url
    run = subprocess.run([sys.executable, "-m", "server", "virtual-study", "--db", db_url, "--study", str(sid),
                          "--participants", "2", "--human", "collaborative", "--world", "kinematic", "--jobs", "1"],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    r = app.client.post(f"{base}/fit", json={"include_simulated": True}, headers=csrf)
    assert r.status_code == 202
    again = app.client.post(f"{base}/fit", json={"include_simulated": True}, headers=csrf)
    assert again.status_code == 409 and again.json()["detail"]["code"] == "job_running"
    fit = _wait(app.client, f"{base}/fit")
    assert fit["state"] == "done", fit
    assert len(fit["result"]["participants"]) == 2
    assert all(abs(p["delay_s"] - 0.4) < 1e-9 for p in fit["result"]["participants"])  # the bots' 0.3 s: 2 steps
    file = app.client.get(f"{base}/fit/population.toml")
    assert file.status_code == 200 and "attachment" in file.headers["content-disposition"]
    parse_population({k: v for k, v in tomllib.loads(file.text).items() if k != "calibration"})
    # the power curve with that fitted population
    r = app.client.post(f"{base}/power", json={"population": "fitted", "sizes": [2, 3], "replicates": 10},
                        headers=csrf)
    assert r.status_code == 202, r.text
    power = _wait(app.client, f"{base}/power")
    assert power["state"] == "done", power
    res = power["result"]
    assert res["sizes"] == [2, 3] and res["replicates"] == 10 and res["pool_participants"] == 6
    assert res["tests"] and all(set(per) == {"2", "3"} for per in res["tests"].values())
    for per in res["tests"].values():
        for cell in per.values():
            assert 0.0 <= cell["ci_low"] <= cell["power"] <= cell["ci_high"] <= 1.0


def test_bad_planning_requests_are_refused_with_a_reason(logged_in):
    app, csrf = logged_in
    sid = app.default_study_id()
    base = f"/api/admin/studies/{sid}"
    cases = [({"population": "martians"}, 422, "unknown_population"),
             ({"population": "fitted"}, 422, "no_fit"),
             ({"sizes": [1]}, 422, "invalid"), ({"sizes": [2] * 7}, 422, "invalid"),
             ({"replicates": 5}, 422, "invalid"), ({"sizes": [10], "surprise": 1}, 422, "invalid")]
    for body, status, code in cases:
        r = app.client.post(f"{base}/power", json=body, headers=csrf)
        assert r.status_code == status and r.json()["detail"]["code"] == code, (body, r.text)
    assert app.client.get(f"{base}/power").json()["state"] == "none"  # nothing started
    assert app.client.post("/api/admin/studies/999/power", json={}, headers=csrf).status_code == 404
    assert app.client.post(f"{base}/fit", json={}).status_code == 403  # no CSRF token
    app.client.post("/api/admin/logout", headers=csrf)
    assert app.client.get(f"{base}/power").status_code == 401
