"""The virtual study's Ray engine (`merge-study virtual-study --engine ray`; docs/ray.md).

Every simulated participant is one Ray task. The task touches no database: it simulates the
participant's trials (`server.bots.participant.simulate_participant`, the same parts a local worker
runs) and returns them as a shard; this process stores each shard as it arrives through the same
flow the local workers use (`store_shard`), so the stored rows are the same, seed for seed. Why
shards and not tasks writing to the database themselves, as the local workers do: a task on a
cluster node cannot reach the SQLite file on this machine (nor, often, a PostgreSQL server
listening on loopback), and one writer keeps SQLite free of lock contention. The cost is that this
process stores every row; docs/benchmarks.md measures it (`store_seconds`), a small share of the run.

Each task runs in a process of its own (`max_calls=1`: the worker exits after one task). libsumo
holds one simulation per process and Ray reuses worker processes across tasks by default; a reused
worker would start the next participant's SUMO while the last one's is still loaded in the process.

This module imports Ray at its top: only `--engine ray` imports it (`server.bots.virtual.ray_engine`),
so the server and the local engine never need it.
"""

from __future__ import annotations

import logging
import socket
import time
from collections.abc import Callable

import ray
from ray.exceptions import RayError
from ray.util.queue import Queue

from server.bots.participant import HumanSpec, Partners, Shard, VirtualStudyError, simulate_participant, store_shard
from server.bots.response import ResponseModel
from server.db import Database
from server.db.models import Participant
from server.runtime import flow
from study_protocol.schedule import TrialSpec
from study_protocol.schema import Protocol


@ray.remote(max_calls=1, num_cpus=1)
def _participant_task(protocol: Protocol, participant_id: int, public_id: str, specs: list[TrialSpec],
                      world_kind: str, human: HumanSpec, response: ResponseModel, progress: Queue | None,
                      partners: Partners | None = None) -> Shard:
    """One participant in a fresh worker process; one progress message per trial simulated."""
    report = None if progress is None else (lambda: progress.put(1))
    return simulate_participant(protocol, participant_id, public_id, specs, world_kind, human, response, report,
                                partners)


def unreachable(address: str, timeout_s: float = 5.0) -> str | None:
    """Why the Ray head at `address` (`HOST:PORT` or `ray://HOST:PORT`) cannot be reached, or None.

    `ray.init` retries an address where nothing listens for ever, so the command tries the port
    first. `auto` (the cluster of this node) is left to Ray."""
    if address == "auto":
        return None
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        return "not HOST:PORT"
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


class RayRun:
    """A connection to Ray for one virtual study: a local Ray of `jobs` CPUs started here (and shut
    down by `close`), the cluster at `address`, or the Ray this process is already connected to
    (left running: whoever connected owns it)."""

    def __init__(self, address: str | None, jobs: int):
        self.owned = not ray.is_initialized()
        if self.owned:
            why = None if address is None else unreachable(address)
            if why is not None:
                raise VirtualStudyError(f"cannot reach the Ray cluster at {address}: {why}")
            options = dict(log_to_driver=False, logging_level=logging.WARNING)  # stdout is the JSON summary
            try:
                if address is None:
                    # "local": a new Ray of our own, never a cluster `ray start` left on this machine
                    ray.init(address="local", num_cpus=jobs, include_dashboard=False, **options)
                else:
                    ray.init(address=address, **options)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = f"the Ray cluster at {address}" if address else "a local Ray"
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                raise VirtualStudyError(f"cannot start or reach {where}: {first}") from None
        self.cpus = int(ray.cluster_resources().get("CPU", 0))
        if self.cpus < 1:
            self.close()
            raise VirtualStudyError("the Ray cluster has no CPU to run the participants on")

    def close(self) -> None:
        if self.owned and ray.is_initialized():
            ray.shutdown()
        self.owned = False

    def run(self, db_url: str, ids: list[int], world: str, humans: list[HumanSpec], response: ResponseModel,
            total: int, on_progress: Callable[[int, int], None] | None,
            partners: Partners | None = None) -> tuple[list[dict], float]:
        """Run the participants `ids` as tasks (participant `ids[k]` driven by `humans[k]`, as the local
        engine does) and store their shards as they arrive; the per-participant summaries and the
        seconds spent storing."""
        db = Database(db_url)
        progress = Queue(actor_options={"num_cpus": 0}) if on_progress is not None else None
        protocols: dict[int, tuple[Protocol, ray.ObjectRef]] = {}
        done, store_s, summaries = 0, 0.0, []

        def drain() -> None:
            nonlocal done
            if progress is None:
                return
            n = progress.size()
            if n:
                progress.get_nowait_batch(n)
            for _ in range(n):
                done += 1
                on_progress(done, total)

        try:
            refs: dict[ray.ObjectRef, int] = {}
            with db.session() as s:
                for pid, human in zip(ids, humans, strict=True):
                    p = s.get(Participant, pid)
                    if p.study_id not in protocols:
                        proto = flow.protocol_of(p)
                        protocols[p.study_id] = (proto, ray.put(proto))
                    proto, proto_ref = protocols[p.study_id]
                    specs = flow.schedule(p)[p.current_trial_index:]
                    ref = _participant_task.remote(proto_ref, pid, p.public_id, specs, world, human, response, progress,
                                                 partners)
                    refs[ref] = p.study_id
            pending = list(refs)
            try:
                while pending:
                    ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.2)
                    drain()
                    for ref in ready:
                        shard: Shard = ray.get(ref)
                        proto, _ = protocols[refs[ref]]
                        start = time.perf_counter()
                        outcomes = store_shard(db, shard, proto, world)
                        store_s += time.perf_counter() - start
                        summaries.append({"participant_id": shard.participant_id, "public_id": shard.public_id,
                                          "outcomes": dict(outcomes), "cpu_s": shard.cpu_s})
            except RayError as exc:
                for ref in pending:
                    ray.cancel(ref, force=True)
                cause = getattr(exc, "cause", None)  # a task's own exception (RayTaskError)
                text = f"{type(cause).__name__}: {cause}" if cause is not None else str(exc).strip()
                first = text.splitlines()[0] if text else type(exc).__name__
                raise VirtualStudyError(f"a simulated participant failed on Ray: {first}") from None
            drain()  # every task put its messages before it returned
        finally:
            db.dispose()
            if progress is not None:
                progress.shutdown()
        return summaries, store_s
