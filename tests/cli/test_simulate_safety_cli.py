"""`merge-study simulate --safety`: the as-published planner is one setting away, and says so."""

from __future__ import annotations

import json
import subprocess
import sys


def _simulate(*args: str) -> dict:
    proc = subprocess.run([sys.executable, "-m", "server", "simulate", "--world", "kinematic", "--human", "keep",
                           "--road", "100", "--alpha", "1", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_the_layer_is_the_default_and_none_is_the_planner_as_published():
    seeds = [str(s) for s in range(1, 7)]
    default = [_simulate("--seed", s) for s in seeds]
    published = [_simulate("--seed", s, "--safety", "none") for s in seeds]
    assert {d["safety"] for d in default} == {"viable"} and {d["safety"] for d in published} == {"none"}
    # A participant who holds still is never touched with the layer ...
    assert [d["outcome"] for d in default if d["collision"]] == []
    # ... and the most selfish robot as published drives into them in most of these trials, to blame.
    hits = [d for d in published if d["collision"]]
    assert len(hits) >= len(seeds) // 2 and {d["collision_cause"] for d in hits} == {"robot"}


def test_a_bad_safety_value_is_refused_in_one_line():
    proc = subprocess.run([sys.executable, "-m", "server", "simulate", "--safety", "sometimes"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "--safety" in proc.stderr and "Traceback" not in proc.stderr
