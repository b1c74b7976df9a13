"""The README's pilot step as a new experimenter follows it: `merge-study virtual-study` (the command
as the README writes it, made small), then `merge-study report` as the README shows it, then the
command the report prints; real processes of the installed `merge-study` command."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
COMMAND = shutil.which("merge-study")


def _env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "MERGE_STUDY_DB_URL"}


def _run(words: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    assert COMMAND is not None, "the merge-study command is not on PATH (pip install -e .)"
    assert words[0] == "merge-study"
    return subprocess.run([COMMAND, *words[1:]], capture_output=True, text=True, cwd=cwd, env=_env(),
                          timeout=timeout)


def _readme_command(name: str) -> list[str]:
    """The first `merge-study NAME ...` command of the README's step 4 (Pilot it)."""
    text = (REPO / "README.md").read_text(encoding="utf-8")
    step = re.search(r"^4\. Pilot it:(.*?)^5\. ", text, re.S | re.M)
    assert step, "README: step 4 'Pilot it' not found"
    found = re.search(rf"`(merge-study {name} [^`]+)`", step.group(1))
    assert found, f"README step 4 shows no `merge-study {name}` command"
    return shlex.split(found.group(1))


def _set(words: list[str], option: str, value: str) -> list[str]:
    if option in words:
        i = words.index(option)
        return [*words[:i + 1], value, *words[i + 2:]]
    return [*words, option, value]


def test_virtual_study_then_report_as_the_readme_shows(tmp_path):
    # the README's command, small: 2 participants on the kinematic world
    pilot = _readme_command("virtual-study")
    db_url = next(w for w in pilot if w.startswith("sqlite:///"))
    pilot = _set(_set(pilot, "--participants", "2"), "--world", "kinematic") + ["--jobs", "2", "--no-progress"]
    proc = _run(pilot, tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["trials"] == 2 * 19 and summary["params"]["reflex"] is True
    # it tells how to analyse its data: this database (absolute, so from any folder) and study
    database = (tmp_path / db_url.removeprefix("sqlite:///")).resolve()
    printed = re.search(r"^Analyse it: (merge-study report .*)$", proc.stderr, re.M)
    assert printed, proc.stderr
    assert printed.group(1) == summary["report_command"]
    analyse = shlex.split(printed.group(1))
    assert analyse[analyse.index("--db") + 1] == f"sqlite:///{database}"
    assert "--include-simulated" in analyse and analyse[analyse.index("--study-id") + 1] == str(summary["study_id"])

    # the report as step 7 shows it, without asking for simulated data: it says why it is empty
    plain = _run(["merge-study", "report", "--db", db_url, "--out", "plain"], tmp_path)
    assert plain.returncode == 0, plain.stderr
    first = plain.stdout.splitlines()[0]
    assert first.startswith("No trial analysed: all 36 trials are simulated"), plain.stdout
    assert "--include-simulated" in first
    page = (tmp_path / "plain" / "report.html").read_text(encoding="utf-8")
    assert 'id="simulated-only"' in page and "--include-simulated" in page
    # the instruction it prints gets the trials, run from another folder
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    again = _run(shlex.split(first.split("to analyse them: ", 1)[1]), elsewhere)
    assert again.returncode == 0, again.stderr
    # (the same command with the flag added, so into the same --out, here under the other folder)
    assert again.stdout.splitlines()[0] == "36 trials of 2 participants analysed; report: plain/report.html"
    assert "Warning" not in again.stderr, again.stderr
    stats = json.loads((elsewhere / "plain" / "stats.json").read_text(encoding="utf-8"))
    assert stats["meta"]["n_trials_analysed"] == 36 and stats["meta"]["include_simulated"] is True
    # and the one virtual-study printed does the same
    printed_run = _run(analyse, elsewhere)
    assert printed_run.returncode == 0 and printed_run.stdout.startswith("36 trials of 2 participants analysed")
    page = (elsewhere / "report" / "report.html").read_text(encoding="utf-8")
    assert 'id="simulated-only"' not in page
