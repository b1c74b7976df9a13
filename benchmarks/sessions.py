"""Concurrent driving sessions against a real server: tick lateness, missed ticks, frame latency,
CPU and memory (USS/PSS) per driver, and an arrival burst.

    python benchmarks/sessions.py --sessions 20 40 60 80 100 [--world sumo] [--start-method forkserver]
    python benchmarks/sessions.py --burst 20 50 10      # 50 join within 10 s while 20 are driving

For each N it starts `merge-study serve` on a free loopback port (N idle workers started ahead,
`--pool-size` to change that), runs N scripted participants through consent -> demographics ->
instructions -> the practice trial (400 m) over the WebSocket (one asyncio client process on the same
cores), arriving 10 per second, sending a keys message every 2 s but holding no key (a passive
participant: the robot must merge around them, so no drive ends early), and reads the server's tick timing
(GET /api/ops/timing, with the monitoring token: tests/procs.py, `ServeProcess.ops`). Lateness is the
worker's actual minus scheduled start of each tick; a tick a whole tick (0.2 s) late is missed. Frame
latency is the client's receive time minus the frame's
`sent_at` (same machine, same clock). CPU is the server, its fork server and its workers together
(200 % = both cores). Memory is sampled once mid-drive, per process, from /proc/PID/smaps (psutil):
USS (pages only that process holds) and PSS (shared pages divided among their sharers); RSS counts
shared pages once per process and so overstates a fork server's children many times over.

The burst run starts RUNNING drives, waits until they drive, then lets JOINING participants arrive
spread evenly over WITHIN_S seconds, with the node's default pool (2 idle started ahead) so that
the pool must grow under the load; it reports the lateness of every tick driven while the burst
lasts (the running drives and the arrivals' own), and how long an arrival waited for its first frame.
Targets (issue 14): 60 simultaneous drivers with p99 lateness <= 20 ms and no missed tick; memory
per additional driver <= 30 MB USS; the burst keeps the running drives within the lateness target.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.integration.live_server import live_server, quick_protocol  # noqa: E402

MB = 2**20


async def one_session(base: str, ws_base: str, link: str, index: int, stats: dict, toggle_up: bool = False,
                      gate: dict | None = None) -> str:
    """One participant; `toggle_up`: holds Up every other 2 s (an active participant, whose drive may
    collide), else holds no key (a passive one). `gate` ({"ready": counter list, "go": Event, "delay_s":
    seconds}): the participant gets ready (consent to instructions), then waits for `go` and opens its
    drive `delay_s` after it (every participant ready, all drives opening within a few seconds)."""
    t_join = time.monotonic()
    async with httpx.AsyncClient(base_url=base, timeout=60) as c:
        r = await c.get(link + f"?label=bench{index}", follow_redirects=False)
        token = r.headers["location"].rsplit("/", 1)[1]
        await c.post(f"/api/p/{token}/consent", json={"agree": True})
        await c.post(f"/api/p/{token}/demographics", json={"gender": "female", "age": 30, "driving_licence": True})
        await c.post(f"/api/p/{token}/instructions", json={})
    if gate is not None:
        gate["ready"].append(index)
        await gate["go"].wait()
        await asyncio.sleep(gate["delay_s"])
        t_join = time.monotonic()
    for attempt in range(20):  # a busy node closes with 1013: try again, as the page does
        try:
            async with websockets.connect(f"{ws_base}/ws/p/{token}", open_timeout=60) as ws:
                last_tick, seq = None, 0
                async for raw in ws:
                    now = time.time()
                    msg = json.loads(raw)
                    if msg["type"] == "frame":
                        if last_tick is None:
                            stats["first_frame_s"].append(time.monotonic() - t_join)
                        if msg["tick"] > 0:
                            stats["latency"].append((now - msg["sent_at"]) * 1000.0)
                            stats["driving"].add(index)
                            stats.setdefault("arrivals", {}).setdefault(index, []).append(
                                (time.monotonic(), msg["tick"]))
                        if last_tick is not None and msg["tick"] > last_tick + 1:
                            stats["gaps"].append(msg["tick"] - last_tick - 1)
                        last_tick = msg["tick"]
                        if msg["tick"] % 10 == 3:  # a keys message every 2 s (the path a page's key change
                            seq += 1  # takes); holding nothing, so the drive is a passive participant's
                            await ws.send(json.dumps({"type": "keys", "up": toggle_up and seq % 2 == 1,
                                                      "seq": seq}))
                    elif msg["type"] == "trial_end":
                        return msg["outcome"]
                    elif msg["type"] == "error" and msg.get("code") == "busy":
                        stats["busy"] += 1
                await asyncio.sleep(0.5 + 0.5 * (attempt % 3))
        except (OSError, websockets.WebSocketException):
            await asyncio.sleep(1.0)
    return "gave_up"


def late_by_phase(stats: dict, t0: float, split_s: float = 5.0, late_ms: float = 20.0) -> dict:
    """Frames that arrived late against their own session's 5 Hz grid (the grid's origin: the
    earliest arrival minus its tick times 0.2 s), counted in the first `split_s` seconds of the run
    and after: a start-up burst shows as late frames early on."""
    early = late = total_early = total_late = 0
    for rows in stats.get("arrivals", {}).values():
        origin = min(t - k * 0.2 for t, k in rows)
        for t, k in rows:
            is_late = (t - (origin + k * 0.2)) * 1000.0 > late_ms
            if t - t0 < split_s:
                total_early += 1
                early += is_late
            else:
                total_late += 1
                late += is_late
    return {"late_frames_first_5s": early, "frames_first_5s": total_early,
            "late_frames_after_5s": late, "frames_after_5s": total_late}


def server_tree(proc: psutil.Process) -> list[psutil.Process]:
    return [proc] + proc.children(recursive=True)


def cpu_seconds(proc: psutil.Process) -> float:
    total = 0.0
    for p in server_tree(proc):
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def memory(proc: psutil.Process) -> dict:
    """USS/PSS/RSS of the server, its helpers and its workers, mid-drive."""
    rows = []
    for p in server_tree(proc):
        try:
            info = p.memory_full_info()
            rows.append({"pid": p.pid, "ppid": p.ppid(), "uss": info.uss, "pss": info.pss, "rss": info.rss,
                         "cpu": sum(p.cpu_times()[:2])})
        except psutil.Error:
            pass
    server = next(r for r in rows if r["pid"] == proc.pid)
    others = [r for r in rows if r["pid"] != proc.pid]
    # workers: the processes holding a SUMO simulation are the busy ones; the fork server and the
    # resource tracker are the small non-worker helpers (no worker is younger than the drive, so the
    # busy workers are the N with the most CPU time)
    return {"server": server, "others": others}


def summarise_memory(mem: dict, n_busy: int) -> dict:
    others = sorted(mem["others"], key=lambda r: r["cpu"], reverse=True)
    busy = others[:n_busy]
    total_uss = mem["server"]["uss"] + sum(r["uss"] for r in mem["others"])
    total_pss = mem["server"]["pss"] + sum(r["pss"] for r in mem["others"])
    total_rss = mem["server"]["rss"] + sum(r["rss"] for r in mem["others"])
    return {
        "processes": 1 + len(mem["others"]),
        "uss_total_mb": total_uss / MB, "pss_total_mb": total_pss / MB, "rss_total_mb": total_rss / MB,
        "busy_worker_uss_mb": float(np.median([r["uss"] for r in busy])) / MB if busy else float("nan"),
        "busy_worker_pss_mb": float(np.median([r["pss"] for r in busy])) / MB if busy else float("nan"),
        "server_uss_mb": mem["server"]["uss"] / MB,
    }


def bench_protocol(road_m: float, countdown_s: int):
    """The paper's protocol with a short countdown whose practice trial (the one each participant
    drives here) is `road_m` long: a longer road keeps the drives overlapping for longer. The
    protocol's own road lengths are (100 m, road_m), so that it stays a valid protocol."""
    from study_protocol.schema import Protocol

    p = quick_protocol(countdown_s=countdown_s, practice_road_m=road_m)
    if road_m not in p.conditions.road_lengths_m:
        p = p.model_copy(update={"conditions": p.conditions.model_copy(update={"road_lengths_m": [100.0, road_m]})})
    return Protocol.model_validate(p.model_dump())


def _env(start_method: str) -> None:
    os.environ["MERGE_STUDY_WORKER_START"] = start_method


def run(n: int, world: str, pool_size: int | None, start_method: str, arrival_rate: float = 10.0,
        road_m: float = 400.0, toggle_up: bool = False, open_within_s: float | None = None,
        seed: int = 0) -> dict:
    """N participants arriving at `arrival_rate` per second, each driving one trial of `road_m`; the
    headline lateness is the steady window while all N drive at once (from the last arrival's first
    frame to the first drive's end), the `run_*` figures cover the whole run, arrivals included.
    `open_within_s`: every participant gets ready first (consent to instructions, not timed), then
    all open their drives at random moments within that many seconds (seeded by `seed`)."""
    _env(start_method)
    with tempfile.TemporaryDirectory() as tmp:
        protocol = bench_protocol(road_m, 1)
        pool = n if pool_size is None else pool_size
        with live_server(Path(tmp), protocol=protocol, pool_size=pool, world=world, timeout_s=180) as srv:
            server = psutil.Process(srv.process.pid)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:  # the pool has started its idle workers
                h = srv.ops("status")
                if h["idle_workers"] >= pool and h.get("workers_starting", 0) == 0:
                    break
                time.sleep(0.5)
            time.sleep(1.0)
            idle_mem = summarise_memory(memory(server), 0)
            srv.ops("timing/reset", "POST")
            cpu0 = cpu_seconds(server)
            t0 = time.monotonic()
            stats = {"latency": [], "gaps": [], "first_frame_s": [], "driving": set(), "busy": 0}
            mem_mid: dict = {}
            window: dict = {}

            async def main():
                tasks = []
                gates = [None] * n
                if open_within_s is not None:
                    rng = np.random.default_rng(seed)
                    go, ready = asyncio.Event(), []
                    gates = [{"go": go, "ready": ready, "delay_s": float(d)}
                             for d in rng.uniform(0.0, open_within_s, n)]
                for i in range(n):
                    tasks.append(asyncio.create_task(one_session(srv.base, srv.ws_base, srv.study_link, i, stats,
                                                                 toggle_up, gates[i])))
                    await asyncio.sleep(1.0 / arrival_rate)
                if open_within_s is not None:
                    while len(ready) < n and not any(t.done() for t in tasks):
                        await asyncio.sleep(0.1)
                    await asyncio.to_thread(srv.ops, "timing/reset", "POST")
                    nonlocal t0, cpu0
                    t0, cpu0 = time.monotonic(), cpu_seconds(server)
                    go.set()
                while len(stats["driving"]) < n and not any(t.done() for t in tasks):
                    await asyncio.sleep(0.1)
                if not any(t.done() for t in tasks):  # all N drive at once: the steady window
                    run_so_far = await asyncio.to_thread(srv.ops, "timing/reset", "POST")
                    window.update(t0=time.monotonic(), cpu0=cpu_seconds(server), lat0=len(stats["latency"]),
                                  run_so_far=run_so_far)
                    await asyncio.sleep(2.0)
                    mem_mid.update(await asyncio.to_thread(lambda: memory(server)))
                    while not any(t.done() for t in tasks):
                        await asyncio.sleep(0.1)
                    window.update(t1=time.monotonic(), cpu1=cpu_seconds(server), lat1=len(stats["latency"]),
                                  timing=await asyncio.to_thread(srv.ops, "timing"))
                return await asyncio.gather(*tasks)

            outcomes = asyncio.run(main())
            wall = time.monotonic() - t0
            cpu1 = cpu_seconds(server)
            rest = srv.ops("timing")  # since the window's start
            health = srv.ops("status")
    lat = np.array(stats["latency"]) if stats["latency"] else np.array([np.nan])
    mem = summarise_memory(mem_mid, n) if mem_mid else {}
    spans = [(rows[0][0], rows[-1][0]) for rows in stats.get("arrivals", {}).values() if rows]
    at_once = max((sum(1 for a, b in spans if a <= t <= b) for t, _ in spans), default=0)
    out = {
        "sessions": n, "world": world, "start_method": start_method, "pool_size": pool,
        "arrival_rate_per_s": arrival_rate, "road_m": road_m, "open_within_s": open_within_s, "seed": seed,
        "keys": "toggle" if toggle_up else "none",
        "outcomes": {o: outcomes.count(o) for o in set(outcomes)},
        "drove": len(stats["driving"]), "at_once": at_once,
        "node_uss_per_driver_mb": mem["uss_total_mb"] / n if mem else None,
        "frame_gaps": sum(stats["gaps"]), "wall_s": wall, "workers_spawned": health.get("workers_spawned"),
        "run_cpu_percent": 100.0 * (cpu1 - cpu0) / wall,
        "run_frame_latency_p50_ms": float(np.percentile(lat, 50)),
        "run_frame_latency_p99_ms": float(np.percentile(lat, 99)),
        "idle": idle_mem, **{f"mem_{k}": v for k, v in mem.items()},
    }
    if window.get("timing"):
        t = window["timing"]
        wl = np.array(stats["latency"][window["lat0"]:window["lat1"]]) if window["lat1"] > window["lat0"] \
            else np.array([np.nan])
        before = window["run_so_far"]
        out.update({
            "steady_s": window["t1"] - window["t0"], "ticks": t["ticks"], "lateness_p50_ms": t.get("p50_ms"),
            "lateness_p99_ms": t.get("p99_ms"), "lateness_max_ms": t.get("max_ms"), "missed_ticks": t["missed"],
            "frame_latency_p50_ms": float(np.percentile(wl, 50)), "frame_latency_p99_ms": float(np.percentile(wl, 99)),
            "cpu_percent": 100.0 * (window["cpu1"] - window["cpu0"]) / (window["t1"] - window["t0"]),
            # the arrivals (before the window) and the ends (after it), for the whole run's figures
            "arrivals_ticks": before["ticks"], "arrivals_lateness_p99_ms": before.get("p99_ms"),
            "arrivals_lateness_max_ms": before.get("max_ms"), "arrivals_missed_ticks": before["missed"],
            "after_window_missed_ticks": rest["missed"] - t["missed"],
            # the whole run: from the first drive's opening (with --open-within) to the last drive's end
            "run_missed_ticks": before["missed"] + rest["missed"],
            "run_lateness_p99_ms": max(v for v in (before.get("p99_ms"), rest.get("p99_ms"), 0.0) if v is not None),
        })
    else:
        out.update({"steady_s": 0.0, "ticks": rest["ticks"], "lateness_p50_ms": rest.get("p50_ms"),
                    "lateness_p99_ms": rest.get("p99_ms"), "lateness_max_ms": rest.get("max_ms"),
                    "missed_ticks": rest["missed"], "note": "no moment with all N driving at once"})
    return out


def run_burst(running: int, joining: int, within_s: float, world: str, start_method: str,
              pool_size: int = 2, road_m: float = 400.0, toggle_up: bool = False) -> dict:
    _env(start_method)
    with tempfile.TemporaryDirectory() as tmp:
        protocol = bench_protocol(road_m, 3)
        with live_server(Path(tmp), protocol=protocol, pool_size=pool_size, world=world, timeout_s=180) as srv:
            server = psutil.Process(srv.process.pid)
            time.sleep(3.0)
            first = {"latency": [], "gaps": [], "first_frame_s": [], "driving": set(), "busy": 0}
            burst = {"latency": [], "gaps": [], "first_frame_s": [], "driving": set(), "busy": 0}
            window: dict = {}

            async def main():
                tasks = [asyncio.create_task(one_session(srv.base, srv.ws_base, srv.study_link, i, first, toggle_up))
                         for i in range(running)]
                while len(first["driving"]) < running:  # all of them driving
                    await asyncio.sleep(0.2)
                await asyncio.sleep(1.0)
                await asyncio.to_thread(srv.ops, "timing/reset", "POST")
                window["cpu0"], window["t0"] = cpu_seconds(server), time.monotonic()
                for j in range(joining):
                    tasks.append(asyncio.create_task(one_session(srv.base, srv.ws_base, srv.study_link,
                                                                 running + j, burst, toggle_up)))
                    await asyncio.sleep(within_s / joining)
                # the burst lasts until the last arrival drives (or the first drives end)
                while len(burst["driving"]) < joining and not all(t.done() for t in tasks[:running]):
                    await asyncio.sleep(0.2)
                window["t1"], window["cpu1"] = time.monotonic(), cpu_seconds(server)
                window["timing"] = await asyncio.to_thread(srv.ops, "timing")
                window["health"] = await asyncio.to_thread(srv.ops, "status")
                return await asyncio.gather(*tasks)

            outcomes = asyncio.run(main())
    timing = window["timing"]
    ff = np.array(burst["first_frame_s"]) if burst["first_frame_s"] else np.array([np.nan])
    return {
        "running": running, "joining": joining, "within_s": within_s, "start_method": start_method,
        "outcomes": {o: outcomes.count(o) for o in set(outcomes)},
        "burst_window_s": window["t1"] - window["t0"],
        "ticks": timing["ticks"], "lateness_p50_ms": timing.get("p50_ms"), "lateness_p99_ms": timing.get("p99_ms"),
        "lateness_max_ms": timing.get("max_ms"), "missed_ticks": timing["missed"],
        "frame_gaps_running": sum(first["gaps"]), "frame_gaps_joining": sum(burst["gaps"]),
        "first_frame_p50_s": float(np.percentile(ff, 50)), "first_frame_max_s": float(np.nanmax(ff)),
        "busy_refusals": burst["busy"],
        "cpu_percent": 100.0 * (window["cpu1"] - window["cpu0"]) / (window["t1"] - window["t0"]),
        "workers_spawned": window["health"].get("workers_spawned"),
    }


def _fmt(v) -> str:
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, nargs="*", default=[])
    ap.add_argument("--world", default="sumo", choices=["sumo", "kinematic"])
    ap.add_argument("--pool-size", type=int, default=None, help="idle workers started ahead (default: N)")
    ap.add_argument("--start-method", default="forkserver", choices=["forkserver", "spawn"])
    ap.add_argument("--arrival-rate", type=float, default=10.0, help="sweep arrivals per second (default 10)")
    ap.add_argument("--road", type=float, default=400.0, help="the sweep's drive length [m] (default 400)")
    ap.add_argument("--keys", default="none", choices=["none", "toggle"],
                    help="none: a passive participant (default); toggle: Up held every other 2 s")
    ap.add_argument("--open-within", type=float, default=None, metavar="S",
                    help="every participant ready first, then all open their drives within S seconds")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each N (seeds 0, 1, ...)")
    ap.add_argument("--burst", type=float, nargs=3, metavar=("RUNNING", "JOINING", "WITHIN_S"))
    ap.add_argument("--json", type=Path, help="write every row as JSON here too")
    args = ap.parse_args()
    toggle_up = args.keys == "toggle"
    if not args.sessions and not args.burst:
        args.sessions = [5, 10, 20]
    load = os.getloadavg()
    print(f"machine: {platform.processor() or platform.machine()}, {psutil.cpu_count()} logical cores, "
          f"{psutil.virtual_memory().total / 2**30:.0f} GiB; load average at start {load[0]:.2f}; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    rows, bursts = [], []
    for n in args.sessions:
        for rep in range(args.repeat):
            rows.append(run(n, args.world, args.pool_size, args.start_method, args.arrival_rate, args.road,
                            toggle_up, args.open_within, seed=rep))
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
            if args.json:  # every row as it comes (a long sweep keeps what it measured)
                args.json.write_text(json.dumps({"sessions": rows, "bursts": bursts}, indent=1))
    if rows:
        cols = ["sessions", "seed", "drove", "at_once", "run_lateness_p99_ms", "run_missed_ticks",
                "node_uss_per_driver_mb", "steady_s", "ticks", "lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms",
                "missed_ticks", "frame_gaps", "frame_latency_p50_ms", "frame_latency_p99_ms", "cpu_percent",
                "arrivals_lateness_p99_ms", "arrivals_missed_ticks",
                "mem_busy_worker_uss_mb", "mem_busy_worker_pss_mb", "mem_uss_total_mb", "mem_pss_total_mb",
                "mem_rss_total_mb", "mem_processes"]
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for r in rows:
            print("| " + " | ".join(_fmt(r.get(c, "-")) for c in cols) + " |")
        if len(rows) > 1:
            ns = np.array([r["sessions"] for r in rows], dtype=float)
            uss = np.array([r.get("mem_uss_total_mb", np.nan) for r in rows])
            pss = np.array([r.get("mem_pss_total_mb", np.nan) for r in rows])
            print(f"\nmemory per additional driver (least-squares slope over N): "
                  f"USS {np.polyfit(ns, uss, 1)[0]:.1f} MB, PSS {np.polyfit(ns, pss, 1)[0]:.1f} MB")
        holding = [r["sessions"] for r in rows if (r["lateness_p99_ms"] or 0) <= 20 and r["missed_ticks"] == 0]
        print(f"largest N holding p99 <= 20 ms and no missed tick: {max(holding) if holding else 'none'}")
    if args.burst:
        running, joining, within = args.burst
        bursts.append(run_burst(int(running), int(joining), within, args.world, args.start_method,
                                road_m=args.road, toggle_up=toggle_up))
        b = bursts[-1]
        print("\nburst: " + ", ".join(f"{k} {_fmt(v)}" for k, v in b.items()))
    if args.json:
        args.json.write_text(json.dumps({"sessions": rows, "bursts": bursts}, indent=1))


if __name__ == "__main__":
    main()
