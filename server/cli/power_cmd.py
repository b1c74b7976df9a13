"""`merge-study power`: the power of the report's tests at several sample sizes, by simulation
(analysis/power.py), from a pool of simulated participants run through the protocol (a virtual study)
or from a study already in a database (`--db URL --study-id ID`: e.g. a pilot's own participants)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from server.cli import app
from server.cli.bot_cmd import Engine, VirtualHumanOpt, _fail, _humans, _protocol


def _sizes(text: str) -> list[int]:
    try:
        sizes = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise _fail(f"--sizes {text!r}: a comma-separated list of whole numbers, e.g. 10,21,40") from None
    if not sizes or sizes[0] < 2:
        raise _fail(f"--sizes {text!r}: each size must be at least 2 participants")
    return sizes


@app.command()
def power(
    sizes: Annotated[str, typer.Option(help="sample sizes (participants), comma-separated")] = "10,21,40",
    replicates: Annotated[int, typer.Option(min=1, help="simulated studies per size")] = 200,
    pool: Annotated[int | None, typer.Option(
        min=2, help="simulated participants to draw the replicates from (default: twice the largest size)")] = None,
    population: Annotated[Path | None, typer.Option(
        help="population file: the pool's participants draw their driver models and parameters from it")] = None,
    human: VirtualHumanOpt = None,
    protocol: Annotated[Path | None, typer.Option(help="protocol TOML file (default: the paper's)")] = None,
    world: Annotated[str, typer.Option(help="the pool's world: kinematic (fast, the default) or sumo")] = "kinematic",
    seed: Annotated[int, typer.Option(help="seeds the pool and the replicates")] = 0,
    db: Annotated[str | None, typer.Option(
        help="instead of simulating a pool: the analysed participants of --study-id in this database")] = None,
    study_id: Annotated[int | None, typer.Option(help="with --db: the study whose participants are the pool")] = None,
    include_simulated: Annotated[bool, typer.Option(
        "--include-simulated", help="with --db: its simulated participants too (the protocol's exclusion rules "
                                    "leave them out by default, as in the report)")] = False,
    null: Annotated[bool, typer.Option("--null", help="no effect: shuffle each participant's alphas; the share of "
                                                      "p < level is the false-positive rate")] = False,
    level: Annotated[float, typer.Option(help="significance level")] = 0.05,
    jobs: Annotated[int | None, typer.Option(min=1, help="processes (default: the core count)")] = None,
    out: Annotated[Path | None, typer.Option(help="directory for power.json, power.csv and power.png")] = None,
    engine: Annotated[Engine, typer.Option(
        help="the pool's virtual study: local worker processes or ray (pip install -e .[ray]; docs/ray.md)")
    ] = Engine.local,
    address: Annotated[str | None, typer.Option(help="with --engine ray: the Ray cluster's address")] = None,
) -> None:
    """Simulate studies of each size and report, per test of the report (merge-time ANOVAs and t-tests,
    reward ANOVAs, mixed models, the answers' Kruskal-Wallis), the share with p < level and the
    smallest size reaching 80 % power. Prints a table; --out writes the figures and a plot."""
    import warnings

    from analysis.exclusions import apply_exclusions
    from analysis.load import load_export
    from analysis.power import power as run_power
    from analysis.power import write
    from server.db.export import export

    size_list = _sizes(sizes)
    if not 0.0 < level < 1.0:
        raise _fail("--level must be in (0, 1)")
    jobs = jobs or os.cpu_count() or 1
    if db is not None:
        if study_id is None:
            raise _fail("--db needs --study-id: the study whose participants are the pool")
        if population is not None or human is not None or protocol is not None or pool is not None:
            raise _fail("--db takes its pool and protocol from the study: drop --population, --human, --protocol, "
                        "--pool")
    elif study_id is not None or include_simulated:
        raise _fail("--study-id and --include-simulated are for --db")
    if population is not None and human is not None:
        raise _fail("give --population or --human, not both")
    if address is not None and engine != Engine.ray:
        raise _fail("--address is the address of a Ray cluster: it needs --engine ray")
    meta: dict = {"seed": seed, "world": world}
    with tempfile.TemporaryDirectory(prefix="merge-study-power-") as tmp:
        if db is None:
            from server.bots.population import PopulationError, load_population
            from server.bots.virtual import VirtualStudyError, run_virtual_study

            proto = _protocol(protocol)
            pop = None
            if population is not None:
                try:
                    pop = load_population(population)
                except PopulationError as exc:
                    raise _fail(str(exc)) from None
                meta["population"] = {"name": pop.name, "file": str(population), "hash": pop.hash}
            humans = None if pop is not None else _humans(human or "collaborative")
            if humans is not None:
                meta["human"] = ",".join(h.model for h in humans)
            n_pool = pool or 2 * max(size_list)
            url = f"sqlite:///{Path(tmp) / 'pool.sqlite'}"
            typer.echo(f"simulating a pool of {n_pool} participants ({world} world) ...", err=True)
            try:
                run = run_virtual_study(url, proto, participants=n_pool, human=humans, population=pop, world=world,
                                        seed=seed, jobs=jobs, engine=engine.value, address=address)
            except VirtualStudyError as exc:
                raise _fail(str(exc)) from None
            source_url, sid, include_sim = url, run.study_id, True
        else:
            from server.cli.db_cmd import _url

            source_url, sid, include_sim = _url(db), study_id, include_simulated
        from server.db.engine import sqlite_path

        path = sqlite_path(source_url)
        if path is not None and not path.is_file():
            raise _fail(f"no database file at {path.resolve()}")
        export(source_url, Path(tmp) / "export", study_id=sid)
        from analysis.load import export_protocol

        found = export_protocol(Path(tmp) / "export", sid)
        proto = found[0] if found is not None else _protocol(protocol)
        data = load_export(Path(tmp) / "export", study_id=str(sid))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            study = apply_exclusions(data, proto, include_simulated=True if include_sim else None)
    if study.n_participants < 2:
        raise _fail(f"the pool has {study.n_participants} analysed participant(s); at least 2 are needed")
    if max(size_list) > study.n_participants // 2:
        typer.echo(f"note: N = {max(size_list)} draws from a pool of {study.n_participants}: a replicate reuses many "
                   f"participants, and its power is optimistic; a pool of at least twice the size is better",
                   err=True)
    from study_protocol.loader import protocol_hash

    meta.update(protocol_hash=protocol_hash(proto), pool_source="virtual study" if db is None else f"study {sid}")
    typer.echo(f"{replicates} replicates at N = {', '.join(map(str, size_list))} from {study.n_participants} "
               f"participants ...", err=True)
    result = run_power(proto, study.trials, size_list, replicates=replicates, level=level, seed=seed, null=null,
                       jobs=jobs)
    width = max(len(k) for k in result.tests)
    typer.echo(f"share of p < {level:g} with no effect (--null)" if null else f"power (share of p < {level:g})")
    typer.echo(f"{'test':<{width}}  " + "  ".join(f"{'N=' + str(n):>18}" for n in size_list) + "  smallest N >= 80 %")
    for key, per in result.tests.items():
        cells = "  ".join(f"{per[n]['power']:>6.2f} [{per[n]['ci_low']:.2f}-{per[n]['ci_high']:.2f}]"
                          for n in size_list)
        smallest = result.smallest_n(key)
        typer.echo(f"{key:<{width}}  {cells}  {smallest if smallest is not None else 'none tried'}")
    typer.echo("Simulated humans, not people (unless their population was fitted to people); Q1/Q2 are the "
               "response model's answers.", err=True)
    if out is not None:
        files = write(result, out, meta)
        typer.echo(json.dumps({k: str(v) for k, v in files.items()}))
