"""`merge-study replay` of a pair's drive (issue 29), on drives made through a real `merge-study serve`
(SUMO world, real uvicorn on loopback): the drive re-run from both participants' key streams through the
same key rule and dynamics is identical bit for bit; the second participant's row replays the drive it
points at; a tampered partner key is the difference, at its tick; a drive whose car the robot took over
replays with the planner from that tick; the FCD file holds both cars."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import httpx
import pytest
from sqlalchemy import select, update

from server.bots.client import BotResult, run_bots
from server.db.models import Tick, Trial
from server.runtime.replay import ReplayError, load_stored, replay, write_fcd
from server.sim.model import Action
from tests.integration.live_server import join_and_reach_trial, live_server
from tests.pairing.helpers import HUMAN, pair_protocol, paired_with_a_bot

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _host_and_guest(db) -> tuple[int, int | None]:
    with db.session() as s:
        trials = s.scalars(select(Trial)).all()
        [host] = [t.id for t in trials if t.drive_trial_id is None]
        guests = [t.id for t in trials if t.drive_trial_id is not None]
    return host, (guests[0] if guests else None)


def _tamper_tick(db, trial_id: int) -> tuple[int, str, str]:
    """A tick whose partner keys moved the "robot" car (an action other than stay, executed): its
    partner_keys set to '' (stay, always allowed), so its replayed robot action must differ there."""
    with db.session() as s:
        rows = s.execute(select(Tick.tick, Tick.partner_keys, Tick.robot_action).where(Tick.trial_id == trial_id)
                         .order_by(Tick.tick)).all()
    from server.runtime.replay import _from_keys

    for k, keys, action in rows[1:]:
        if keys and action is not None and _from_keys(keys) != Action.STAY and action != Action.STAY.label:
            with db.session() as s:
                s.execute(update(Tick).where(Tick.trial_id == trial_id, Tick.tick == k).values(partner_keys=""))
            return k, keys, action
    raise AssertionError(f"no tick of trial {trial_id} where the partner's keys moved the car: {rows[:20]}")


def test_a_pairs_drive_replays_identically_and_a_tampered_partner_key_is_found(tmp_path):
    with live_server(tmp_path, protocol=pair_protocol(timeout_s=60.0)) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        results = asyncio.run(run_bots(srv.base, [HUMAN, HUMAN], study_link=link, seed=5))
        assert all(isinstance(r, BotResult) and r.trials[0].partner == "human" for r in results), results
        db_url = srv.db_url
        db = srv.db()
        try:
            host, guest = _host_and_guest(db)
            stored = load_stored(db, host)
            assert stored.row["partner"] == "human" and all(r["partner_keys"] is not None for r in stored.ticks)
            report = replay(stored)
            assert report.identical, report.text()
            assert report.ticks_compared == len(stored.ticks) > 10
            assert "a pair's drive" in report.text() and "took" not in report.text()
            # the second participant's row: the drive it points at, said so
            second = replay(load_stored(db, guest))
            assert second.identical and second.trial_id == host and second.ticks_compared == report.ticks_compared
            assert f"trial {guest} is the second participant's row" in second.text()
            # the FCD file: one timestep per tick, both cars in it
            fcd = write_fcd(stored, tmp_path / "pair.fcd.xml")
            steps = ET.parse(fcd).getroot().findall("timestep")
            assert len(steps) == len(stored.ticks)
            assert {v.get("id") for v in steps[1].findall("vehicle")} == {"human", "robot"}
            # one partner key changed in the database: the difference, at that tick
            k, was, action = _tamper_tick(db, host)
            tampered = replay(load_stored(db, host))
            # the second's row without its drive (as a deletion of the first's data leaves it): refused, said why
            with db.session() as s:
                s.execute(update(Trial).where(Trial.id == guest).values(drive_trial_id=None))
            with pytest.raises(ReplayError, match=f"trial {guest} was driven with a human partner and its drive "
                                                  f"has no stored ticks"):
                load_stored(db, guest)
            with db.session() as s:
                s.execute(update(Trial).where(Trial.id == guest).values(drive_trial_id=host))
        finally:
            db.dispose()
        assert not tampered.identical and tampered.difference.tick == k, tampered.text()
        assert "robot_action" in {f for f, _, _ in tampered.difference.fields}, tampered.text()
        assert tampered.text().startswith(f"differs at tick {k}: ")
        # and the command says so, exit 1 (its guest row likewise: it replays the same drive)
        out = subprocess.run([sys.executable, "-m", "server", "replay", "--trial", str(guest), "--db", db_url],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
        assert out.returncode == 1, out.stdout + out.stderr
        assert out.stdout.startswith(f"differs at tick {k}: ") and "robot_action: stored" in out.stdout, out.stdout


def test_a_pairs_drive_whose_car_the_robot_took_over_replays_with_the_planner_from_that_tick(tmp_path):
    """The first participant (a raw socket, the "human" car) closes after a few frames and stays away; the
    robot planner drives their car from left_tick on: the replay plans it from there, bit for bit."""
    protocol = pair_protocol(timeout_s=60.0, on_partner_lost="robot", partner_grace_s=1.0)
    with live_server(tmp_path, protocol=protocol) as srv:
        client = httpx.Client()
        token = join_and_reach_trial(srv, client)

        async def scenario():
            ws, bot, _ = await paired_with_a_bot(srv, token, seed=8)
            await ws.close()  # and never comes back
            return await bot

        [r] = asyncio.run(scenario())
        assert isinstance(r, BotResult) and r.trials[0].partner_left == "robot", r
        db = srv.db()
        try:
            host, _ = _host_and_guest(db)
            stored = load_stored(db, host)
            left = stored.row["left_tick"]
            assert left is not None and stored.outcome in ("completed", "collision", "timeout")
            assert any(row["planner_value"] is not None for row in stored.ticks if row["tick"] >= left)
            report = replay(stored)
        finally:
            db.dispose()
    assert report.identical, report.text()
    assert report.ticks_compared == len(stored.ticks)
    assert f"the robot drove the 'human' car from tick {left}" in report.text()
