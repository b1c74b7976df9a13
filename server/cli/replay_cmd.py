"""`merge-study replay`: re-simulate a stored trial and check it bit for bit; its SUMO FCD file.

Every stored input of the trial is used and every stored output compared (server/runtime/replay.py,
`TRIAL_COLUMNS` and `TICK_COLUMNS`). On the trial's own world the comparison is exact; with
``--world`` naming the other world it is within ``CROSS_WORLD_TOLERANCE`` (1e-9, absolute), and the
first line says ``identical within 1e-09``.

Exit status: 0 when the replay is identical, 1 when it differs (the first difference is printed by
field: a tick's, or the trial's record), 2 for a request that cannot be served (one line ``error: ...``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from server.cli import app
from server.cli.db_cmd import DbOption, _fail, _one_line, existing_database


@app.command()
def replay(
    trial: Annotated[int, typer.Option("--trial", help="the trial's id (trials.csv: trial_id)")],
    db: DbOption = None,
    world: Annotated[str | None, typer.Option(
        help="sumo or kinematic (default: the world the trial ran in, compared bit for bit); the other world "
             "is compared within an absolute tolerance of 1e-9 per float (m, m/s, reward, value)")] = None,
    fcd: Annotated[Path | None, typer.Option(
        "--fcd", help="also write the stored trial as SUMO floating car data (plays in sumo-gui)")] = None,
) -> None:
    """Re-run a stored trial from its protocol, start draw, seeds and recorded keys; compare every
    stored output; print `identical` (`identical within 1e-09` on the other world) or the first
    difference by field and by how much."""
    from server.db.models import WORLDS
    from server.runtime.replay import ReplayError, load_stored, write_fcd
    from server.runtime.replay import replay as run_replay

    if world is not None and world not in WORLDS:
        raise _fail(f"--world must be one of {', '.join(WORLDS)}")
    with existing_database(db, "read", (ReplayError,)) as database:
        if not database.is_current():
            raise _fail(f"the database is at migration {database.current_revision() or '(none)'}, this code at "
                        f"{database.head_revision()}; run `merge-study migrate` first")
        stored = load_stored(database, trial)
    if fcd is not None:
        try:
            write_fcd(stored, fcd)
        except OSError as exc:
            raise _fail(f"cannot write {fcd}: {_one_line(exc)}") from None
    report = run_replay(stored, world)
    typer.echo(report.text())
    if fcd is not None:
        typer.echo(f"wrote {fcd} (SUMO floating car data, {len(stored.ticks)} timesteps)")
    if not report.identical:
        raise typer.Exit(1)
