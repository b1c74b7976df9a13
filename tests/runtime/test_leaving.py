"""A withdrawal (or deletion) in progress: between stopping the participant's drive and storing the
withdrawal no next drive begins for them. Without it, a page told that the stopped drive had ended opened
the next trial before the withdrawal's commit and drove it to the end (tests/cli/test_bot_cli.py, a busy
machine)."""

from __future__ import annotations

import asyncio

import pytest

from server.db import Database
from server.runtime import flow
from server.runtime.sessions import LEAVING, SessionManager


def test_no_drive_begins_while_the_participant_is_leaving_and_one_may_after(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'leaving.sqlite'}")
    db.upgrade()
    manager = SessionManager(db, pool=None, world="kinematic")

    async def scenario():
        async with manager.leaving(7):
            with pytest.raises(flow.FlowError) as refused:
                await manager.attach("no-such-token", 7, ws=None)
            assert refused.value.code == LEAVING and refused.value.status == 409
        # once the withdrawal is stored the guard is gone: the attach goes on to the database (and, for an
        # unknown token, is refused for that instead)
        with pytest.raises(flow.FlowError) as unknown:
            await manager.attach("no-such-token", 7, ws=None)
        assert unknown.value.code == "unknown_token"

    try:
        asyncio.run(scenario())
    finally:
        db.dispose()
