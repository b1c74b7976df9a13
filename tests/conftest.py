"""Fixtures shared by every test folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.sim.model import TaskModel
from study_protocol import load_protocol

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"  # data, with their origin in tests/fixtures/README.md


def read_jsonl(name: str) -> list[dict]:
    path = FIXTURES / name
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="session")
def protocol():
    return load_protocol()


@pytest.fixture(scope="session")
def model(protocol):
    return TaskModel.from_protocol(protocol)


@pytest.fixture(scope="module")
def sumo(model, protocol):
    """A SUMO world for the tests of one module (libsumo holds one simulation per process: closed
    at the module's end, so the next module can start its own)."""
    from server.sim.sumo_world import SumoWorld

    world = SumoWorld(model, protocol)
    yield world
    world.close()
