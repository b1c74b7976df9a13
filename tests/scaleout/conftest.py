"""Scale-out tests: several nodes on one real PostgreSQL (fixtures of tests/db/conftest.py)."""

from __future__ import annotations

from tests.db.conftest import pg_admin_url, pg_url  # noqa: F401  (fixtures, used by name)
