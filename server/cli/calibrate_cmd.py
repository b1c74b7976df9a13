"""`merge-study calibrate`: fit a population of simulated participants to target figures (the paper's
table, or a stored study's own trials) by simulation (server/bots/calibrate.py)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Annotated

import typer

import study_protocol
from server.cli import app
from server.cli.bot_cmd import _fail, _protocol

PAPER_TARGETS = Path(study_protocol.__file__).resolve().parent / "targets" / "paper.toml"


def _seeds(text: str, option: str) -> list[int]:
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise _fail(f"{option} {text!r}: a comma-separated list of whole numbers, e.g. 1,2") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise _fail(f"{option} {text!r}: give at least one seed, each once")
    return seeds


def _fit_job(args):
    from server.bots.fit import fit_participant

    protocol, pid, tracks, max_delay_s = args
    return fit_participant(protocol, tracks, participant=pid, max_delay_s=max_delay_s)


def _from_db(db: str | None, study_id: int, include_simulated: bool, proto_path: Path | None, out: Path | None,
             participants: int, held_seeds: list[int], world: str, jobs: int, max_delay_s: float) -> None:
    """Fit each stored participant to themself (server/bots/fit.py), and the population from those."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from server.bots.calibrate import Simulator, figure
    from server.bots.fit import population_from_fits, tracks_from_database
    from server.bots.population import parse_population
    from server.cli.db_cmd import _url
    from server.db import Database, queries
    from server.db.engine import sqlite_path
    from study_protocol.loader import protocol_from_json, protocol_hash

    url = _url(db)
    path = sqlite_path(url)
    if path is not None and not path.is_file():
        raise _fail(f"no database file at {path.resolve()}")
    database = Database(url, pool_size=1)
    try:
        with database.session() as s:
            study = queries.study_by_id(s, study_id)
            if study is None:
                raise _fail(f"no study with id {study_id} in the database")
            proto = _protocol(proto_path) if proto_path is not None else protocol_from_json(study.protocol_json)
    finally:
        database.dispose()
    tracks = tracks_from_database(url, study_id, include_simulated=include_simulated)
    if not tracks:
        raise _fail(f"study {study_id} has no finished drive of a participant to fit"
                    + ("" if include_simulated else " (its simulated participants count with --include-simulated)"))
    typer.echo(f"fitting {len(tracks)} participant(s) of study {study_id} by likelihood ...", err=True)
    work = [(proto, pid, t, max_delay_s) for pid, t in tracks.items()]
    if jobs > 1 and len(work) > 1:
        with ProcessPoolExecutor(min(jobs, len(work)), mp_context=mp.get_context("spawn")) as ex:
            objs = list(ex.map(_fit_job, work))
    else:
        objs = [_fit_job(w) for w in work]
    typer.echo(f"{'participant':<34} {'alpha_H':>7} {'range':>11} {'delay s':>7} {'noise':>6} {'matched':>7} "
               f"{'actions':>7}")
    for f in (fit.as_dict() for fit in objs):
        typer.echo(f"{f['participant']:<34} {f['selfishness']:>7.3f} {f['selfishness_low']:>5.2f}-"
                   f"{f['selfishness_high']:<5.2f} {f['delay_s']:>7.2f} {f['noise']:>6.3f} {f['matched']:>7.3f} "
                   f"{f['actions']:>7}")
    from server.sim.model import TaskModel

    data = population_from_fits(objs, name=f"fitted-study-{study_id}", dt=TaskModel.from_protocol(proto).dt,
                                max_delay_s=max_delay_s,
                                description=f"The collaborative driver model fitted by likelihood to each of the "
                                            f"{len(objs)} participants of study {study_id} (their alpha_H, delay and "
                                            f"noise), and distributed as their estimates are.")
    population = parse_population(data, "the fitted population")
    typer.echo(json.dumps({"population": data["model"][0]["params"]}))
    record = {"method": "likelihood per participant", "source": f"study {study_id}",
              "protocol_hash": protocol_hash(proto), "max_delay_s": max_delay_s,
              "participants": [f.as_dict() for f in objs]}
    if held_seeds:
        from server.bots.calibrate import rows_from_db

        own = rows_from_db(url, study_id, proto, include_simulated)
        with Simulator(proto, participants=participants, seeds=held_seeds, world=world, jobs=jobs) as sim:
            rows = sim.run(population)
        typer.echo("the fitted population's failure rates beside the study's own (%):")
        typer.echo(f"{'alpha':>6} {'study HV':>9} {'sim HV':>7} {'study AV':>9} {'sim AV':>7}")
        check_rows = []
        for alpha in sorted({r["alpha"] for r in own}):
            cells = [figure(src, m, alpha)[0] for m in ("human_failure", "robot_failure") for src in (own, rows)]
            check_rows.append({"alpha": alpha, "study_human_failure": cells[0], "simulated_human_failure": cells[1],
                               "study_robot_failure": cells[2], "simulated_robot_failure": cells[3]})
            typer.echo(f"{alpha:>6g} " + " ".join(f"{'-' if c is None else f'{100 * c:.1f}':>{w}}"
                                                   for c, w in zip(cells, (9, 7, 9, 7), strict=True)))
        record.update(check_seeds=held_seeds, check_participants=participants,
                      check=[{k: v for k, v in r.items() if v is not None} for r in check_rows])
    if out is not None:
        from server.bots.calibrate import population_toml

        out.write_text(population_toml(population, record), encoding="utf-8")
        typer.echo(json.dumps({"population": str(out)}))


@app.command()
def calibrate(
    population: Annotated[Path | None, typer.Option(
        help="template population file: what is not free stays as it is")] = None,
    free: Annotated[list[str] | None, typer.Option(
        help="a free parameter and its range, PATH=LOW:HIGH (repeatable), e.g. collaborative.delay_s.median=0.1:1 "
             "(a distribution's field), gap.noise=0:0.1 (a value), selfish.weight=0.1:5")] = None,
    targets: Annotated[Path | None, typer.Option(
        help="targets file (TOML; default: the paper's Table I, study_protocol/targets/paper.toml)")] = None,
    from_db: Annotated[str | None, typer.Option(
        "--from-db", help="instead of a template and targets: fit each participant of --study-id in this database "
                          "to themself (alpha_H, delay, noise by likelihood) and the population from those")] = None,
    study_id: Annotated[int | None, typer.Option(
        help="the study whose participants are fitted, in --from-db or else the configured database "
             "(MERGE_STUDY_DB_URL)")] = None,
    include_simulated: Annotated[bool, typer.Option(
        "--include-simulated", help="with --from-db: fit its simulated participants too")] = False,
    max_delay_s: Annotated[float, typer.Option(help="with --from-db: the longest reaction delay tried, in s")] = 1.2,
    protocol: Annotated[Path | None, typer.Option(
        help="protocol TOML file the simulated participants run (default: the paper's; with --from-db the study's)")
    ] = None,
    method: Annotated[str, typer.Option(help="cma (CMA-ES) or grid")] = "cma",
    budget: Annotated[int, typer.Option(min=2, help="cma: evaluations of candidate populations")] = 40,
    points: Annotated[int, typer.Option(min=2, help="grid: values per free parameter")] = 5,
    step: Annotated[float, typer.Option(
        help="cma: the first step, a share of each free range (0.3 explores; 0.05-0.1 refines a fitted start)")
    ] = 0.3,
    participants: Annotated[int, typer.Option(min=1, help="simulated participants per seed and candidate")] = 21,
    seeds: Annotated[str, typer.Option(help="study seeds the fit simulates (comma-separated)")] = "1,2",
    check_seeds: Annotated[str | None, typer.Option(
        help="seeds the fit does not use, on which the fitted population is checked (comma-separated)")] = None,
    world: Annotated[str, typer.Option(help="kinematic (fast, the default) or sumo")] = "kinematic",
    seed: Annotated[int, typer.Option(help="seeds the search (CMA-ES)")] = 0,
    jobs: Annotated[int | None, typer.Option(min=1, help="processes (default: the core count)")] = None,
    out: Annotated[Path | None, typer.Option(help="where to write the fitted population file (TOML)")] = None,
) -> None:
    """Fit a population of simulated participants. With --population and --free: search the free
    parameters so that the simulated participants' figures match the targets (sum of squared z-scores),
    print the fit beside the targets. With --from-db: fit each stored participant to themself and the
    population from those. Either writes the fitted population (with the record of its fit) to --out."""
    from server.bots.calibrate import (
        RATES,
        CalibrationError,
        check,
        load_targets,
        parse_free,
        population_toml,
    )
    from server.bots.calibrate import (
        calibrate as run_calibration,
    )
    from server.bots.population import PopulationError, load_population
    from study_protocol.loader import protocol_hash

    if world not in ("kinematic", "sumo"):
        raise _fail(f"--world {world!r}: expected kinematic or sumo")
    if include_simulated and from_db is None and study_id is None:
        raise _fail("--include-simulated is for --from-db / --study-id")
    held_seeds = _seeds(check_seeds, "--check-seeds") if check_seeds else []
    jobs = jobs or os.cpu_count() or 1
    if from_db is not None or study_id is not None:  # without --from-db: the configured database
        if study_id is None:
            raise _fail("--from-db needs --study-id: the study whose participants are fitted")
        if population is not None or free or targets is not None:
            raise _fail("--from-db fits the study's participants themselves: drop --population, --free, --targets")
        if not (math.isfinite(max_delay_s) and 0 <= max_delay_s <= 5):
            raise _fail("--max-delay-s must be between 0 and 5 s")
        _from_db(from_db, study_id, include_simulated, protocol, out, participants, held_seeds, world, jobs,
                 max_delay_s)
        return
    if population is None or not free:
        raise _fail("give a template (--population FILE) and at least one --free PATH=LOW:HIGH, or --from-db")
    if method not in ("cma", "grid"):
        raise _fail(f"--method {method!r}: expected cma or grid")
    fit_seeds = _seeds(seeds, "--seeds")
    if set(fit_seeds) & set(held_seeds):
        raise _fail("--check-seeds must be seeds the fit does not use")
    try:
        template = load_population(population)
        frees = [parse_free(f) for f in free]
    except (PopulationError, CalibrationError) as exc:
        raise _fail(str(exc)) from None
    target_file = targets or PAPER_TARGETS
    try:
        target_set = load_targets(target_file)
    except CalibrationError as exc:
        raise _fail(str(exc)) from None
    proto = _protocol(protocol)

    def progress(n, values, d):
        shown = ", ".join(f"{f.path}={v:.4g}" for f, v in zip(frees, values, strict=True))
        typer.echo(f"[{n}] distance {d:.3f}  {shown}", err=True)

    typer.echo(f"fitting {len(frees)} parameter(s) of {template.name} to {len(target_set.fitted)} target(s) of "
               f"{target_set.name} ({method}; {participants} participants x seeds {','.join(map(str, fit_seeds))}, "
               f"{world} world) ...", err=True)
    try:
        fit = run_calibration(proto, template, frees, target_set, participants=participants, seeds=fit_seeds,
                              world=world, method=method, budget=budget, points=points, seed=seed, step=step,
                              jobs=jobs, progress=progress)
    except CalibrationError as exc:
        raise _fail(str(exc)) from None
    if not math.isfinite(fit.distance):
        raise _fail("no candidate could be scored (every one was refused or had no trial to count)")
    held = None
    if held_seeds:
        typer.echo(f"checking the fitted population on seeds {','.join(map(str, held_seeds))} ...", err=True)
        held = check(proto, fit.population, target_set, participants=participants, seeds=held_seeds, world=world,
                     jobs=jobs)

    def pct(t, v):
        if v is None:
            return "-"
        return f"{100 * v:.1f}" if t.measure in RATES else f"{v:.2f}"

    width = max(len(t.key) for t in target_set.target)
    head = f"{'target':<{width}}  {'value':>6}  {'fitted':>6}" + (f"  {'check':>6}" if held else "") + "  used"
    typer.echo(f"distance {fit.start_distance:.3f} (template) -> {fit.distance:.3f} after {fit.evaluations} "
               f"evaluations" + (f"; on the check seeds {held[0]:.3f}" if held else ""))
    typer.echo("rates in % of trials, merge times in s")
    typer.echo(head)
    for t in target_set.target:
        line = f"{t.key:<{width}}  {pct(t, t.value):>6}  {pct(t, fit.figures.get(t.key)):>6}"
        if held:
            line += f"  {pct(t, held[1][t.key][0]):>6}"
        typer.echo(line + ("  fit" if t.fit else "  held out"))
    for path, value in fit.values.items():
        typer.echo(f"{path} = {value:.6g}")
    if out is not None:
        record = {
            "method": method, "budget": budget if method == "cma" else None,
            **({"step": step} if method == "cma" and step != 0.3 else {}),
            "points": points if method == "grid" else None,
            "search_seed": seed, "free": {f.path: [f.low, f.high] for f in frees}, "fitted": fit.values,
            "template": {"name": template.name, "file": str(population), "hash": template.hash},
            "targets": {"name": target_set.name, "source": target_set.source, "hash": target_set.hash,
                        **({"file": str(target_file)} if target_file else {})},
            "protocol_hash": protocol_hash(proto), "world": world, "participants": participants,
            "seeds": fit_seeds, "evaluations": fit.evaluations, "distance": fit.distance,
            "template_distance": fit.start_distance,
            "figures": {t.key: {"target": t.value, "fitted": fit.figures.get(t.key), "fit": t.fit,
                                **({"check": held[1][t.key][0]} if held else {})} for t in target_set.target},
            **({"check_seeds": held_seeds, "check_distance": held[0]} if held else {}),
        }
        record = {k: v for k, v in record.items() if v is not None}
        for fig in record["figures"].values():
            for k in [k for k, v in fig.items() if v is None]:
                del fig[k]
        out.write_text(population_toml(fit.population, record), encoding="utf-8")
        typer.echo(json.dumps({"population": str(out)}))
