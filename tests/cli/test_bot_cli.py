"""`merge-study bot` against a real `merge-study serve`: it needs a link (it reads no local database),
bad links and options end in one line, and the driver options reach the bot's driver."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import httpx
import pytest

from tests.integration.live_server import live_server, quick_protocol


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(tmp_path_factory.mktemp("bot-cli"), protocol=quick_protocol(), world="kinematic") as srv:
        yield srv


def _bot(*args: str, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}
    return subprocess.run([sys.executable, "-m", "server", "bot", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def _one_line(proc: subprocess.CompletedProcess, code: int, *fragments: str) -> str:
    assert proc.returncode == code, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


def test_a_server_url_without_a_link_says_which_link_to_pass(server, tmp_path):
    proc = _bot("--url", server.base, "--human", "gap", cwd=tmp_path)
    _one_line(proc, 2, f"{server.base} names no study", f"--url {server.base}/join/LINK", "--study-link",
              "--token")
    assert list(tmp_path.iterdir()) == []  # no local database was looked for (or created)
    assert "--db" not in _bot("--help", cwd=tmp_path).stdout


def test_a_wrong_link_ends_in_one_line(server, tmp_path):
    proc = _bot("--url", f"{server.base}/join/not-a-link", "--human", "keep", "--quiet", cwd=tmp_path)
    _one_line(proc, 1, "bot 0", "joining the study failed", "404")
    assert json.loads(proc.stdout)["error"]


def _declined_token(server) -> str:
    with httpx.Client(base_url=server.base) as client:
        r = client.get(server.study_link, follow_redirects=False)
        token = r.headers["location"].rsplit("/", 1)[1]
        assert client.post(f"/api/p/{token}/consent", json={"agree": False}).json()["step"] == "declined"
    return token


@pytest.mark.parametrize(("options", "reflex", "ttc"), [
    ((), True, 1.0),
    (("--reflex", "off"), False, 1.0),
    (("--reflex", "on", "--reflex-ttc-s", "0.6"), True, 0.6),
])
def test_the_driver_options_reach_the_bot(server, tmp_path, options, reflex, ttc):
    # a participant who declined: the bot fetches the state and ends at once, printing its driver
    token = _declined_token(server)
    proc = _bot("--url", f"{server.base}/p/{token}", "--human", "gap", "--min-gap-m", "11", *options, "--quiet",
                cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout)
    assert line["step"] == "declined" and line["human"] == "gap"
    assert line["params"]["reflex"] is reflex and line["params"]["min_gap_m"] == 11.0
    assert line["params"]["reflex_ttc_s"] == ttc and line["params"]["delay_s"] == 0.3


@pytest.mark.parametrize(("options", "fragment"), [
    (("--human", "keep", "--min-gap-m", "3"), "--min-gap-m is not a parameter of keep"),
    (("--human", "keep", "--reflex-ttc-s", "0"), "reflex_ttc_s"),
    (("--human", "reckless"), "unknown human model 'reckless'"),
])
def test_bad_driver_options_end_in_one_line(server, tmp_path, options, fragment):
    _one_line(_bot("--url", server.base + server.study_link, *options, cwd=tmp_path), 2, fragment)


def test_a_bad_reflex_value_is_refused(server, tmp_path):
    proc = _bot("--url", server.base + server.study_link, "--reflex", "maybe", cwd=tmp_path)
    assert proc.returncode == 2 and "'maybe' is not one of 'on', 'off'" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_withdrawn_participant_ends_its_bot_cleanly_and_the_other_bots_go_on(tmp_path):
    """Two bots; one participant withdraws during a drive (its socket closes 4411): that bot ends at step
    `withdrawn` with a line saying so, the other plays on to the debrief, and the command exits 0."""
    import time

    from sqlalchemy import select

    from server.db.models import Participant, Trial

    # The withdrawal must reach the server while the drive it found is still open. A gap bot merges within
    # seconds, and on a busy machine the POST has landed after the drive ended (completed, twice in CI-like
    # runs), so the drive is found in a 10 s countdown (the most a protocol allows): the window is the countdown
    # plus the drive.
    protocol = quick_protocol(trials=2, countdown_s=10, time_cap_s=25.0)
    with live_server(tmp_path, protocol=protocol, world="kinematic", pool_size=2) as srv:
        env = {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}
        cli = subprocess.Popen([sys.executable, "-m", "server", "bot", "--url", srv.base + srv.study_link,
                                "--human", "gap", "--participants", "2", "--quiet"], cwd=tmp_path, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            db = srv.db()
            token, deadline = None, time.monotonic() + 120
            while token is None and time.monotonic() < deadline and cli.poll() is None:
                with db.session() as s:  # a drive that has begun and not ended
                    token = s.scalar(select(Participant.token).join(Trial, Trial.participant_id == Participant.id)
                                     .where(Trial.outcome.is_(None)).limit(1))
                if token is None:
                    time.sleep(0.05)
            db.dispose()
            if token is None:
                cli.kill()
                pytest.fail(f"no drive began (bot exit {cli.poll()}): {cli.communicate()[1][-2000:]}")
            r = httpx.post(f"{srv.base}/api/p/{token}/withdraw", json={"confirm": True}, timeout=30)
            assert r.status_code == 200 and r.json()["step"] == "withdrawn", r.text
            out, err = cli.communicate(timeout=400)
        finally:
            if cli.poll() is None:
                cli.kill()
                cli.communicate()
    assert cli.returncode == 0, err
    assert "Traceback" not in err and "BotError" not in err and "error" not in err, err
    lines = {line["token"]: line for line in map(json.loads, out.strip().splitlines())}
    assert len(lines) == 2 and lines[token]["step"] == "withdrawn" and lines[token]["completion_code"] is None
    assert lines[token]["trials"] and lines[token]["trials"][-1]["outcome"] == "aborted"
    (other,) = (line for t, line in lines.items() if t != token)
    assert other["step"] == "debrief" and other["completion_code"] and len(other["trials"]) == 3
    assert f"bot {lines[token]['bot']}: its participant withdrew from the study (step withdrawn)" in err
