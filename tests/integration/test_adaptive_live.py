"""An adaptive condition end to end in a live session: a session bot (a collaborative human of known
alpha_H, said on the study link) drives through a real `merge-study serve` (SUMO world); the robot
of the adaptive trial planned with its rule of the estimate at every tick, and the estimate and the
truth are stored."""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
from sqlalchemy import select

from server.bots.client import BotResult, run_bots
from server.bots.virtual import HumanSpec
from server.db import queries
from server.db.models import Participant
from study_protocol.schema import Adaptive, Condition
from tests.integration.live_server import live_server, quick_protocol

pytestmark = pytest.mark.integration


def adaptive_protocol():
    """Two quick 100 m trials, one with a fixed robot and one adaptive (complement), no practice."""
    p = quick_protocol(countdown_s=1, time_cap_s=8.0, trials=2)
    start = p.start.model_copy(update={"human_speed_mps": 25.0, "robot_speed_mean_mps": 25.0,
                                       "robot_speed_sd_mps": 1.0, "robot_speed_min_mps": 22.0})
    return p.model_copy(update={
        "start": start,
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [100.0], "alphas": [1.0],
                                                      "adaptive": [Adaptive(rule="complement")]}),
        "schedule": p.schedule.model_copy(update={"assignment": "balanced", "practice_trials": 0,
                                                  "practice_condition": Condition(road_length_m=100.0, alpha=1.0)}),
    })


def test_an_adaptive_robot_drives_a_live_session_with_a_bot(tmp_path):
    protocol = adaptive_protocol()
    with live_server(tmp_path, protocol=protocol) as srv:
        link = srv.study_link.rsplit("/", 1)[1]
        # a participant's own selfishness is taken from simulated participants only, and must be in [0, 1]
        for query in ("human_alpha=0.3", "simulated=1&human_alpha=1.5", "simulated=1&human_alpha=x"):
            r = httpx.get(f"{srv.base}/join/{link}?{query}", follow_redirects=False)
            assert r.status_code == 400 and "human_alpha" in r.text
        human = HumanSpec("collaborative", {"selfishness": 0.2})
        [result] = asyncio.run(run_bots(srv.base, [human], study_link=link, seed=3))
        assert isinstance(result, BotResult), result
        assert result.step == "debrief" and len(result.trials) == 2
        db = srv.db()
        with db.session() as s:
            [p] = s.scalars(select(Participant)).all()
            assert p.simulated and p.human_alpha == 0.2
            trials = queries.trials_of(s, p)
            assert sorted(str(t.adaptive_rule) for t in trials) == ["None", "complement"]
            for t in trials:
                ticks = [k for k in queries.ticks_of(s, t.id) if k.robot_alpha is not None]
                assert ticks and all(k.estimate is not None for k in ticks)
                for k in ticks:
                    post = json.loads(k.estimate)
                    assert len(post) == len(protocol.estimator.grid) and sum(post) == pytest.approx(1.0, abs=1e-6)
                if t.adaptive_rule == "complement":
                    assert t.alpha == pytest.approx(0.5)
                    assert [k.robot_alpha for k in ticks] == pytest.approx([1 - k.estimate_mean for k in ticks],
                                                                          abs=1e-6)
                    assert any(k.estimate_updated for k in ticks)
                else:
                    assert {k.robot_alpha for k in ticks} == {1.0}
        db.dispose()
