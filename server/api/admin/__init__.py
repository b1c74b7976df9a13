"""The experimenter's side: pages under ``/admin``, JSON under ``/api/admin``, one spectator socket.

    admin.install(app, settings)   # in create_app: mounts every admin router
    admin.first_run_hint(db)       # in the lifespan: says how to create the first admin account

Every route needs a logged-in admin except the login page and ``POST /api/admin/login``
(`security.py`); docs/protocol.md, "Admin", lists them all.
"""

from __future__ import annotations

import sys

from fastapi import APIRouter, FastAPI

from server.api.admin import auth, dashboard, data, links, live, pages, planning, rights, studies, trials
from server.api.admin.context import AdminContext
from server.api.admin.limits import DbLoginLimiter
from server.db import Database, queries
from server.db.engine import command_url
from server.settings import Settings

PUBLIC_ROUTES = frozenset({("GET", "/admin/login"), ("POST", "/api/admin/login")})
FIRST_RUN_HINT = ("No admin account yet: create one with `merge-study admin create NAME --db {db}` "
                  "(then log in at /admin)")  # {db}: the server's database (command_url)

router = APIRouter()
for _module in (pages, auth, studies, links, dashboard, live, trials, data, rights, planning):
    if hasattr(_module, "public"):
        router.include_router(_module.public)
    router.include_router(_module.router)
router.include_router(live.socket_router)


def install(app: FastAPI, settings: Settings) -> None:
    if settings.db_url.startswith("postgresql"):  # nodes share the database: the login limit lives in it
        app.state.admin = AdminContext(settings, limiter=DbLoginLimiter(lambda: app.state.db))
    else:
        app.state.admin = AdminContext(settings)
    app.state.admin.jobs.nice = settings.jobs_nice
    app.include_router(router)


def first_run_hint(db: Database, out=None) -> bool:
    """Print how to create an admin when there is none (to stderr: stdout carries the study links)."""
    with db.session() as s:
        if queries.count_admins(s):
            return False
    print(FIRST_RUN_HINT.format(db=command_url(db.url)), file=out or sys.stderr, flush=True)
    return True
