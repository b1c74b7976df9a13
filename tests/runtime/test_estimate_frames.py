"""The robot's estimate of the participant's selfishness goes to spectators only: the participant's
socket gets the frame without it (server/runtime/sessions.py, server/runtime/worker.py)."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from starlette.websockets import WebSocketState

from server.runtime.sessions import SessionManager
from server.runtime.worker import estimate_data


class _Socket:
    application_state = WebSocketState.CONNECTED
    client_state = WebSocketState.CONNECTED

    def __init__(self):
        self.sent: list[dict] = []

    async def send_json(self, msg: dict) -> None:
        self.sent.append(msg)


def test_the_estimate_reaches_spectators_and_never_the_participant(protocol):
    info = {"estimate_mean": 0.31, "estimate": [1 / 11] * 11, "robot_alpha": 0.69}
    estimate = estimate_data(protocol, info)
    assert estimate["grid"] == protocol.estimator.grid and estimate["mean"] == 0.31
    assert estimate["robot_alpha"] == 0.69 and len(estimate["posterior"]) == 11
    assert estimate_data(protocol, None) is None and estimate_data(protocol, {"value": 1.0}) is None

    participant, spectator = _Socket(), _Socket()
    lt = SimpleNamespace(ws=participant, send_lock=asyncio.Lock(), spectators={spectator}, remote_watchers={})
    frame = {"type": "frame", "tick": 7, "t": 1.4}
    asyncio.run(SessionManager._send(None, lt, frame, spectators_only={"estimate": estimate}))
    assert participant.sent == [frame]
    assert spectator.sent == [{**frame, "estimate": estimate}]
    assert "estimate" not in frame  # the participant's message is not changed on the way


def test_a_spectator_who_starts_watching_gets_the_last_frame_with_its_estimate(protocol):
    from server.runtime.sessions import LiveTrial
    from study_protocol.schedule import schedule_for

    spec = schedule_for(protocol, 3, "p")[1]
    lt = LiveTrial(participant_id=1, participant_public_id="p", trial_id=9, spec=spec, protocol=protocol, worker=None)
    assert [m["type"] for m in lt.spectator_catch_up()] == ["hello"]  # nothing driven yet
    estimate = estimate_data(protocol, {"estimate_mean": 0.4, "estimate": [1 / 11] * 11, "robot_alpha": 0.6})
    lt.last_frame, lt.last_estimate = {"tick": 12, "t": 2.4}, estimate
    lt.state = "paused"
    hello, frame, paused = lt.spectator_catch_up()
    assert hello == lt.hello(resumed=False)
    assert frame == {"type": "frame", "tick": 12, "t": 2.4, "estimate": estimate}
    assert paused["type"] == "paused" and paused["grace_s"] == protocol.trial.grace_period_s
    assert "estimate" not in lt.last_frame  # what a resuming participant is sent again stays without it
