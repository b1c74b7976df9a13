#!/usr/bin/env bash
# A throwaway PostgreSQL server for the storage tests, on loopback only. Idempotent.
#
#   eval "$(bash .ci/postgres.sh)"      # install if missing, init, start, create the test database;
#                                       # prints `export MERGE_STUDY_TEST_PG_URL=...`, and
#                                       # `export MERGE_STUDY_PG_STARTED=1` when it started the server
#                                       # (0: it was running already); all else -> stderr
#   bash .ci/postgres.sh stop           # stop it (the data folder is kept for the next start)
#   bash .ci/postgres.sh dir            # print the data folder it uses
#
# Settings (environment): MERGE_STUDY_PG_DIR (data folder, default .ci-data/postgres in this clone,
# gitignored), MERGE_STUDY_PG_PORT (first port tried, default 55432). As root the server runs as the
# `postgres` system user, which must reach the folder through every parent folder of the clone; where
# it cannot (a clone under /root, say) the folder is /tmp/merge-study-pg-<hash of the clone's path>
# instead, with a warning. The server's socket is in the data folder when its path is short enough
# (a Unix socket path has at most 107 bytes), else in /tmp. The tests create and drop their own
# databases next to merge_study_test, so the role is a superuser of this cluster alone.
set -euo pipefail

log() { echo "postgres.sh: $*" >&2; }

DBNAME=merge_study_test
PGUSER_NAME=postgres
PASSWORD=merge_study_test

find_bin() {
    local d
    for d in $(ls -d /usr/lib/postgresql/*/bin 2>/dev/null | sort -V -r); do
        if [ -x "$d/pg_ctl" ] && [ -x "$d/initdb" ]; then echo "$d"; return 0; fi
    done
    return 1
}

BIN="$(find_bin || true)"
if [ -z "$BIN" ]; then
    if [ "${1:-}" = stop ]; then exit 0; fi
    log "no PostgreSQL server binaries; installing Debian's postgresql"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq postgresql >&2
    BIN="$(find_bin)" || { log "postgresql installed but no pg_ctl found"; exit 1; }
fi

# As root, the server runs as the `postgres` system user (it refuses to run as root).
if [ "$(id -u)" = 0 ]; then
    if ! id postgres >/dev/null 2>&1; then
        useradd --system --home-dir /var/lib/postgresql --shell /bin/bash postgres
    fi
    as_pg() { runuser -u postgres -- "$@"; }
    OWNER=postgres
else
    as_pg() { "$@"; }
    OWNER="$(id -un)"
fi

ROOT="$(cd "$(dirname "$0")/.." && pwd -P)"
if [ -n "${MERGE_STUDY_PG_DIR:-}" ]; then
    PGDIR="$MERGE_STUDY_PG_DIR"
else
    PGDIR="$ROOT/.ci-data/postgres"
    if [ "$(id -u)" = 0 ] && id postgres >/dev/null 2>&1; then
        mkdir -p "$ROOT/.ci-data" && chmod 755 "$ROOT/.ci-data"
        if ! runuser -u postgres -- test -x "$ROOT/.ci-data"; then
            PGDIR="/tmp/merge-study-pg-$(printf %s "$ROOT" | sha256sum | cut -c1-12)"
            [ "${1:-}" = dir ] || log "warning: the postgres user cannot reach $ROOT/.ci-data (a parent folder is" \
                "closed to it); the test server's data folder is $PGDIR instead"
        fi
    fi
fi
if [ "${1:-}" = dir ]; then echo "$PGDIR"; exit 0; fi
PGDATA="$PGDIR/data"
PORT="${MERGE_STUDY_PG_PORT:-55432}"
SOCKDIR="$PGDIR"
if [ "${#PGDIR}" -gt 80 ]; then SOCKDIR=/tmp; fi  # $SOCKDIR/.s.PGSQL.PORT.lock within 107 bytes

running() { [ -f "$PGDATA/postmaster.pid" ] && as_pg "$BIN/pg_ctl" -D "$PGDATA" status >/dev/null 2>&1; }

if [ "${1:-}" = stop ]; then
    if running; then as_pg "$BIN/pg_ctl" -D "$PGDATA" -m fast -w stop >&2; fi
    exit 0
fi

if [ ! -f "$PGDATA/PG_VERSION" ]; then
    log "initialising a cluster in $PGDATA"
    mkdir -p "$PGDIR"
    rm -rf "$PGDATA"
    chown "$OWNER" "$PGDIR"
    chmod 700 "$PGDIR"
    pwfile="$PGDIR/pwfile"
    echo "$PASSWORD" >"$pwfile"
    chown "$OWNER" "$pwfile"
    as_pg "$BIN/initdb" -D "$PGDATA" -U "$PGUSER_NAME" --pwfile="$pwfile" \
        --auth-local=trust --auth-host=scram-sha-256 -E UTF8 --locale=C.UTF-8 >&2
    rm -f "$pwfile"
fi

port_free() {
    ! (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null
}

ready() { "$BIN/pg_isready" -h 127.0.0.1 -p "$1" -t 5 >/dev/null 2>&1; }

STARTED=0
if running && ready "$(sed -n 4p "$PGDATA/postmaster.pid")"; then
    PORT="$(sed -n 4p "$PGDATA/postmaster.pid")"
    SOCKDIR="$(sed -n 5p "$PGDATA/postmaster.pid")"
    log "already running on 127.0.0.1:$PORT"
else
    if [ -f "$PGDATA/postmaster.pid" ]; then
        # left by a server that was killed (its pid may even linger as a zombie): not serving, so stale
        log "removing the stale $PGDATA/postmaster.pid"
        rm -f "$PGDATA/postmaster.pid"
    fi
    while ! port_free "$PORT"; do PORT=$((PORT + 1)); done
    log "starting on 127.0.0.1:$PORT"
    as_pg "$BIN/pg_ctl" -D "$PGDATA" -l "$PGDIR/server.log" -w -t 60 \
        -o "-c listen_addresses=127.0.0.1 -p $PORT -k $SOCKDIR -c max_connections=200" start >&2 \
        || { log "start failed; the server log says:"; tail -n 20 "$PGDIR/server.log" >&2; exit 1; }
    STARTED=1
fi

psql_pg() { as_pg "$BIN/psql" -h "$SOCKDIR" -p "$PORT" -U "$PGUSER_NAME" -d postgres -v ON_ERROR_STOP=1 -qtA "$@"; }
if [ "$(psql_pg -c "SELECT 1 FROM pg_database WHERE datname = '$DBNAME'")" != 1 ]; then
    psql_pg -c "CREATE DATABASE $DBNAME" >&2
fi

echo "export MERGE_STUDY_TEST_PG_URL=postgresql+psycopg://$PGUSER_NAME:$PASSWORD@127.0.0.1:$PORT/$DBNAME"
echo "export MERGE_STUDY_PG_STARTED=$STARTED"
