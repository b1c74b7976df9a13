"""The session worker processes of a `merge-study serve` process, read from /proc (Linux).

Workers are forked by the server's fork server (multiprocessing's `forkserver`, the default start
method: server/runtime/pool.py), so they are the fork server's children, not the server's; with
`MERGE_STUDY_WORKER_START=spawn` they are the server's own children running `spawn_main`.
"""

from __future__ import annotations

from pathlib import Path


def child_pids(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:  # the process is gone
        return out
    for task in tasks:
        try:
            out.extend(int(c) for c in (task / "children").read_text().split())
        except OSError:
            continue
    return out


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return b""


def session_workers(server_pid: int) -> tuple[list[int], list[int]]:
    """(worker pids, fork server pids) of the server process `server_pid`; not the resource tracker."""
    workers: list[int] = []
    fork_servers: list[int] = []
    for pid in child_pids(server_pid):
        cmd = cmdline(pid)
        if b"spawn_main" in cmd:
            workers.append(pid)
        elif b"forkserver" in cmd:
            fork_servers.append(pid)
            workers.extend(child_pids(pid))
    return workers, fork_servers
