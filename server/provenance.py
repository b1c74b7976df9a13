"""Which code made a record: the package's version, and its git commit when it runs from a checkout.

Recorded with every study when it is created (`studies.software_version`, `studies.software_commit`),
written into the export (studies.csv, codebook.md) and into the report's stats.json.

- `package_version()`: the version in pyproject.toml when the package runs from a checkout (an
  editable install's metadata can be older than the checkout), else the installed distribution's
  (`merge-study`); None if neither is there.
- `git_commit()`: the commit checked out in the repository the package is imported from (40 hex
  digits), or None when the package is not in a git checkout (an installed wheel, a source archive),
  git is missing or refuses the directory. Never an error. A checkout with uncommitted changes
  still gives its HEAD commit: the commit names what the code was built on, not every byte of it.

Both are read once per process: a running process keeps the code it imported, whatever is checked
out later.
"""

from __future__ import annotations

import functools
import re
import subprocess
import tomllib
from importlib import metadata
from pathlib import Path

DISTRIBUTION = "merge-study"
# The directory holding server/, study_protocol/, analysis/: the repository root in a checkout,
# site-packages when installed from a wheel.
ROOT = Path(__file__).resolve().parents[1]
_COMMIT = re.compile(r"[0-9a-f]{40}([0-9a-f]{24})?")  # SHA-1 or SHA-256 object names


@functools.cache
def package_version() -> str | None:
    pyproject = ROOT / "pyproject.toml"
    if pyproject.is_file():  # a checkout (also an editable install): its own pyproject is the truth
        try:
            project = tomllib.loads(pyproject.read_text(encoding="utf-8")).get("project", {})
        except (OSError, tomllib.TOMLDecodeError):
            project = {}
        if project.get("name") == DISTRIBUTION and isinstance(project.get("version"), str):
            return project["version"]
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return None


@functools.cache
def git_commit() -> str | None:
    # Only the package's own checkout: without this test, git would search the parent directories
    # and could name the commit of an unrelated repository that happens to hold a virtualenv.
    if not (ROOT / ".git").exists():
        return None
    try:
        proc = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "HEAD"], capture_output=True,
                              text=True, timeout=10, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = proc.stdout.strip()
    if proc.returncode != 0 or not _COMMIT.fullmatch(commit):
        return None
    return commit


def provenance() -> dict[str, str | None]:
    """{"package": "merge-study", "version": ..., "commit": ...} of the code running now."""
    return {"package": DISTRIBUTION, "version": package_version(), "commit": git_commit()}
