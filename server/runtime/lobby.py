"""The lobby (issue 29): participants who reached a human-partner trial wait here to be paired.

It lives in the server process of one node (SessionManager.lobby) and pairs within a study, first come
first paired: the next arrival of the same study is paired with the longest-waiting participant; the one
who waited drives the "human" car (their trial row holds the drive's ticks), the arrival the "robot" car.
While waiting, each page gets a `lobby` message every LOBBY_EVERY_S (how long it has waited, how many of its
study wait on this node, the timeout); a participant still alone after `[pairing] timeout_s` drives the
trial with the robot (the row's `partner` is "fallback").

Several nodes: pairs are formed on one node only, among the participants whose driving sockets are on
it; nodes do not pair across the database. The proxy sends a study's waiting participants to one node:
their sockets carry the study's pair route (`?pair=`, flow.pair_route), which nginx hashes instead of
the token (docs/deploy.md, "Human partners on several nodes").

This module keeps the waiting list and the figures the dashboard and ops show; SessionManager
(server/runtime/sessions.py) moves participants in and out of it, under its lock.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

LOBBY_EVERY_S = 1.0  # how often a waiting page is told how long it has waited
KEEP_WAITS = 10_000  # lobby waits kept for the figures (pairs and fallbacks)


class Lobby:
    """The waiting participants of this node (in arrival order, by participant id) and its figures."""

    def __init__(self) -> None:
        self.waiting: dict[int, Any] = {}  # participant id -> its LiveTrial in state "lobby" (arrival order)
        self.paired = 0  # pairs formed
        self.fallbacks = 0  # waits that ended at the timeout (driven with the robot)
        self.left = 0  # waits that ended with the page gone (the participant may come back)
        self.waits: deque[float] = deque(maxlen=KEEP_WAITS)  # [s] each participant's wait, paired or fallen back

    def add(self, lt) -> None:
        self.waiting[lt.participant_id] = lt

    def remove(self, participant_id: int) -> Any:
        return self.waiting.pop(participant_id, None)

    def partner_for(self, lt) -> Any:
        """The longest-waiting participant of `lt`'s study (not `lt` itself), or None."""
        for other in self.waiting.values():
            if other.participant_id != lt.participant_id and other.study_id == lt.study_id:
                return other
        return None

    def count(self, study_id: int) -> int:
        return sum(1 for lt in self.waiting.values() if lt.study_id == study_id)

    def status(self, lt, now: float | None = None) -> dict:
        """The `lobby` message of docs/protocol.md for waiting participant `lt`."""
        now = time.monotonic() if now is None else now
        return {"type": "lobby", "waiting_s": round(max(now - lt.lobby_since, 0.0), 1),
                "waiting": self.count(lt.study_id), "timeout_s": lt.protocol.pairing_settings.timeout_s}

    def summary(self) -> dict:
        """What the node's figures (ops, dashboard) show of the lobby."""
        import numpy as np

        out: dict = {"waiting": len(self.waiting), "paired": self.paired, "fallbacks": self.fallbacks,
                     "left": self.left}
        if self.waits:
            arr = np.fromiter(self.waits, dtype=float)
            out.update(wait_p50_s=float(np.percentile(arr, 50)), wait_p95_s=float(np.percentile(arr, 95)),
                       wait_max_s=float(arr.max()))
        return out
