"""The fault scenarios of docs/reliability.md against a live server, and their figures.

    eval "$(bash .ci/postgres.sh)"     # PostgreSQL for the PostgreSQL cases
    python benchmarks/faults.py [--repeat N] [-k EXPR]

Runs tests/faults (real `merge-study serve`, real workers; SQLite and PostgreSQL) N times and prints,
per fault and backend: faults injected, survived (the participant continued at the right step, no
acknowledged answer and no tick older than about a second lost), answers acknowledged and lost,
ticks checked and lost, how far the stored ticks were behind the last frame the client saw when the
fault struck (the most over the runs), and for the database lock the frames received during it (the
fewest) and the longest gap between frames around it.
Exit status 1 if any scenario failed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs of the whole fault suite")
    ap.add_argument("-k", default="", help="only the scenarios pytest -k selects")
    args = ap.parse_args()
    rows: list[dict] = []
    failed = 0
    started = time.monotonic()
    for _ in range(args.repeat):
        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            out = f.name
        cmd = [sys.executable, "-m", "pytest", "tests/faults", "-q", "-p", "no:cacheprovider"]
        if args.k:
            cmd += ["-k", args.k]
        run = subprocess.run(cmd, cwd=REPO, env={**os.environ, "MERGE_STUDY_FAULT_FIGURES": out})
        failed += run.returncode != 0
        try:
            rows += json.loads(Path(out).read_text() or "[]")
        except (OSError, json.JSONDecodeError):
            pass
        finally:
            Path(out).unlink(missing_ok=True)
    total: dict[tuple[str, str], dict] = defaultdict(lambda: defaultdict(float))
    for r in rows:
        t = total[(r["fault"], r["backend"])]
        for key in ("injected", "survived", "answers_acked", "answers_lost", "ticks_expected", "ticks_lost"):
            t[key] += r[key]
        if "stored_behind_s" in r:
            t["behind_s"] = max(t.get("behind_s", 0.0), r["stored_behind_s"])
        if "frames_during_lock" in r:
            t["min_frames_during_lock"] = min(t.get("min_frames_during_lock", 1e9), r["frames_during_lock"])
            t["max_gap_s"] = max(t.get("max_gap_s", 0.0), r["max_gap_s"])
    head = (f"| {'fault':<40} | {'backend':<10} | injected | survived | answers acked/lost | "
            "ticks checked/lost | stored behind | lock: frames, max gap |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for (fault, backend), t in sorted(total.items()):
        lock = (f"{int(t['min_frames_during_lock'])} in 5 s, {t['max_gap_s']:.2f} s"
                if "max_gap_s" in t else "")
        behind = f"{t['behind_s']:.1f} s" if "behind_s" in t else ""
        print(f"| {fault:<40} | {backend:<10} | {int(t['injected']):>8} | {int(t['survived']):>8} | "
              f"{int(t['answers_acked']):>8} / {int(t['answers_lost']):<7} | "
              f"{int(t['ticks_expected']):>8} / {int(t['ticks_lost']):<7} | {behind:>13} | {lock:<21} |")
    inj = sum(t["injected"] for t in total.values())
    surv = sum(t["survived"] for t in total.values())
    print(f"\n{int(inj)} faults injected, {int(surv)} survived; "
          f"{int(sum(t['answers_lost'] for t in total.values()))} acknowledged answers lost, "
          f"{int(sum(t['ticks_lost'] for t in total.values()))} ticks lost; "
          f"suite runs failed: {failed} of {args.repeat}; {time.monotonic() - started:.0f} s")
    return 1 if failed or surv < inj else 0


if __name__ == "__main__":
    raise SystemExit(main())
