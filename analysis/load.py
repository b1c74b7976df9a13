"""Read an export directory (the export format is the contract with the study's storage).

Two layouts are read alike: the export's (`trials.csv`, ...) and the study archive's `data/` folder,
whose tables have Psych-DS names (`study-3_description-trials_data.csv`: a `description-<name>` pair, the
official keyword `description`, among keyword-value pairs, ending `_data.csv`; server/db/export.py,
`psych_ds_file_name`).

Booleans may be written True/False, true/false, 1/0 or yes/no; they are parsed here once so the
rest of the analysis sees real booleans. Empty merge times (failed agents) become NaN.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from study_protocol.loader import protocol_from_json
from study_protocol.schema import VIEWS, Protocol

CRITICALITY_COLUMNS = ("min_ttc_s", "min_time_headway_s", "pet_s", "min_lateral_gap_m", "min_longitudinal_gap_m",
                       "max_drac_mps2")
PARTICIPANT_BOOLS = ("driving_licence", "simulated", "completed", "pilot")
TRIAL_BOOLS = ("practice", "simulated", "collision", "human_success", "robot_success")
RESPONSE_BOOLS = ("practice",)
TICK_BOOLS = ("collision", "planner_exact", "safety_override")

TRIAL_FLOATS = ("road_length_m", "alpha", "human_merge_time_s", "robot_merge_time_s", "human_reward",
                "robot_reward", "q1_value", "q2_value", "duration_s", "human_start_speed_mps",
                "robot_start_speed_mps", "client_fps_median", "client_lost_focus_s", "lobby_wait_s",
                # the criticality measures (server/sim/criticality.py); exports made before them: all NaN
                *CRITICALITY_COLUMNS)
TICK_FLOATS = ("t_s", "human_y_m", "human_x_m", "human_v_mps", "human_lane", "robot_y_m", "robot_x_m",
               "robot_v_mps", "robot_lane", "human_reward", "robot_reward")

REQUIRED_TRIAL_COLUMNS = ("participant_id", "trial_index", "practice", "road_length_m", "alpha", "outcome",
                          "collision", "human_success", "robot_success", "human_merge_time_s",
                          "robot_merge_time_s", "human_reward", "robot_reward")
REQUIRED_PARTICIPANT_COLUMNS = ("participant_id", "driving_licence", "simulated")

_TRUE = {"true", "1", "1.0", "yes", "y", "t"}
_FALSE = {"false", "0", "0.0", "no", "n", "f"}


class ExportError(ValueError):
    """An export directory that cannot be analysed; the message names the file and the column."""


# Psych-DS data file names (keyword-value pairs joined by "_", then "_data.csv") with a `description-` keyword
_PSYCH_DS_TABLE = re.compile(
    r"^(?:[a-z]+-[a-zA-Z0-9]+_)*description-(?P<table>[a-zA-Z0-9]+)(?:_[a-z]+-[a-zA-Z0-9]+)*_data\.csv$")


def table_file(export_dir: str | Path, table: str) -> Path | None:
    """The file holding `table` ("trials", ...) in an export folder: `<table>.csv`, or the one Psych-DS
    data file named with `description-<table>` (the study archive's data/); None when there is neither.
    Both layouts at once, or two Psych-DS files of one table, are refused: which one is meant is unclear."""
    d = Path(export_dir)
    plain = d / f"{table}.csv"
    named = sorted(p for p in d.glob("*_data.csv")
                   if (m := _PSYCH_DS_TABLE.match(p.name)) is not None and m["table"] == table)
    found = ([plain] if plain.is_file() else []) + named
    if len(found) > 1:
        raise ExportError(f"{d}: {len(found)} files hold the {table} table ({', '.join(p.name for p in found)}); "
                          "keep one")
    return found[0] if found else None


def parse_bool(value) -> bool | None:
    """True/False, 1/0, yes/no (any case) -> bool; empty or missing -> None."""
    if value is None:
        return None
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return bool(value)
    if isinstance(value, float | np.floating):
        return None if np.isnan(value) else bool(value)
    text = str(value).strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    if text in ("", "nan", "none", "null"):
        return None
    raise ValueError(f"not a boolean: {value!r}")


def _bool_column(df: pd.DataFrame, col: str, file: str, default: bool | None = False) -> None:
    if col not in df.columns:
        df[col] = default
        return
    try:
        parsed = [parse_bool(v) for v in df[col].tolist()]
    except ValueError as exc:
        raise ExportError(f"{file}: column {col}: {exc}") from None
    df[col] = pd.Series([default if v is None else v for v in parsed], index=df.index, dtype=object)
    if default is not None:
        df[col] = df[col].astype(bool)


def _float_columns(df: pd.DataFrame, cols, file: str) -> None:
    for col in cols:
        if col in df.columns:
            converted = pd.to_numeric(df[col], errors="coerce")
            bad = converted.isna() & df[col].notna() & (df[col].astype(str).str.strip() != "")
            if bad.any():
                raise ExportError(f"{file}: column {col}: not a number: {df[col][bad].iloc[0]!r}")
            df[col] = converted.astype(float)


def _read(path: Path, required: tuple[str, ...] = ()) -> pd.DataFrame:
    # Everything as text first, so ids keep their leading zeros and booleans their spelling.
    df = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise ExportError(f"{path.name}: missing column(s) {', '.join(missing)}")
    df = df.astype(object).where(df.notna(), None)
    return df


def _fill_answers(trials: pd.DataFrame, responses: pd.DataFrame) -> pd.DataFrame:
    """Answers missing from trials.csv are taken from responses.csv (same participant and trial)."""
    value_cols = [c for c in responses.columns if c.endswith("_value") and c != "response_time_s"]
    if not value_cols or not len(responses):
        for c in value_cols:
            if c not in trials.columns:
                trials[c] = np.nan
        return trials
    resp = responses.drop_duplicates(["participant_id", "trial_index"], keep="last")
    resp = resp.set_index(["participant_id", "trial_index"])
    idx = pd.MultiIndex.from_frame(trials[["participant_id", "trial_index"]])
    for c in value_cols:
        from_responses = pd.Series(resp[c].reindex(idx).to_numpy(), index=trials.index, dtype=float)
        trials[c] = trials[c].astype(float).fillna(from_responses) if c in trials.columns else from_responses
    return trials


@dataclass
class ExportData:
    """The export's tables with parsed types. `ticks` may be empty (no tick records exported)."""

    participants: pd.DataFrame
    trials: pd.DataFrame
    responses: pd.DataFrame
    ticks: pd.DataFrame
    source: str = ""
    studies: pd.DataFrame = field(default_factory=pd.DataFrame)  # studies.csv (optional): provenance
    flow: pd.DataFrame = field(default_factory=pd.DataFrame)  # flow.csv (optional): the participant flow


def export_protocol(export_dir: str | Path, study_id: str | int | None = None) -> tuple[Protocol, Path] | None:
    """The protocol the study ran, as the export stores it (protocol_study<ID>.json), or None.

    With several studies in the export and no `study_id`, only protocols that are all the same count."""
    d = Path(export_dir)
    files = sorted(d.glob("protocol_study*.json"))
    if study_id is not None:
        files = [f for f in files if f.name == f"protocol_study{study_id}.json"]
    texts = {f.read_text(encoding="utf-8").strip(): f for f in files}
    if len(texts) != 1:
        return None
    text, path = next(iter(texts.items()))
    try:
        return protocol_from_json(text), path
    except ValueError as exc:
        raise ExportError(f"{path.name}: not a valid protocol: {exc}") from None


def load_export(export_dir: str | Path, *, study_id: str | None = None) -> ExportData:
    """Read participants.csv, trials.csv, responses.csv and ticks.csv (the last two optional), or the
    same tables under their Psych-DS names (`table_file`)."""
    d = Path(export_dir)
    if not d.is_dir():
        raise ExportError(f"{d}: export directory not found")
    paths = {table: table_file(d, table) for table in ("participants", "trials", "responses", "ticks", "studies",
                                                       "flow")}
    for table in ("participants", "trials"):
        if paths[table] is None:
            raise ExportError(f"{d}: {table}.csv (or a Psych-DS study-<ID>_description-{table}_data.csv) not found")
    names = {table: p.name if p is not None else f"{table}.csv" for table, p in paths.items()}
    participants = _read(paths["participants"], REQUIRED_PARTICIPANT_COLUMNS)
    trials = _read(paths["trials"], REQUIRED_TRIAL_COLUMNS)
    responses = _read(paths["responses"]) if paths["responses"] else pd.DataFrame(
        columns=["participant_id", "trial_index", "practice", "q1", "q2", "q1_value", "q2_value"])
    ticks = _read(paths["ticks"]) if paths["ticks"] else pd.DataFrame(
        columns=["participant_id", "trial_index", "tick", "t_s"])
    studies = _read(paths["studies"], ("study_id",)) if paths["studies"] else pd.DataFrame(
        columns=["study_id"])
    studies["study_id"] = studies["study_id"].astype(str)
    flow = _read(paths["flow"], ("study_id", "stage", "participants")) if paths["flow"] else pd.DataFrame(
        columns=["study_id", "stage", "part_of", "participants", "simulated", "pilot", "description"])
    flow["study_id"] = flow["study_id"].astype(str)
    for col in ("participants", "simulated", "pilot"):
        if col in flow.columns:
            flow[col] = pd.to_numeric(flow[col], errors="coerce").fillna(0).astype(int)

    for col in PARTICIPANT_BOOLS:
        # A licence that is not recorded is not a licence; simulated/completed default to False.
        _bool_column(participants, col, names["participants"], default=False)
    for col in TRIAL_BOOLS:
        _bool_column(trials, col, names["trials"], default=False)
    for col in RESPONSE_BOOLS:
        _bool_column(responses, col, names["responses"], default=False)
    for col in TICK_BOOLS:
        if col in ticks.columns:
            _bool_column(ticks, col, names["ticks"], default=None if col == "planner_exact" else False)

    for col in CRITICALITY_COLUMNS:
        if col not in trials.columns:
            trials[col] = np.nan
    _float_columns(trials, TRIAL_FLOATS, names["trials"])
    _float_columns(responses, ("q1_value", "q2_value", "response_time_s"), names["responses"])
    _float_columns(ticks, TICK_FLOATS, names["ticks"])
    for df, file in ((trials, names["trials"]), (responses, names["responses"]), (ticks, names["ticks"])):
        for col in ("trial_index", "tick"):
            if col in df.columns:
                num = pd.to_numeric(df[col], errors="coerce")
                if num.isna().any():
                    raise ExportError(f"{file}: column {col}: missing or not an integer")
                df[col] = num.astype(int)
    for df in (participants, trials, responses, ticks):
        df["participant_id"] = df["participant_id"].astype(str)
        if "study_id" in df.columns:
            df["study_id"] = df["study_id"].map(lambda v: None if v is None else str(v))

    if study_id is not None:
        for df, file in ((participants, names["participants"]), (trials, names["trials"])):
            if "study_id" not in df.columns:
                raise ExportError(f"{file}: no study_id column to select study {study_id!r} by")
        participants = participants[participants["study_id"] == str(study_id)]
        studies = studies[studies["study_id"] == str(study_id)]
        flow = flow[flow["study_id"] == str(study_id)]
        trials = trials[trials["study_id"] == str(study_id)]
        keep = set(participants["participant_id"])
        responses = responses[responses["participant_id"].isin(keep)]
        ticks = ticks[ticks["participant_id"].isin(keep)]

    trials = _fill_answers(trials, responses)
    # the view each trial was driven in; exports from before views existed: all top-down
    trials["view"] = trials["view"].fillna("top-down").astype(str) if "view" in trials.columns else "top-down"
    bad_views = set(trials["view"]) - set(VIEWS)
    if bad_views:
        raise ExportError(f"{names['trials']}: column view: unknown value(s) {sorted(bad_views)}")
    if "partner" in trials.columns:  # who drove the other car (issue 29); older exports: none, all robot
        trials["partner"] = trials["partner"].fillna("robot").astype(str)
        bad_partners = set(trials["partner"]) - {"robot", "human", "fallback"}
        if bad_partners:
            raise ExportError(f"{names['trials']}: column partner: unknown value(s) {sorted(bad_partners)}")
    bad_outcomes = set(trials["outcome"].dropna()) - {"completed", "collision", "timeout", "aborted"}
    if bad_outcomes:
        raise ExportError(f"{names['trials']}: column outcome: unknown value(s) {sorted(bad_outcomes)}")
    trials["alpha"] = trials["alpha"].round(9)
    return ExportData(participants=participants.reset_index(drop=True), trials=trials.reset_index(drop=True),
                      responses=responses.reset_index(drop=True), ticks=ticks.reset_index(drop=True),
                      source=str(d), studies=studies.reset_index(drop=True), flow=flow.reset_index(drop=True))
