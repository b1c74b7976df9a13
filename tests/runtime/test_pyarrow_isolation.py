"""libsumo bundles its own libarrow; pyarrow brings another. They must never share a process, so no
process that loads libsumo imports pyarrow (nor pandas, which imports pyarrow whenever it is installed).

Checked on the processes themselves: a session worker spawned as the pool spawns it and a virtual-study
worker are inspected while they run a SUMO trial (the shared objects mapped into them, from
/proc/PID/maps); a fresh interpreter does what `simulate` does after importing everything the
`merge-study` command, the server and the workers import. And the other way round: the export and the
report, which do import pyarrow, never load libsumo.
"""

from __future__ import annotations

import importlib.util
import json
import multiprocessing as mp
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from server.bots.virtual import HumanSpec, run_virtual_study
from server.db import Database
from server.db import queries as q
from server.runtime import messages as m
from server.runtime.pool import ZYGOTE
from server.runtime.worker import worker_main
from study_protocol.loader import protocol_json

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _package_dir(name: str) -> Path:
    spec = importlib.util.find_spec(name)  # finds the package without importing it
    assert spec is not None and spec.origin, f"{name} is not installed (the test extra installs it)"
    return Path(spec.origin).resolve().parent


PYARROW, PANDAS, LIBSUMO = _package_dir("pyarrow"), _package_dir("pandas"), _package_dir("libsumo")


def _mapped(pid: int) -> set[Path]:
    """The files mapped into a running process (its shared objects among them)."""
    paths = set()
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        parts = line.split(maxsplit=5)
        if len(parts) == 6 and parts[5].startswith("/"):
            paths.add(Path(parts[5]))
    return paths


def _under(paths: set[Path], package: Path) -> list[Path]:
    return sorted(p for p in paths if p.is_relative_to(package))


def _assert_libsumo_without_pyarrow(pid: int) -> None:
    mapped = _mapped(pid)
    assert any(p.name.startswith("_libsumo") for p in _under(mapped, LIBSUMO)), "libsumo is not loaded"
    assert _under(mapped, PYARROW) == [], f"pyarrow is loaded beside libsumo in process {pid}"
    assert _under(mapped, PANDAS) == [], f"pandas (which imports pyarrow) is loaded in process {pid}"


def _recv(conn, kind, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if conn.poll(max(deadline - time.monotonic(), 0)):
            msg = conn.recv()
            if isinstance(msg, m.Failed):
                pytest.fail(f"the worker failed: {msg.message}")
            if isinstance(msg, kind):
                return msg
    pytest.fail(f"no {kind.__name__} from the worker within {timeout} s")


def test_a_session_worker_runs_sumo_without_pyarrow(tmp_path, protocol):
    url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    db = Database(url)
    db.upgrade()
    with db.session() as s:
        study = q.create_study(s, protocol, seed=5)
        p = q.create_participant(s, study)
        spec = q.schedule_of(p)[0]
        trial_id = q.start_trial(s, p, spec, planner_mode=protocol.planner.mode, world="sumo").id
    db.dispose()
    ctx = mp.get_context("forkserver")  # as server/runtime/pool.py starts its workers: forked from a
    ctx.set_forkserver_preload([ZYGOTE])  # fork server that loaded their code (pyarrow must not be in it)
    parent, child = ctx.Pipe(duplex=True)
    process = ctx.Process(target=worker_main, args=(child, url), daemon=True, name="merge-study-worker")
    process.start()
    child.close()
    try:
        ready = _recv(parent, m.Ready)
        assert ready.pid == process.pid
        parent.send(m.RunTrial(trial_id, protocol_json(protocol), spec, protocol.planner.mode, "sumo"))
        _recv(parent, m.Frame)  # the first frame comes from the SUMO world: libsumo is loaded now
        _assert_libsumo_without_pyarrow(process.pid)
        fork_server = psutil.Process(process.pid).ppid()  # loaded libsumo once for all its workers
        assert fork_server != os.getpid()
        _assert_libsumo_without_pyarrow(fork_server)
        parent.send(m.Abort("test over"))
        assert _recv(parent, m.TrialEnded).outcome == "aborted"
        _assert_libsumo_without_pyarrow(process.pid)
        parent.send(m.Stop())
        process.join(30)
        assert process.exitcode == 0
    finally:
        if process.is_alive():
            process.kill()
            process.join(10)


def test_virtual_study_workers_run_sumo_without_pyarrow(tmp_path, protocol):
    short = protocol.model_copy(update={"schedule": protocol.schedule.model_copy(
        update={"trials": 2, "practice_trials": 0})})
    checked: list[int] = []

    def on_progress(done: int, total: int) -> None:  # in this process, while the pool's workers live
        for child in mp.active_children():
            _assert_libsumo_without_pyarrow(child.pid)
            checked.append(child.pid)

    result = run_virtual_study(f"sqlite:///{tmp_path / 'virtual.sqlite'}", short, participants=1,
                               human=HumanSpec("keep"), world="sumo", seed=3, jobs=1, on_progress=on_progress)
    assert result.trials == 2
    assert checked, "no virtual-study worker was inspected"


def _run(script: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True,
                          timeout=240, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


MODULES = """
    import json, sys
    import server.cli
    server.cli._register()  # every command module, as `merge-study` loads them
    import server.api.app, server.runtime.pool, server.runtime.worker, server.runtime.sessions
    import server.bots.virtual, server.bots.client, server.runtime.headless, server.db.export
"""


def test_everything_a_libsumo_process_imports_leaves_pyarrow_out():
    out = _run(MODULES + """
    from server.runtime.headless import simulate_one
    from study_protocol import load_protocol
    result = simulate_one(load_protocol(), world="sumo", road=100.0, alpha=0.6, seed=7, human="keep")
    print(json.dumps({"outcome": result["outcome"], "libsumo": "libsumo" in sys.modules,
                      "arrow": sorted(n for n in sys.modules if n.split(".")[0] in ("pyarrow", "pandas"))}))
    """)
    assert out["libsumo"] and out["outcome"] in ("completed", "collision", "timeout")
    assert out["arrow"] == []


def test_the_export_and_the_report_run_without_libsumo(tmp_path):
    out = _run(MODULES + f"""
    from analysis.exclusions import apply_exclusions
    from analysis.load import load_export
    from analysis.report import write_report
    from server.bots.virtual import HumanSpec, run_virtual_study
    from server.db.export import export
    from study_protocol import load_protocol
    url = "sqlite:///{tmp_path / 'k.sqlite'}"
    protocol = load_protocol()
    run_virtual_study(url, protocol, participants=1, human=HumanSpec("keep"), world="kinematic", seed=1, jobs=1)
    files = export(url, "{tmp_path / 'export'}")
    data = apply_exclusions(load_export("{tmp_path / 'export'}"), protocol, include_simulated=True)
    write_report(data, protocol, "{tmp_path / 'report'}")
    print(json.dumps({{"parquet": "ticks_parquet" in files, "pyarrow": "pyarrow" in sys.modules,
                      "libsumo": "libsumo" in sys.modules}}))
    """)
    assert out == {"parquet": True, "pyarrow": True, "libsumo": False}
