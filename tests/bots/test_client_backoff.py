"""The session bot's reconnect and retry delays are jittered like the page's (web/common/backoff.js):
bots that lost the same node come back spread over [d/2, 3d/2), not in lockstep."""

from __future__ import annotations

import random

from server.bots.client import RECONNECT_DELAYS_S, jitter


def test_jittered_delays_spread_around_the_nominal_back_off():
    random.seed(15)
    for nominal in RECONNECT_DELAYS_S:
        draws = [jitter(nominal) for _ in range(2000)]
        assert all(nominal / 2 <= d < nominal * 1.5 for d in draws)
        assert abs(sum(draws) / len(draws) - nominal) < 0.05 * nominal  # the same mean back-off
        # spread: a hundred bots' waits cover most of the range instead of all being `nominal`
        hundred = draws[:100]
        assert len(set(hundred)) == 100 and max(hundred) - min(hundred) > 0.8 * nominal
