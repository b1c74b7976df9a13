"""`merge-study report`: the paper's results from a study's data (analysis/)."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated

import typer

from server.cli import app


def _parse_trial(text: str) -> tuple[str, int]:
    pid, sep, idx = text.rpartition(":")
    if not sep or not pid:
        raise typer.BadParameter(f"{text!r}: expected PARTICIPANT:TRIAL_INDEX, e.g. p01:3")
    try:
        return pid, int(idx)
    except ValueError:
        raise typer.BadParameter(f"{text!r}: the trial index {idx!r} is not an integer") from None


@app.command()
def report(
    out: Annotated[Path, typer.Option("--out", help="directory to write report.html, figures/, tables/, stats.json")],
    db: Annotated[str | None, typer.Option("--db", help="database URL to export and analyse")] = None,
    export_dir: Annotated[Path | None, typer.Option("--export", help="an export directory (the export format)")] = None,
    study_id: Annotated[int | None, typer.Option(help="analyse only this study of the data")] = None,
    protocol: Annotated[Path | None, typer.Option(
        help="protocol TOML file (default: the study's own, from the export; else the paper's)")] = None,
    include_simulated: Annotated[bool, typer.Option("--include-simulated",
                                                    help="analyse simulated participants too")] = False,
    trajectory: Annotated[list[str] | None, typer.Option(
        help="PARTICIPANT:TRIAL_INDEX of a trial to plot (repeatable; default: one per selfishness factor)")] = None,
    compare: Annotated[tuple[float, float], typer.Option(help="the two alphas of the t-test")] = (0.6, 1.0),
    level: Annotated[float, typer.Option(help="significance level of the sentences")] = 0.05,
) -> None:
    """Write the report of a study: figures, tables, statistics and a self-contained report.html."""
    # Submodules, not the package: an editable install made before analysis/__init__.py existed
    # maps `analysis` as a namespace package, whose __init__ is then never run.
    from analysis.exclusions import apply_exclusions
    from analysis.load import ExportError, export_protocol, load_export
    from analysis.report import simulated_only, write_report
    from study_protocol import ProtocolError, load_protocol

    if (db is None) == (export_dir is None):
        typer.echo("error: give exactly one of --db URL and --export DIR", err=True)
        raise typer.Exit(2)
    trajectories = None if not trajectory else [_parse_trial(t) for t in trajectory]
    try:
        with tempfile.TemporaryDirectory(prefix="merge-study-export-") as tmp:
            if db is not None:
                from sqlalchemy.exc import SQLAlchemyError

                from server.cli.db_cmd import _one_line, _shown, _url
                from server.db.engine import sqlite_path
                from server.db.export import ExportError as DbExportError
                from server.db.export import export

                url = _url(db)
                path = sqlite_path(url)
                if path is not None and not path.is_file():  # the export would create an empty one
                    raise ExportError(f"export from the database failed: no database file at {path.resolve()}")
                try:
                    export(url, Path(tmp), study_id=study_id)
                except DbExportError as exc:
                    raise ExportError(f"export from the database failed: {exc}") from None
                except (SQLAlchemyError, OSError) as exc:
                    raise ExportError(f"cannot read {_shown(url)}: {_one_line(exc)}") from None
                source, label = Path(tmp), f"database {db.rsplit('@', 1)[-1]}"
            else:
                source, label = export_dir, str(export_dir)
            if protocol is not None:
                proto, proto_source = load_protocol(protocol), str(protocol)
            elif (found := export_protocol(source, study_id)) is not None:
                proto, proto_source = found[0], f"the study's protocol ({found[1].name})"
            else:
                proto, proto_source = load_protocol(), "the paper's protocol (default)"
            data = load_export(source, study_id=None if study_id is None else str(study_id))
            data.source = label
            study = apply_exclusions(data, proto, include_simulated=include_simulated or None)
            paths = write_report(study, proto, out, compare=compare, trajectories=trajectories, level=level,
                                 protocol_source=proto_source)
    except (ProtocolError, ExportError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if n_sim := simulated_only(study):
        again = report_command(db=db, export_dir=export_dir, study_id=study_id, out=out, include_simulated=True)
        typer.echo(f"No trial analysed: all {n_sim} trials are simulated, which the protocol's exclusion rules "
                   f"leave out; to analyse them: {again}")
    typer.echo(f"{study.n_trials} trials of {study.n_participants} participants analysed; "
               f"report: {paths['report']}")


def report_command(*, db: str | None = None, export_dir: Path | None = None, study_id: int | None = None,
                   out: Path | str = "report", include_simulated: bool = False) -> str:
    """The `merge-study report` command line that reads this data (for hints)."""
    import shlex

    from server.db.engine import command_url

    words = ["merge-study", "report"]
    words += ["--db", command_url(db)] if db is not None else ["--export", str(export_dir)]
    if study_id is not None:
        words += ["--study-id", str(study_id)]
    if include_simulated:
        words.append("--include-simulated")
    words += ["--out", str(out)]
    return shlex.join(words)
