"""The README's commands given a wrong or missing database end in one line `error: ...` naming it,
exit code 2, no traceback, and create no file."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def _run(*args: str, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MERGE_STUDY_DB_URL", "MERGE_STUDY_SECRET_KEY")}
    return subprocess.run([sys.executable, "-m", "server", *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env=env)


CASES = [
    (("report", "--db", "sqlite:///missing.sqlite", "--out", "r"), "no database file at {cwd}/missing.sqlite"),
    (("report", "--db", "mysql://a@b/c", "--out", "r"), "unsupported database 'mysql'"),
    (("report", "--db", "postgresql://nobody@127.0.0.1:1/x", "--out", "r"), "cannot read postgresql+psycopg://"),
    (("report", "--export", "no-such-dir", "--out", "r"), "no-such-dir: export directory not found"),
    (("export", "--db", "sqlite:///missing.sqlite", "--out", "e"), "no database file at {cwd}/missing.sqlite"),
    (("virtual-study", "--participants", "1", "--db", "not-a-url", "--no-progress"), "not a database URL"),
    (("serve", "--db", "mysql://x@y/z"), "unsupported database 'mysql'"),
    # nodes sharing a PostgreSQL must share the cookie key: refused before any connection is tried
    (("serve", "--db", "postgresql://nobody@127.0.0.1:1/x"), "set MERGE_STUDY_SECRET_KEY"),
    (("serve", "--port", "99999"), "port: Input should be less than or equal to 65535"),
    (("migrate", "--db", "mysql://x@y/z"), "unsupported database 'mysql'"),
    (("admin", "list", "--db", "sqlite:///missing.sqlite"), "no database at {cwd}/missing.sqlite (--db)"),
    (("bot", "--url", "http://127.0.0.1:9"), "names no study"),
]


@pytest.mark.parametrize(("args", "fragment"), CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_a_wrong_or_missing_database_or_link_ends_in_one_line(tmp_path, args, fragment):
    proc = _run(*args, cwd=tmp_path)
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert fragment.format(cwd=tmp_path) in lines[0], lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing created
