"""One live server (a real worker) holding several open studies, each with its own participant link,
for browser tests that compare protocols without starting a server for each."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

from server.db import Database, queries
from study_protocol.schema import Protocol
from tests.integration.live_server import LiveServer


@contextmanager
def live_studies(tmp_path: Path, protocols: dict[str, Protocol], *, pool_size: int = 1, seed: int = 7,
                 timeout_s: float = 240.0):
    """Yields (server, links): links[name] is the participant link (a path) of the study of protocols[name]."""
    db_url = f"sqlite:///{tmp_path / 'study.sqlite'}"
    db = Database(db_url)
    db.upgrade()
    links: dict[str, str] = {}
    with db.session() as s:
        for name, protocol in protocols.items():
            study = queries.create_study(s, protocol, seed=seed, name=name, status="open")
            links[name] = f"/join/{study.study_link_token}"
    db.dispose()
    server = LiveServer(tmp_path, db_url, pool_size=pool_size).launch()
    try:
        yield server.wait_ready(timeout_s), links
    finally:
        server.stop()
