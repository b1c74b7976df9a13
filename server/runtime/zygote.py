"""What the fork server loads once, before it forks session workers (server/runtime/pool.py).

The pool starts its workers with multiprocessing's `forkserver` method: one clean process (started
fresh, so it has none of the server's threads) imports this module, then forks a worker per request.
Every worker thus starts with the interpreter, numpy, libsumo, SQLAlchemy and the planner already
loaded, as pages shared copy-on-write with the fork server and its other children, instead of
importing them again: starting a worker costs a fork instead of a second of CPU, and each worker's
own memory (USS) is what it writes after the fork (its SUMO simulation, its trees), not the code.

Nothing here starts a simulation or opens a database connection: libsumo holds one simulation per
process, and a connection must not be shared across a fork. `gc.freeze()` moves every object loaded
here out of the garbage collector's sight, so a collection in a worker does not touch (and copy)
the shared pages that hold them.
"""

from __future__ import annotations

import gc
import os

# one BLAS/OpenMP thread per worker: the planner's numpy is element-wise, and many workers with a
# thread pool each would only oversubscribe the cores (and a thread pool does not survive a fork)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import sqlite3  # noqa: E402,F401

import numpy  # noqa: E402,F401
import numpy.ma  # noqa: E402,F401
import numpy.random  # noqa: E402,F401
import sqlalchemy.dialects.postgresql  # noqa: E402,F401
import sqlalchemy.dialects.sqlite  # noqa: E402,F401

import server.db  # noqa: E402,F401
import server.db.queries  # noqa: E402,F401
import server.planning  # noqa: E402,F401
import server.planning.exact  # noqa: E402,F401
import server.planning.paper  # noqa: E402,F401
import server.runtime.flow  # noqa: E402,F401
import server.runtime.worker  # noqa: E402,F401
import server.sim.sumo_world  # noqa: E402,F401  (imports libsumo; starts nothing)
import study_protocol.loader  # noqa: E402,F401

try:  # the PostgreSQL driver, when installed (it is a dependency; guarded so a broken wheel shows later)
    import psycopg  # noqa: E402,F401
except ImportError:  # pragma: no cover
    pass

gc.collect()
gc.freeze()
