"""Fault tests: a real server per backend (SQLite file, and PostgreSQL from MERGE_STUDY_TEST_PG_URL).

Set MERGE_STUDY_FAULT_FIGURES=PATH to have the figures of the run (faults injected, survived,
answers and ticks lost) written there as JSON (benchmarks/faults.py does).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Iterator

import psycopg
import pytest

from tests.db.conftest import _libpq, pg_admin_url  # noqa: F401  (a fixture, used by name)
from tests.faults import harness

BACKENDS = ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]


@pytest.fixture
def new_db(request, tmp_path) -> Iterator[Callable[[str], str]]:
    """new_db(backend) -> the URL of an empty database on that backend, dropped after the test."""
    made: list[str] = []

    def make(backend: str) -> str:
        if backend == "sqlite":
            return f"sqlite:///{tmp_path / f'study-{uuid.uuid4().hex[:6]}.sqlite'}"
        admin = request.getfixturevalue("pg_admin_url")
        name = f"ms_fault_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(**_libpq(admin), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        made.append(name)
        return admin.set(drivername="postgresql+psycopg", database=name).render_as_string(hide_password=False)

    yield make
    if made:
        admin = request.getfixturevalue("pg_admin_url")
        with psycopg.connect(**_libpq(admin), autocommit=True) as conn:
            for name in made:
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def pytest_sessionfinish(session, exitstatus):
    path = os.environ.get("MERGE_STUDY_FAULT_FIGURES")
    if path and harness.FIGURES:
        with open(path, "w") as f:
            json.dump(harness.FIGURES, f, indent=1)


@pytest.fixture(params=BACKENDS)
def db(request, new_db):
    """A migrated, empty study database on each backend."""
    from server.db import Database

    database = Database(new_db(request.param))
    database.upgrade()
    yield database
    database.dispose()
