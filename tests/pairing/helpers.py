"""Protocols with human partners for the pairing tests (issue 29)."""

from __future__ import annotations

import asyncio
import json

import websockets

from server.bots.client import run_bots
from server.bots.virtual import HumanSpec
from study_protocol.schema import DEFAULT_CONSENT_NOTICE, Condition, Protocol
from tests.integration.live_server import quick_protocol

HUMAN = HumanSpec("collaborative", {"selfishness": 0.5})  # the simulated participant of the pairing tests


def with_partners(protocol: Protocol, partners=("robot", "human"), **pairing) -> Protocol:
    """`protocol` with the partner factor and [pairing], its consent text telling of human partners,
    validated as a loaded protocol is (model_copy would skip the checks)."""
    data = protocol.model_dump(mode="json")
    data["conditions"]["partners"] = list(partners)
    data["pairing"] = pairing
    texts = dict(data["text_content"])
    texts["consent"] = texts.get("consent", "") + "\n\n" + DEFAULT_CONSENT_NOTICE + "\n"
    data["text_content"] = texts
    return Protocol.model_validate(data)


def pair_protocol(*, timeout_s: float = 60.0, on_partner_lost: str = "robot", partner_grace_s: float = 2.0,
                  time_cap_s: float = 8.0, trials: int = 1, road_m: float = 100.0) -> Protocol:
    """Quick live drives: no practice, `trials` analysed trials, all with a human partner, `road_m` roads."""
    p = quick_protocol(countdown_s=1, grace_period_s=30.0, time_cap_s=time_cap_s, trials=trials, symmetric_start=True)
    p = p.model_copy(update={
        "conditions": p.conditions.model_copy(update={"road_lengths_m": [road_m], "alphas": [0.6]}),
        "schedule": p.schedule.model_copy(update={"practice_trials": 0, "assignment": "balanced",
                                                  "practice_condition": Condition(road_length_m=road_m, alpha=0.6)}),
    })
    return with_partners(p, partners=("human",), timeout_s=timeout_s, on_partner_lost=on_partner_lost,
                         partner_grace_s=partner_grace_s)


async def paired_with_a_bot(srv, token: str, seed: int, *, frames: int = 3):
    """A raw socket of participant `token` waits alone in the lobby; a session bot joins the study by its
    link and is paired with it. Returns (the open socket, the bot's task, the lobby's first message) once
    the socket has had `frames` frames past tick 0 of the pair's drive (its hello says the partner is a
    human)."""
    ws = await websockets.connect(f"{srv.ws_base}/ws/p/{token}")
    first = json.loads(await ws.recv())
    assert first["type"] == "lobby" and first["waiting"] == 1, first
    link = srv.study_link.rsplit("/", 1)[1]
    bot = asyncio.create_task(run_bots(srv.base, [HUMAN], study_link=link, seed=seed))
    seen = 0
    while seen < frames:
        msg = json.loads(await ws.recv())
        if msg["type"] == "hello":
            assert msg["partner"] == "human", msg
        seen += msg["type"] == "frame" and msg["tick"] > 0
    return ws, bot, first
