"""The export: tidy tables of a study's data and a codebook. This is the contract the analysis reads.

    export(db_or_url, out_dir, *, study_id=None) -> dict[str, Path]

writes, into ``out_dir``:
- ``studies.csv``, ``participants.csv``, ``trials.csv``, ``responses.csv``, ``ticks.csv``,
  ``events.csv``, ``client.csv``: one row per study / participant / trial / answered trial / tick /
  event / trial measured by the participant's page; withdrawn and deleted participants are left out;
- ``flow.csv``: the participant flow, one row per study and stage (`FLOW_STAGES`: joined; data deleted
  by the participant's withdrawal or by an experimenter, withdrawn with the data kept, in the data; of
  those no consent answer, declined consent, screened out, not finished, completed) with its count,
  from what the database keeps of every participant, the withdrawn and deleted ones included;
- ``deletions.csv``: the deletions audit (when, kind, the experimenter's account name or
  "participant", the reason, trials deleted), never the participant's public id or token;
- ``keyevents.csv``: the raw input log, one row per arrow key pressed or released on the participant's
  page (or by the session bot) during a trial, with the page's timestamp, the server's tick and clock at
  its arrival and the event's time on the server's clock by the page's clock offset (client.csv's
  ``clock_offset_ms``, estimated from the drive's ping/pong at the smallest round trip:
  server/db/inputlog.py); client.csv also holds the page's frame intervals as a 1 ms histogram;
- ``ticks.parquet`` as well when pyarrow is installed (the same columns, typed);
- ``protocol_study<ID>.json``: each study's protocol, as stored (canonical JSON), byte for byte: no final
  newline, so ``sha256sum protocol_study<ID>.json`` prints the study's ``protocol_hash``;
- ``codebook.md``: every column of every table with its type, unit and meaning, and each study's
  questions with their option values and labels.

The returned dict maps "studies", "participants", "trials", "responses", "ticks", "events",
"client", "flow", "deletions", "keyevents", "codebook", "ticks_parquet" (if written) and "protocol_<ID>" to the files.

Format: UTF-8 CSV, comma-separated, one header row, ``\\n`` line ends. Booleans are ``True`` /
``False``; a missing value is an empty field; floats are written in full (shortest repr that reads
back to the same double); times are ISO 8601 in UTC with ``+00:00``. Rows are sorted by study,
participant (in the order they joined), trial index and tick. Every table is read in one snapshot of
the database, so the tables agree with each other even while a study is running. Participants'
access tokens are never exported.

The column lists (`TABLES`, with the tables' keys in `KEYS`: every table has a primary key,
events.csv its `event_id`) live in server/db/columns.py, the single source of the files written here,
the codebook and the study archive's machine-readable descriptions (server/db/codebook.py:
`codebook_markdown`; `table_schema`, `datapackage`: Frictionless; `psych_ds_description`: Psych-DS;
server/db/archive.py): a row with a column the codebook does not name cannot be written. This module
reads the database and writes the files; the names of both modules are importable from here too.
The archive renames the tables to Psych-DS data file names (`psych_ds_file_name`:
``study-<ID>_description-<name>_data.csv``); analysis/load.py reads both.
"""

from __future__ import annotations

import contextlib
import csv
import os
from collections.abc import Iterable, Iterator
from datetime import datetime
from pathlib import Path

from sqlalchemy import Connection, Engine, func, select
from sqlalchemy.orm import aliased

from server.db.codebook import (  # noqa: F401  (the export's descriptions, importable from here as before)
    PSYCH_DS_VERSION,
    codebook_markdown,
    datapackage,
    psych_ds_description,
    psych_ds_file_name,
    table_schema,
    variables_measured,
)
from server.db.columns import CRITICALITY, FLOW_STAGES, KEYS, TABLES, Col, Keys  # noqa: F401  (the one source)
from server.db.database import Database
from server.db.engine import command_url
from server.db.models import (
    ClientMeasurement,
    Deletion,
    Event,
    KeyEvent,
    Participant,
    Response,
    Study,
    Tick,
    Trial,
)
from server.db.queries import ANSWER_COLUMNS, questions
from study_protocol.loader import protocol_from_json
from study_protocol.schema import Protocol


class ExportError(ValueError):
    """The export cannot be made (no such study, a database not migrated, ...)."""


# --- formatting --------------------------------------------------------------------------------
def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "True" if value else "False"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, datetime):
        return value.isoformat()
    return str(value)


class _CsvTable:
    def __init__(self, path: Path, cols: tuple[Col, ...]):
        self.path, self.cols = path, cols
        self.names = [c.name for c in cols]
        self._names_set = set(self.names)
        self._file = open(path, "w", encoding="utf-8", newline="")
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._csv.writerow(self.names)
        self.rows = 0

    def write(self, row: dict) -> None:
        if row.keys() != self._names_set:
            extra, missing = set(row) - self._names_set, self._names_set - set(row)
            raise ExportError(f"{self.path.name}: row columns differ from the codebook "
                              f"(undocumented: {sorted(extra)}, missing: {sorted(missing)})")
        self._csv.writerow([_cell(row[n]) for n in self.names])
        self.rows += 1

    def close(self) -> None:
        self._file.close()


class _ParquetTable:
    """ticks.parquet, written in row groups as the rows stream by (pyarrow only)."""

    BATCH = 50_000

    def __init__(self, path: Path, cols: tuple[Col, ...]):
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._pa = pa
        types = {"integer": pa.int64(), "float": pa.float64(), "boolean": pa.bool_(), "string": pa.string(),
                 "datetime": pa.timestamp("us", tz="UTC")}
        self.schema = pa.schema([(c.name, types[c.kind]) for c in cols])
        self.path = path
        self._writer = pq.ParquetWriter(path, self.schema)
        self._batch: list[dict] = []

    def write(self, row: dict) -> None:
        self._batch.append(row)
        if len(self._batch) >= self.BATCH:
            self._flush()

    def _flush(self) -> None:
        if self._batch:
            self._writer.write_table(self._pa.Table.from_pylist(self._batch, schema=self.schema))
            self._batch = []

    def close(self) -> None:
        self._flush()
        self._writer.close()


def _have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


# --- reading -----------------------------------------------------------------------------------
@contextlib.contextmanager
def _snapshot(engine: Engine) -> Iterator[Connection]:
    """One connection that sees one state of the database for the whole export."""
    if engine.dialect.name == "postgresql":
        with engine.connect().execution_options(isolation_level="REPEATABLE READ") as conn:
            with conn.begin():
                conn.exec_driver_sql("SET TRANSACTION READ ONLY")
                yield conn
        return
    with engine.connect() as conn:
        # pysqlite opens transactions only for writes; an explicit BEGIN makes the reads one
        # snapshot (WAL: writers go on meanwhile)
        conn.exec_driver_sql("BEGIN")
        try:
            yield conn
        finally:
            conn.rollback()


class _Columns:
    """Attribute access to a row by column name (a Row's own ``index`` and ``count`` shadow columns)."""

    __slots__ = ("_m",)

    def __init__(self, mapping):
        self._m = mapping

    def __getattr__(self, name: str):
        return self._m[name]


def _mappings(result) -> Iterator[_Columns]:
    for m in result.mappings():
        yield _Columns(m)


def _labels(protocol: Protocol) -> dict[str, dict[int, str]]:
    return {col: {o.value: o.label for o in q.options} for col, q in questions(protocol).items()}


def _answers(labels: dict[str, dict[int, str]], q1: int | None, q2: int | None) -> dict:
    out: dict = {}
    for col, value in zip(ANSWER_COLUMNS, (q1, q2), strict=True):
        out[col] = None if value is None else labels[col].get(value, f"<unknown option {value}>")
        out[f"{col}_value"] = value
    return out


def _studies(conn: Connection, study_id: int | None) -> list:
    q = select(Study.id, Study.name, Study.status, Study.seed, Study.protocol_hash, Study.protocol_json,
               Study.created_at, Study.software_version, Study.software_commit).order_by(Study.id)
    if study_id is not None:
        q = q.where(Study.id == study_id)
    return list(conn.execute(q))


def _participant_rows(conn: Connection, where) -> Iterable[dict]:
    ended = (select(Trial.participant_id.label("pid"), func.count(Trial.outcome).label("n"))
             .where(Trial.practice.is_(False)).group_by(Trial.participant_id).subquery())
    answered = (select(Trial.participant_id.label("pid"), func.count(Response.id).label("n"))
                .join(Response, Response.trial_id == Trial.id).group_by(Trial.participant_id).subquery())
    P = Participant
    q = (select(P, ended.c.n.label("ended"), answered.c.n.label("answered"))
         .outerjoin(ended, ended.c.pid == P.id).outerjoin(answered, answered.c.pid == P.id)
         .where(where).order_by(P.study_id, P.id))
    for r in _mappings(conn.execute(q)):
        yield {
            "participant_id": r.public_id, "study_id": r.study_id, "label": r.label, "external_id": r.external_id,
            "simulated": r.simulated, "pilot": r.pilot, "human_alpha": r.human_alpha,
            "human_params": r.human_params, "gender": r.gender, "age": r.age,
            "driving_licence": r.driving_licence,
            "consent_at": r.consent_at, "step": r.step, "current_trial_index": r.current_trial_index,
            "completed": r.completed_at is not None or r.step == "done", "completed_at": r.completed_at,
            "completion_code": r.completion_code, "created_at": r.created_at, "last_seen_at": r.last_seen_at,
            "trials_ended": r.ended or 0, "responses": r.answered or 0, "view": r.view, "language": r.language,
            "partner": r.partner,
        }


def _drive_id(r) -> int | None:
    """A pair's drive's id: the trial holding its ticks (the first participant's row: its own id; the second's
    row points there by drive_trial_id); None for a trial without a human partner."""
    if r.partner != "human":
        return None
    return r.drive_trial_id if r.drive_trial_id is not None else r.id


def _trial_rows(conn: Connection, where, labels: dict[int, dict]) -> Iterable[dict]:
    n_ticks = select(Tick.trial_id.label("tid"), func.count().label("n")).group_by(Tick.trial_id).subquery()
    T, P, R, C = Trial, Participant, Response, ClientMeasurement
    # the partner of a pair's drive, by public id, only when their data are exported too (never the internal id)
    PP = aliased(Participant)
    q = (select(T, P.study_id, P.public_id, P.simulated, R.q1, R.q2, R.response_time_s, n_ticks.c.n.label("n_ticks"),
                C.fps_median.label("client_fps"), C.blur_s.label("client_blur"), C.hidden_s.label("client_hidden"),
                PP.public_id.label("partner_public_id"))
         .join(P, P.id == T.participant_id).outerjoin(R, R.trial_id == T.id)
         .outerjoin(PP, (PP.id == T.partner_participant_id) & PP.withdrawn_at.is_(None)
                    & PP.data_deleted_at.is_(None))
         .outerjoin(n_ticks, n_ticks.c.tid == T.id).outerjoin(C, C.trial_id == T.id)
         .where(where).order_by(P.study_id, P.id, T.index))
    for r in _mappings(conn.execute(q)):
        yield {
            "trial_id": r.id, "study_id": r.study_id, "participant_id": r.public_id, "trial_index": r.index,
            "practice": r.practice, "simulated": r.simulated, "road_length_m": r.road_length_m, "alpha": r.alpha,
            "adaptive_rule": r.adaptive_rule, "seed": r.seed, "robot_colour": r.robot_colour,
            "human_start_lane": r.human_lane, "robot_start_lane": r.robot_lane,
            "human_goal_lane": r.robot_lane, "robot_goal_lane": r.human_lane,
            "human_start_speed_mps": r.human_speed_mps, "robot_start_speed_mps": r.robot_speed_mps,
            "planner_mode": r.planner_mode, "safety": r.safety, "world": r.world, "node_id": r.node_id, "view": r.view,
            "input_device": r.input_device, "input_mapping": r.input_mapping,
            "partner": r.partner or "robot", "partner_public_id": r.partner_public_id,
            "drive_trial_id": _drive_id(r), "partner_left_tick": r.partner_left_tick, "left_tick": r.left_tick,
            "lobby_wait_s": r.lobby_wait_s,
            "tiebreak_seed": r.tiebreak_seed, "planner_budget_s": r.planner_budget_s, "outcome": r.outcome,
            "collision": r.collision, "collision_cause": r.collision_cause,
            "human_success": r.human_success, "robot_success": r.robot_success,
            "human_merge_time_s": r.human_merge_time_s, "robot_merge_time_s": r.robot_merge_time_s,
            "human_reward": r.human_reward, "robot_reward": r.robot_reward, "duration_s": r.duration_s,
            **{c.name: getattr(r, c.name) for c in CRITICALITY},
            "n_ticks": r.n_ticks or 0, "started_at": r.started_at, "ended_at": r.ended_at,
            **_answers(labels[r.study_id], r.q1, r.q2), "response_time_s": r.response_time_s,
            "client_fps_median": r.client_fps,
            "client_lost_focus_s": None if r.client_blur is None else max(r.client_blur, r.client_hidden),
        }


def _client_rows(conn: Connection, where) -> Iterable[dict]:
    C, T, P = ClientMeasurement, Trial, Participant
    q = (select(C, T.index, P.public_id).join(T, T.id == C.trial_id).join(P, P.id == T.participant_id)
         .where(where).order_by(P.study_id, P.id, T.index))
    for r in _mappings(conn.execute(q)):
        yield {"participant_id": r.public_id, "trial_index": r.index,
               **{c.name: getattr(r, c.name) for c in TABLES["client"] if c.name not in ("participant_id",
                                                                                      "trial_index")}}


def _key_event_rows(conn: Connection, where) -> Iterable[dict]:
    K, T, P, C = KeyEvent, Trial, Participant, ClientMeasurement
    q = (select(K, T.index, P.public_id, P.simulated, C.clock_offset_ms.label("offset"))
         .join(T, T.id == K.trial_id).join(P, P.id == T.participant_id).outerjoin(C, C.trial_id == K.trial_id)
         .where(where).order_by(P.study_id, P.id, T.index, K.seq))
    for r in _mappings(conn.execution_options(yield_per=5000).execute(q)):
        yield {"participant_id": r.public_id, "trial_id": r.trial_id, "trial_index": r.index, "event": r.seq,
               "simulated": r.simulated, "key": r.key, "action": "down" if r.down else "up",
               "client_t_ms": r.client_t_ms, "time_origin_ms": r.time_origin_ms,
               "server_t_s": None if r.offset is None else (r.time_origin_ms + r.client_t_ms + r.offset) / 1000.0,
               "received_at_s": r.received_at_s, "server_tick": r.server_tick, "tick_sent_at_s": r.tick_sent_at_s,
               "drive_state": r.drive_state}


def _response_rows(conn: Connection, where, labels: dict[int, dict]) -> Iterable[dict]:
    T, P, R = Trial, Participant, Response
    q = (select(R, T.index, T.practice, P.study_id, P.public_id, P.simulated)
         .join(T, T.id == R.trial_id).join(P, P.id == T.participant_id)
         .where(where).order_by(P.study_id, P.id, T.index))
    for r in _mappings(conn.execute(q)):
        yield {
            "study_id": r.study_id, "participant_id": r.public_id, "trial_id": r.trial_id, "trial_index": r.index,
            "practice": r.practice, "simulated": r.simulated, **_answers(labels[r.study_id], r.q1, r.q2),
            "response_time_s": r.response_time_s, "answered_at": r.created_at,
        }


def _tick_rows(conn: Connection, where) -> Iterable[dict]:
    K, T, P = Tick, Trial, Participant
    q = (select(K, T.index, P.public_id).join(T, T.id == K.trial_id).join(P, P.id == T.participant_id)
         .where(where).order_by(P.study_id, P.id, T.index, K.tick))
    for r in _mappings(conn.execution_options(yield_per=5000).execute(q)):
        yield {
            "participant_id": r.public_id, "trial_id": r.trial_id, "trial_index": r.index, "tick": r.tick,
            "t_s": r.t, "human_y_m": r.human_y, "human_x_m": r.human_x, "human_v_mps": r.human_v,
            "human_lane": r.human_lane, "robot_y_m": r.robot_y, "robot_x_m": r.robot_x, "robot_v_mps": r.robot_v,
            "robot_lane": r.robot_lane, "human_action": r.human_action, "robot_action": r.robot_action,
            "keys": r.keys, "partner_keys": r.partner_keys, "human_reward": r.human_reward,
            "robot_reward": r.robot_reward,
            "collision": r.collision, "world_collision": r.world_collision, "planner_value": r.planner_value,
            "planner_elapsed_ms": r.planner_elapsed_ms, "planner_exact": r.planner_exact,
            "planner_nodes": r.planner_nodes, "safety_override": r.safety_override,
            "safety_rejected": r.safety_rejected, "safety_response": r.safety_response,
            "planner_replayable": r.planner_replayable,
            "planner_tiebreak_state": r.tiebreak_state,
            "estimate_mean": r.estimate_mean, "estimate": r.estimate,
            "estimate_updated": r.estimate_updated, "estimator_ms": r.estimator_ms, "robot_alpha": r.robot_alpha,
        }


def _event_rows(conn: Connection, where) -> Iterable[dict]:
    E, T, P = Event, Trial, Participant
    q = (select(E.id, E.kind, E.detail, E.at, T.index, P.study_id, P.public_id)
         .join(P, P.id == E.participant_id).outerjoin(T, T.id == E.trial_id)
         .where(where).order_by(P.study_id, P.id, E.at, E.id))
    for r in _mappings(conn.execute(q)):
        yield {"event_id": r.id, "study_id": r.study_id, "participant_id": r.public_id, "trial_index": r.index,
               "kind": r.kind,
               "detail": r.detail, "at": r.at}


def flow_stage(step: str, withdrawn: bool, deleted: bool, completed: bool) -> str:
    """The leaf stage of FLOW_STAGES a participant is at (their step, whether they withdrew, whether their
    data were deleted, whether they completed: participants.csv's `completed`)."""
    if deleted:
        return "data_deleted_by_experimenter" if step == "removed" else "data_deleted_by_participant"
    if withdrawn:
        return "withdrawn_data_kept"
    if completed:
        return "completed"
    return {"consent": "no_consent_answer", "declined": "declined_consent",
            "screened_out": "screened_out"}.get(step, "not_finished")


def _flow_rows(conn: Connection, ids: list[int]) -> Iterable[dict]:
    P = Participant
    counts = {(sid, st): [0, 0, 0] for sid in ids for st, _, _ in FLOW_STAGES}
    parents = {st: up for st, up, _ in FLOW_STAGES}
    q = select(P.study_id, P.step, P.withdrawn_at, P.data_deleted_at, P.completed_at, P.simulated, P.pilot) \
        .where(P.study_id.in_(ids))
    for sid, step, withdrawn_at, deleted_at, completed_at, simulated, pilot in conn.execute(q):
        stage = flow_stage(step, withdrawn_at is not None, deleted_at is not None,
                           completed_at is not None or step == "done")
        while stage:  # the leaf and every stage it is a part of
            c = counts[(sid, stage)]
            c[0] += 1
            c[1] += bool(simulated)
            c[2] += bool(pilot)
            stage = parents[stage]
    for sid in ids:
        for st, up, text in FLOW_STAGES:
            n, sim, pilot = counts[(sid, st)]
            yield {"study_id": sid, "stage": st, "part_of": up or None, "participants": n, "simulated": sim,
                   "pilot": pilot, "description": text}


def _deletion_rows(conn: Connection, ids: list[int]) -> Iterable[dict]:
    D = Deletion  # never its participant_public_id
    q = select(D.id, D.study_id, D.at, D.kind, D.actor, D.reason, D.trials_deleted) \
        .where(D.study_id.in_(ids)).order_by(D.study_id, D.id)
    for r in _mappings(conn.execute(q)):
        yield {"deletion_id": r.id, "study_id": r.study_id, "at": r.at, "kind": r.kind, "actor": r.actor,
               "reason": r.reason, "trials_deleted": r.trials_deleted}

# --- the export --------------------------------------------------------------------------------
def export(db: str | Database, out_dir: str | Path, *, study_id: int | None = None) -> dict[str, Path]:
    """Write the export of every study (or of ``study_id``) into ``out_dir``; see the module docstring."""
    own = not isinstance(db, Database)
    database = Database(db) if own else db
    try:
        return _export(database, Path(out_dir), study_id)
    finally:
        if own:
            database.dispose()


def _export(db: Database, out: Path, study_id: int | None) -> dict[str, Path]:
    current, head = db.current_revision(), db.head_revision()
    if current != head:
        raise ExportError(f"the database is at migration {current or '(none)'}, this code at {head}; "
                          f"run `merge-study migrate --db {command_url(db.url)}` first")
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    parts: list[tuple[Path, Path]] = []

    def part(name: str) -> Path:
        final = out / name
        tmp = out / f".{name}.part"
        parts.append((tmp, final))
        return tmp

    with _snapshot(db.engine) as conn:
        studies = _studies(conn, study_id)
        if study_id is not None and not studies:
            raise ExportError(f"no study with id {study_id}")
        ids = [s.id for s in studies]
        protocols = {s.id: protocol_from_json(s.protocol_json) for s in studies}
        labels = {sid: _labels(p) for sid, p in protocols.items()}
        # withdrawn participants (data flagged) and deleted ones (a tombstone is left) are never exported
        where = Participant.study_id.in_(ids) & Participant.withdrawn_at.is_(None) & \
            Participant.data_deleted_at.is_(None)
        counts = dict(conn.execute(select(Participant.study_id, func.count()).where(where)
                                   .group_by(Participant.study_id)).all())
        try:
            tables: dict[str, list] = {
                "studies": [{"study_id": s.id, "name": s.name, "status": s.status, "seed": s.seed,
                             "protocol_hash": s.protocol_hash, "created_at": s.created_at,
                             "participants": counts.get(s.id, 0), "software_version": s.software_version,
                             "software_commit": s.software_commit} for s in studies],
                "participants": _participant_rows(conn, where),
                "trials": _trial_rows(conn, where, labels),
                "responses": _response_rows(conn, where, labels),
                "ticks": _tick_rows(conn, where),
                "events": _event_rows(conn, where),
                "client": _client_rows(conn, where),
                "keyevents": _key_event_rows(conn, where),
                "flow": _flow_rows(conn, ids),
                "deletions": _deletion_rows(conn, ids),
            }
            for table, rows in tables.items():
                csv_table = _CsvTable(part(f"{table}.csv"), TABLES[table])
                parquet = (_ParquetTable(part("ticks.parquet"), TABLES[table])
                           if table == "ticks" and _have_pyarrow() else None)
                try:
                    for row in rows:
                        csv_table.write(row)
                        if parquet is not None:
                            parquet.write(row)
                finally:
                    csv_table.close()
                    if parquet is not None:
                        parquet.close()
                written[table] = out / f"{table}.csv"
                if parquet is not None:
                    written["ticks_parquet"] = out / "ticks.parquet"
            for s in studies:
                name = f"protocol_study{s.id}.json"
                # byte for byte the stored (hashed) text, no final newline: `sha256sum` prints protocol_hash
                part(name).write_bytes(s.protocol_json.encode("utf-8"))
                written[f"protocol_{s.id}"] = out / name
            files = sorted(p.name for p in written.values()) + ["codebook.md"]
            part("codebook.md").write_text(
                codebook_markdown([(s.id, s.name, s.protocol_hash, protocols[s.id]) for s in studies], files,
                                  created_by={s.id: (s.software_version, s.software_commit) for s in studies}),
                encoding="utf-8")
            written["codebook"] = out / "codebook.md"
        except BaseException:
            for tmp, _ in parts:
                tmp.unlink(missing_ok=True)
            raise
    for tmp, final in parts:  # only a whole export replaces an earlier one
        os.replace(tmp, final)
    return written
