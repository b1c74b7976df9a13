"""Requests and replies of the admin JSON API (docs/protocol.md, "Admin"). Stored rows never leave
the server as they are: each reply is one of these models."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field

from server.api.guards import StrictIn

MAX_BATCH = 500  # links per request


class _In(StrictIn):
    """Strict (server/api/guards.py): ``{"count": true}`` is 422, no text holds a control character."""


# --- session ------------------------------------------------------------------------------------
class LoginIn(_In):
    username: str = Field(min_length=1, max_length=100)
    password: str = Field(min_length=1, max_length=1024)


class SessionOut(BaseModel):
    username: str
    csrf_token: str = Field(description="send it in the X-CSRF-Token header of every POST under /api/admin")
    max_age_s: int = Field(description="the session cookie's lifetime from login [s]")


class OkOut(BaseModel):
    ok: bool = True


# --- protocols and studies ------------------------------------------------------------------------
class CrowdsourcingIn(_In):
    """Overrides of the protocol's [crowdsourcing] table; a field left out keeps the protocol's value."""

    external_id_param: str | None = Field(None, max_length=64)
    completion_url: str | None = Field(None, max_length=500)
    completion_code: str | None = Field(None, max_length=64)


class ProtocolSourceIn(_In):
    """Either a shipped protocol (its folder name) or an uploaded TOML with its Markdown texts."""

    shipped: str | None = Field(None, max_length=100, examples=["paper"])
    toml: str | None = Field(None, max_length=64000)
    file_name: str = Field("protocol.toml", max_length=100)
    texts: dict[str, str] = Field(default_factory=dict, description="file name -> Markdown, as the TOML names them")
    crowdsourcing: CrowdsourcingIn | None = None

    multiline = frozenset({"toml", "texts"})  # files: lines and tabs


class StudyCreateIn(ProtocolSourceIn):
    name: str | None = Field(None, max_length=200, description="default: the protocol's study.name")
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="default: random")
    open: bool = Field(False, description="open it for participants at once (default: created paused)")


class ProtocolPreviewOut(BaseModel):
    source: str
    hash: str = Field(description="SHA-256 of the protocol's canonical JSON, as it would be stored")
    name: str
    toml: str
    notes: list[str]
    protocol: dict


class StatusIn(_In):
    status: Literal["open", "paused", "closed"]


class CrowdsourcingOut(BaseModel):
    external_id_param: str
    completion_url: str
    completion_code: str


class StudyOut(BaseModel):
    id: int
    name: str
    status: str
    seed: int
    protocol_hash: str
    created_at: datetime
    study_link: str = Field(description="the study-wide link (full URL)")
    crowdsourcing_link: str = Field(description="the study-wide link with the external-id parameter to fill in")
    crowdsourcing: CrowdsourcingOut
    participants: int
    completed: int
    live: int


class StudyDetailOut(StudyOut):
    protocol: dict = Field(description="the stored protocol (texts included)")


# --- links ------------------------------------------------------------------------------------------
class LinksIn(_In):
    count: int = Field(1, ge=1, le=MAX_BATCH)
    label: str | None = Field(None, max_length=180, description="the label (one link) or label prefix (a batch)")


class LinkOut(BaseModel):
    public_id: str
    label: str | None
    url: str
    step: str
    created_at: datetime
    last_seen_at: datetime | None


class BatchOut(BaseModel):
    batch: str
    label: str | None
    count: int
    started: int = Field(description="links that were opened (consent given or declined)")
    created_at: datetime


class LinksCreatedOut(BaseModel):
    batch: str
    links: list[LinkOut]


class LinksOut(BaseModel):
    batches: list[BatchOut]
    links: list[LinkOut]


# --- dashboard ------------------------------------------------------------------------------------
class ParticipantRow(BaseModel):
    public_id: str
    label: str | None
    external_id: str | None
    simulated: bool
    pilot: bool = Field(False, description="the experimenter's own preview run (never analysed)")
    withdrawn: bool = Field(False, description="withdrew (data flagged, or deleted: see data_deleted)")
    data_deleted: bool = Field(False, description="the participant's data were deleted (deletions audit)")
    status: str = Field(description="driving now / answering / ... / completed / declined / screened out")
    step: str
    trial_index: int
    trials_total: int
    trials_ended: int
    responses: int
    live: bool
    completion_code: str | None
    created_at: datetime
    last_seen_at: datetime | None


class ConditionRow(BaseModel):
    road_length_m: float
    alpha: float
    in_design: bool
    started: int
    ended: int
    completed: int
    collision: int
    timeout: int
    aborted: int
    collision_robot: int = 0  # collisions the robot caused (alone or with the human)
    collision_human: int = 0  # collisions the human alone caused
    adaptive_rule: str | None = None  # an adaptive condition's rule (alpha: the robot's alpha at the start)
    criticality: CriticalityOut | None = Field(None, description="the criticality measures of the condition's "
                                               "ended trials (None: no ended trial with them computed)")


class CriticalityOut(BaseModel):
    """A condition's criticality measures (server/sim/criticality.py; docs/task_model.md)."""

    trials: int = Field(description="ended trials with the measures computed")
    ttc_trials: int = Field(description="of them, trials in which the cars closed in one band (a min TTC)")
    min_ttc_median_s: float | None = Field(description="median min time to collision over the ttc_trials")
    ttc_critical: int = Field(description="trials whose min TTC was below ttc_critical_s")
    ttc_critical_share: float | None = Field(description="ttc_critical / trials")
    ttc_critical_s: float = Field(description="the threshold of a critical encounter [s]")
    pet_median_s: float | None = Field(description="median post-encroachment time at the merge (trials with one)")
    max_drac_median_mps2: float | None = Field(description="median max deceleration rate to avoid a crash")
    min_longitudinal_gap_median_m: float | None = Field(description="median min bumper-to-bumper gap in one band")


class BalanceOut(BaseModel):
    conditions: int
    analysed_trials: int = Field(description="ended, not aborted, of the design's conditions")
    min_per_condition: int
    max_per_condition: int
    expected_per_condition: float
    chi_square: float | None = Field(description="Pearson's statistic against equal counts (None below 1 trial)")
    df: int


class ExclusionRow(BaseModel):
    kind: Literal["participant", "trial"]
    public_id: str
    label: str | None
    trial_id: int | None = None
    trial_index: int | None = None
    reason: str


class DashboardOut(BaseModel):
    study: StudyOut
    participants: list[ParticipantRow]
    conditions: list[ConditionRow]
    balance: BalanceOut
    exclusions: list[ExclusionRow]
    screened_out: int = Field(description="participants screened out by the protocol's [eligibility] "
                              "after the demographics (they never drive)")
    quota: QuotaOut
    client_flags: list[ClientFlagRow] = Field(description="trials whose page drew slowly or lost focus")
    nodes: list[NodeLoadOut] = Field(default_factory=list, description="the server nodes' load now: this node, "
                                     "then every other live node with drives; `overloaded` with the reasons")
    lobby: LobbyOut | None = Field(None, description="the lobby of human partners (issue 29): only for a "
                                   "protocol with human partners, or a study with lobby activity")


class LobbyWaitingRow(BaseModel):
    public_id: str
    label: str | None
    trial_id: int
    trial_index: int
    waiting_s: float = Field(description="how long they have waited in this node's lobby [s]")
    timeout_s: float = Field(description="[pairing] timeout_s: then they drive with the robot")
    connected: bool


class LobbyPairRow(BaseModel):
    """A pair's drive running now: `human` drives the "human" car (waited first; their row holds the ticks)."""

    human_public_id: str
    robot_public_id: str
    trial_id: int = Field(description="the first participant's trial (the drive's record)")
    state: str
    tick: int | None
    human_left: bool
    robot_left: bool


class LobbyOut(BaseModel):
    study_id: int
    human_partners: bool = Field(description="the protocol has human partners ([conditions] partners)")
    on_partner_lost: str | None = None  # [pairing] on_partner_lost; None without human partners
    timeout_s: float | None = None  # [pairing] timeout_s
    waiting: list[LobbyWaitingRow] = Field(description="this node's lobby now, longest waiting first")
    pairs_now: list[LobbyPairRow] = Field(description="this node's pairs' drives running now")
    pairs: int = Field(description="pairs formed in the study (stored: the first participants' rows)")
    fallbacks: int = Field(description="trials of the study driven with the robot after the lobby's timeout")
    partners_left: int = Field(description="participants who left a pair's drive (their car then robot-driven "
                               "or the drive aborted): rows with left_tick")
    wait_p50_s: float | None = None  # the study's stored lobby waits (paired or fallen back) [s]
    wait_p95_s: float | None = None
    wait_max_s: float | None = None
    node: dict = Field(description="this node's lobby figures, as GET /api/ops/lobby (all studies)")


class NodeLoadOut(BaseModel):
    node_id: str
    this_node: bool = Field(description="the node that answered")
    drives: int = Field(description="drives running on the node now")
    recent_ticks: int = Field(description="the drives' recent ticks measured (the last 50 of each)")
    missed_ticks: int = Field(description="of those, the ticks that started a whole tick or more late")
    missed_share: float | None
    lateness_mean_ms: float | None = Field(description="mean lateness of those ticks [ms]")
    lateness_max_ms: float | None
    store_backlog_max: int = Field(description="the most ticks a drive's worker has not stored yet")
    overloaded: bool = Field(description="missed share >= 5 %, mean lateness >= 50 ms, or a backlog >= 15 ticks")
    reasons: list[str]


class QuotaOut(BaseModel):
    completed: int = Field(description="real participants who completed (no bots, pilots, withdrawn or deleted)")
    max_completed: int | None = Field(description="the protocol's recruitment.max_completed (null: no quota)")
    full: bool = Field(description="the quota is reached: the study link admits no new participant")


class ClientFlagRow(BaseModel):
    public_id: str
    label: str | None
    trial_id: int
    trial_index: int
    fps_median: float | None
    fps_p5: float | None
    blur_s: float
    hidden_s: float
    reasons: list[str]
    excluded: bool = Field(description="the protocol's [exclusions] min_fps / max_blur_s exclude the trial")


class DeleteIn(_In):
    reason: str = Field(min_length=1, max_length=500, description="why the data are deleted (kept in the audit)")

    multiline = frozenset({"reason"})  # free text


class DeletionOut(BaseModel):
    id: int
    at: datetime
    study_id: int
    participant_public_id: str
    kind: Literal["withdrawal", "experimenter"]
    actor: str = Field(description="the admin's user name, or 'participant' for a withdrawal")
    reason: str
    trials_deleted: int


class PilotOut(BaseModel):
    public_id: str
    url: str = Field(description="the pilot participant's page (/p/{token}); open it to take the study")


# --- live -------------------------------------------------------------------------------------------
class LatenessOut(BaseModel):
    last_ms: float | None
    mean_ms: float | None
    max_ms: float | None
    samples: int


class LiveRow(BaseModel):
    public_id: str
    label: str | None
    study_id: int | None
    trial_id: int
    trial_index: int
    trials_total: int
    practice: bool
    road_length_m: float
    alpha: float
    adaptive_rule: str | None = None  # an adaptive condition's rule (alpha: the robot's alpha at the start)
    state: str
    tick: int | None
    t_s: float | None
    running_for_s: float
    connected: bool
    spectators: int
    lateness: LatenessOut
    node_id: str | None = None  # the server node that runs the drive
    # human partners (issue 29): "human" (a pair's drive), else "robot"; the other
    # participant's public id, and which car this participant drives ("human": the first; "robot": the second)
    partner: str = "robot"
    partner_public_id: str | None = None
    car: str = "human"


# --- trials -----------------------------------------------------------------------------------------
class AnswerOut(BaseModel):
    column: str
    question: str
    value: int
    label: str


class TrialRow(BaseModel):
    trial_id: int
    study_id: int
    public_id: str
    label: str | None
    simulated: bool
    index: int
    practice: bool
    road_length_m: float
    alpha: float
    adaptive_rule: str | None = None  # an adaptive condition's rule (alpha: the robot's alpha at the start)
    robot_colour: str
    planner_mode: str
    world: str
    view: str
    safety: str | None = None  # the safety layer that ran (None: stored before the layer existed)
    # what the participant drove with: keyboard or gamepad, and the gamepad's mapping (JSON; issue 28)
    input_device: str | None = None
    input_mapping: str | None = None
    outcome: str | None
    collision: bool | None
    collision_cause: str | None = None  # robot, human or both
    human_success: bool | None
    robot_success: bool | None
    human_merge_time_s: float | None
    robot_merge_time_s: float | None
    human_reward: float | None
    robot_reward: float | None
    duration_s: float | None
    # criticality measures (server/sim/criticality.py); None where undefined or not computed
    min_ttc_s: float | None = None
    min_time_headway_s: float | None = None
    pet_s: float | None = None
    min_lateral_gap_m: float | None = None
    min_longitudinal_gap_m: float | None = None
    max_drac_mps2: float | None = None
    answers: list[AnswerOut]
    response_time_s: float | None
    started_at: datetime
    ended_at: datetime | None
    # human partners (issue 29): robot, human or fallback; the other participant (public id); a second
    # participant's row points at the drive's record (drive_trial_id); the ticks the robot took a car over
    partner: str = "robot"
    partner_public_id: str | None = None
    drive_trial_id: int | None = None
    partner_left_tick: int | None = None
    left_tick: int | None = None
    lobby_wait_s: float | None = None


class TrialsOut(BaseModel):
    total: int = Field(description="rows matching the filters (all pages)")
    offset: int
    limit: int
    rows: list[TrialRow]


class ReplayConfig(BaseModel):
    """The ``hello`` fields the renderer needs (docs/protocol.md, "Driving")."""

    road: dict
    car: dict
    human: dict
    robot: dict
    tick_s: float
    estimator_grid: list[float] = []  # the alpha_H values of ticks["estimate"] (the robot's posterior)
    view: str = "top-down"  # the view the trial was driven in; the replay can show either


class DriveCar(BaseModel):
    public_id: str | None
    label: str | None = None
    trial_id: int | None = None  # their row of the drive
    left_tick: int | None = None  # from this tick the robot planner drove this car


class DriveOut(BaseModel):
    """A pair's drive (issue 29): whose car is whose in the stored ticks (`human`: the first participant,
    keys in ticks["keys"]; `robot`: the second, keys in ticks["partner_keys"])."""

    trial_id: int = Field(description="the row that holds the ticks (the first participant's)")
    human: DriveCar
    robot: DriveCar


class TrialDetailOut(BaseModel):
    trial: TrialRow
    config: ReplayConfig
    events: list[dict]
    ticks: dict[str, list] = Field(description="one array per column of the stored ticks, in tick order")
    drive: DriveOut | None = Field(None, description="a pair's drive: the cars' participants (the ticks and "
                                   "config are the drive's record, the first participant's side)")


DashboardOut.model_rebuild()  # its quota, client_flags and lobby shapes are defined below it
