"""Human-partner pairs through a real server (issue 29): session bots arrive GAP_S apart at a study whose
every trial is with a human partner, are paired in the lobby and drive their pair's drive; then lone
arrivals (one at a time, each after the last has fallen back) wait out the lobby's timeout.

    python benchmarks/pairs.py --pairs 20 --gap 2 [--lone 5] [--timeout 10] [--json out.json]
    python benchmarks/pairs.py --pairs 30 --gap 0.2          # the tick budget with 30 pairs at once

Reports: every pair completed (both bots at the debrief, both rows ended), no trial stored twice (one row
per participant and index, the ticks of each drive under one row only), no tick lost (each drive's ticks
0..n without a gap), the lobby's waits (p50/p95/max, from the node's /api/ops/lobby and from the rows'
`lobby_wait_s`), the fallbacks of the lone arrivals, and the node's tick lateness (/api/ops/timing).
Targets: wait p95 < 5 s with arrivals 2 s apart; a fallback for 100 % of lone arrivals; p99 lateness
<= 20 ms with 30 pairs on the 2-core machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from server.bots.client import BotResult, SessionBot, _sub_seed  # noqa: E402
from server.bots.virtual import HumanSpec  # noqa: E402
from tests.integration.live_server import live_server  # noqa: E402
from tests.pairing.helpers import pair_protocol  # noqa: E402


async def _arrivals(base: str, link: str, n: int, gap_s: float, seed: int) -> list:
    human = HumanSpec("collaborative", {"selfishness": 0.5})

    async def one(j: int):
        await asyncio.sleep(j * gap_s)  # the arrival schedule, not a synchronisation
        return await SessionBot(base, human=human, study_link=link, seed=_sub_seed(seed, j)).run()

    return list(await asyncio.gather(*(one(j) for j in range(n)), return_exceptions=True))


def _peak(spans) -> int:
    """The most drives open at once (a row's start, at its lobby entry, to its end)."""
    edges = sorted([(a, 1) for a, _ in spans] + [(b, -1) for _, b in spans if b is not None],
                   key=lambda e: (e[0], e[1]))
    peak = now = 0
    for _, step in edges:
        now += step
        peak = max(peak, now)
    return peak


def run(pairs: int, gap_s: float, lone: int, timeout_s: float, seed: int = 0) -> dict:
    from sqlalchemy import func, select

    from server.db.models import Tick, Trial

    protocol = pair_protocol(timeout_s=timeout_s, time_cap_s=15.0, road_m=200.0)
    with tempfile.TemporaryDirectory() as tmp, live_server(Path(tmp), protocol=protocol,
                                                           pool_size=min(pairs, 30)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        srv.ops("timing/reset", "POST")
        t0 = time.monotonic()
        results = asyncio.run(_arrivals(srv.base, link, 2 * pairs, gap_s, seed))
        paired_s = time.monotonic() - t0
        timing = srv.ops("timing")
        lobby_paired = srv.ops("lobby")
        lone_results = []
        for j in range(lone):  # one at a time: nobody to pair with
            lone_results += asyncio.run(_arrivals(srv.base, link, 1, 0.0, seed + 1000 + j))
        lobby = srv.ops("lobby")
        db = srv.db()
        with db.session() as s:
            trials = s.scalars(select(Trial)).all()
            per_key = Counter((t.participant_id, t.index) for t in trials)
            tick_counts = dict(s.execute(select(Tick.trial_id, func.count()).group_by(Tick.trial_id)).all())
            gaps = 0
            for tid, n in tick_counts.items():
                top = s.scalar(select(func.max(Tick.tick)).where(Tick.trial_id == tid))
                gaps += int(top + 1 != n)
            pair_rows = [t for t in trials if t.partner == "human"]
            hosts = [t for t in pair_rows if t.drive_trial_id is None]
            guests = [t for t in pair_rows if t.drive_trial_id is not None]
            out = {
                "pairs": pairs, "gap_s": gap_s, "lone": lone, "timeout_s": timeout_s,
                "bots_ok": sum(isinstance(r, BotResult) and r.step == "debrief" for r in results),
                "bot_errors": [repr(r) for r in results if not isinstance(r, BotResult)][:5],
                "pair_drives": len(hosts), "second_rows": len(guests),
                "pairs_completed": sum(t.outcome in ("completed", "collision", "timeout") for t in hosts),
                "outcomes": dict(Counter(t.outcome for t in hosts)),
                "rows_twice": sum(n > 1 for n in per_key.values()),
                "second_rows_with_ticks": sum(tick_counts.get(t.id, 0) > 0 for t in guests),
                "drives_with_a_tick_gap": gaps,
                "ticks_without_partner_keys": s.scalar(select(func.count()).select_from(Tick).where(
                    Tick.trial_id.in_([t.id for t in hosts]), Tick.partner_keys.is_(None))),
                "fallbacks": sum(t.partner == "fallback" for t in trials),
                "lone_fell_back": sum(isinstance(r, BotResult) and r.trials and r.trials[0].partner == "robot"
                                      for r in lone_results),
                "wait_rows_p50_s": float(np.percentile([t.lobby_wait_s for t in pair_rows], 50)),
                "wait_rows_p95_s": float(np.percentile([t.lobby_wait_s for t in pair_rows], 95)),
                "wait_rows_max_s": float(max(t.lobby_wait_s for t in pair_rows)),
                "lobby_after_pairs": lobby_paired, "lobby": lobby, "timing": timing,
                "wall_s": round(paired_s, 1),
                "peak_concurrent_pair_drives": _peak([(t.started_at, t.ended_at) for t in hosts]),
            }
        db.dispose()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--gap", type=float, default=2.0, help="seconds between arrivals")
    ap.add_argument("--lone", type=int, default=5, help="lone arrivals after the pairs")
    ap.add_argument("--timeout", type=float, default=10.0, help="the lobby's timeout [s]")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    out = run(args.pairs, args.gap, args.lone, args.timeout)
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
