"""`merge-study serve`, run as the real command: a port in use, or a SQLite database whose folder does not
exist, is one line `error: ...` and exit code 2 before anything is started, printed or created;
`--create-db-dir` creates the folder, and the default `./data/` of a fresh folder is created as before."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import httpx

from tests.procs import ServeProcess, free_port


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items()
            if k not in ("MERGE_STUDY_DB_URL", "MERGE_STUDY_SECRET_KEY", "MERGE_STUDY_PORT", "MERGE_STUDY_HOST")}


def _serve(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server", "serve", "--world", "kinematic", *args],
                          capture_output=True, text=True, timeout=120, cwd=cwd, env=_env())


def _one_line(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr
    for f in fragments:
        assert f in lines[0], lines[0]
    assert proc.stdout == ""  # no link printed: nothing was started
    return lines[0]


def test_a_port_in_use_is_one_line_before_anything_starts(tmp_path):
    with socket.socket() as other:  # another server on the port
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        db = tmp_path / "study.sqlite"
        proc = _serve("--port", str(port), "--db", f"sqlite:///{db}", cwd=tmp_path)
    _one_line(proc, f"cannot listen on 127.0.0.1:{port}", "in use", "--port")
    # refused before the start-up: no database migrated, no secret key, no data folder
    assert list(tmp_path.iterdir()) == []


def test_a_missing_database_folder_is_refused_and_not_created(tmp_path):
    folder = tmp_path / "typo" / "dir"
    url = f"sqlite:///{folder / 'x.sqlite'}"
    proc = _serve("--port", str(free_port()), "--db", url, cwd=tmp_path)
    _one_line(proc, f"the database's folder {folder} does not exist", "--create-db-dir")
    assert list(tmp_path.iterdir()) == []
    # a file where the folder should be
    (tmp_path / "file").write_text("")
    proc = _serve("--port", str(free_port()), "--db", f"sqlite:///{tmp_path / 'file' / 'x.sqlite'}", cwd=tmp_path)
    _one_line(proc, f"{tmp_path / 'file'} is not a folder")


def test_create_db_dir_creates_the_folder_and_serves(tmp_path):
    folder = tmp_path / "new" / "dir"
    server = ServeProcess(tmp_path, f"sqlite:///{folder / 'x.sqlite'}", world="kinematic",
                          args=("--create-db-dir",)).launch()
    try:
        server.wait_ready(120)
        assert (folder / "x.sqlite").is_file() and server.study_link
    finally:
        server.stop()


def test_the_default_data_folder_is_created_on_a_fresh_folder(tmp_path):
    """The README's `merge-study serve` (no --db) in a folder without ./data/."""
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "server", "serve", "--world", "kinematic", "--port", str(port),
                             "--pool-size", "1", "--log-level", "warning"], cwd=tmp_path, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline, ok = time.monotonic() + 120, False
        while not ok and time.monotonic() < deadline and proc.poll() is None:
            try:
                ok = httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).status_code == 200
            except httpx.HTTPError:
                time.sleep(0.1)
        assert ok, proc.poll()
        assert (tmp_path / "data" / "merge-study.sqlite").is_file()
    finally:
        proc.terminate()
        out = proc.communicate(timeout=60)[0]
    assert "Participant link: " in out and "Traceback" not in out, out
