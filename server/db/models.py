"""The study database's tables, as SQLAlchemy 2 typed models.

Units are in the column names (``_m`` metres, ``_s`` seconds, ``_mps`` m/s, ``_ms`` milliseconds).
All timestamps are timezone-aware UTC (``UTCDateTime``) on both SQLite and PostgreSQL. Constraint
names follow ``NAMING`` so migrations name them the same on every backend.

- ``Study``: a protocol (its canonical JSON and SHA-256) run with a seed; status open/paused/closed.
- ``Participant``: one person (or bot, ``simulated``) in a study. ``public_id`` is the key passed to
  ``schedule_for`` and the id in the export; ``token`` is the unguessable access token in their link.
  ``step`` is where they are in the flow (``STEPS`` lists the usual ones; not enforced here).
- ``Trial``: one row per trial started, unique per (participant, index). The start state is the
  schedule's ``TrialSpec``; the outcome columns stay NULL until the trial ends.
- ``Tick``: one row per simulation step (0.2 s) of a trial; robot/human state NULL once that car left.
  With the trial's ``tiebreak_seed`` and ``planner_budget_s`` it is what ``merge-study replay`` re-runs.
- ``Response``: the two answers after a trial (option values), at most one per trial.
- ``Event``: connect / disconnect / resume / abort and the like, with time.
- ``ClientMeasurement``: what the participant's page measured during one trial (device, frame rate,
  round trip, focus), sent by the page at the trial's end; at most one per trial.
- ``KeyEvent``: one key down/up of the participant's page during a trial, with the page's timestamp and
  the server's tick and clock at its arrival (the raw input log).
- ``Deletion``: the append-only audit of deleted participant data (who, when, whose public id, why;
  never the data). Triggers refuse UPDATE and DELETE on it (migration 0008) and an insert of an id that
  exists (migration 0011: INSERT OR REPLACE, ON CONFLICT).
- ``Admin``: experimenter accounts (the password hash is made by the API, never stored in clear).
"""

from __future__ import annotations

import secrets
import uuid
from datetime import UTC, datetime, timedelta

from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Double,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    func,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from server import provenance
from server.sim.attribution import CAUSES
from server.sim.trial import OUTCOMES
from study_protocol.schema import PARTNER_KINDS, PARTNERS, VIEWS

STUDY_STATUSES: tuple[str, ...] = ("open", "paused", "closed")
WORLDS: tuple[str, ...] = ("sumo", "kinematic")
STEPS: tuple[str, ...] = ("consent", "demographics", "instructions", "trial", "questions", "debrief", "done")
EVENT_KINDS: tuple[str, ...] = ("connect", "disconnect", "resume", "abort")  # the usual ones; not enforced

NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_token() -> str:
    """An unguessable access token (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def new_public_id() -> str:
    return uuid.uuid4().hex


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UTCDateTime(TypeDecorator):
    """A timezone-aware UTC datetime on every backend (SQLite keeps no zone: it is stored as UTC)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: store timezone-aware times (UTC)")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


class Study(Base):
    __tablename__ = "studies"
    __table_args__ = (CheckConstraint(_in("status", STUDY_STATUSES), name="status"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    protocol_json: Mapped[str] = mapped_column(Text)
    protocol_hash: Mapped[str] = mapped_column(String(64), index=True)
    seed: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(16), default="open")
    study_link_token: Mapped[str] = mapped_column(String(64), unique=True, default=lambda: secrets.token_urlsafe(16))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # The code that created the study (server/provenance.py); NULL for studies made before it was recorded.
    software_version: Mapped[str | None] = mapped_column(String(64), default=lambda: provenance.package_version())
    software_commit: Mapped[str | None] = mapped_column(String(64), default=lambda: provenance.git_commit())

    participants: Mapped[list[Participant]] = relationship(back_populates="study", order_by="Participant.id")

    def __repr__(self) -> str:
        return f"Study(id={self.id}, name={self.name!r}, status={self.status!r})"


class Participant(Base):
    __tablename__ = "participants"
    __table_args__ = (
        UniqueConstraint("study_id", "external_id"),
        CheckConstraint("age IS NULL OR (age >= 0 AND age <= 150)", name="age"),
        CheckConstraint("current_trial_index >= 0", name="current_trial_index"),
        CheckConstraint("view IS NULL OR " + _in("view", VIEWS), name="view"),
        CheckConstraint("partner IS NULL OR " + _in("partner", PARTNERS), name="partner"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"), index=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True, default=new_public_id)
    token: Mapped[str] = mapped_column(String(64), unique=True, default=new_token)
    label: Mapped[str | None] = mapped_column(String(200))
    external_id: Mapped[str | None] = mapped_column(String(200))  # e.g. a Prolific PID
    gender: Mapped[str | None] = mapped_column(String(32))
    age: Mapped[int | None] = mapped_column(Integer)  # [years]
    driving_licence: Mapped[bool | None] = mapped_column(Boolean)
    consent_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    step: Mapped[str] = mapped_column(String(32), default="consent")
    current_trial_index: Mapped[int] = mapped_column(Integer, default=0)
    completion_code: Mapped[str | None] = mapped_column(String(64))
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    simulated: Mapped[bool] = mapped_column(Boolean, default=False)
    pilot: Mapped[bool] = mapped_column(Boolean, default=False)  # an experimenter's preview (never analysed)
    withdrawn_at: Mapped[datetime | None] = mapped_column(UTCDateTime)  # the participant withdrew
    data_deleted_at: Mapped[datetime | None] = mapped_column(UTCDateTime)  # their data were deleted (see deletions)
    # A simulated participant's own selfishness (the collaborative driver model's alpha); NULL otherwise.
    human_alpha: Mapped[float | None] = mapped_column(Double)
    # A simulated participant's driver model parameters as set or drawn (JSON object, server/bots/virtual.py;
    # a population's draw: server/bots/population.py); NULL for people and for bots through the server.
    human_params: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_seen_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # The participant's view in a design with the view between participants (study_protocol.schedule.
    # between_view of their join order, drawn when they join); NULL in every other design.
    view: Mapped[str | None] = mapped_column(String(16))
    # The language the participant's pages are in (one of the protocol's languages, e.g. "de"; chosen at
    # join: the protocol's fixed one, the link's ?lang=, else the browser's Accept-Language); NULL before.
    language: Mapped[str | None] = mapped_column(String(16))
    # The participant's partner kind ("robot" or "human") with [pairing] design "between" (study_protocol.
    # schedule.between_partner of their join order, drawn when they join); NULL in every other design.
    partner: Mapped[str | None] = mapped_column(String(16))

    study: Mapped[Study] = relationship(back_populates="participants")
    trials: Mapped[list[Trial]] = relationship(back_populates="participant", order_by="Trial.index",
                                               foreign_keys="Trial.participant_id")

    def __repr__(self) -> str:
        return f"Participant(id={self.id}, public_id={self.public_id!r}, step={self.step!r})"


class Trial(Base):
    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("participant_id", "index"),
        CheckConstraint(_in("world", WORLDS), name="world"),
        CheckConstraint("outcome IS NULL OR " + _in("outcome", OUTCOMES), name="outcome"),
        CheckConstraint("collision_cause IS NULL OR " + _in("collision_cause", CAUSES), name="collision_cause"),
        CheckConstraint('"index" >= 0', name="index"),
        CheckConstraint(_in("view", VIEWS), name="view"),
        CheckConstraint(_in("partner", PARTNER_KINDS), name="partner"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"))
    index: Mapped[int] = mapped_column("index", Integer)  # 0 = first practice trial, as in the schedule
    practice: Mapped[bool] = mapped_column(Boolean)
    road_length_m: Mapped[float] = mapped_column(Double)
    alpha: Mapped[float] = mapped_column(Double)  # adaptive: the robot's alpha at the start of the drive
    adaptive_rule: Mapped[str | None] = mapped_column(String(16))  # complement / match / fixed; NULL: fixed alpha
    seed: Mapped[int] = mapped_column(BigInteger)
    robot_colour: Mapped[str] = mapped_column(String(32))
    human_lane: Mapped[int] = mapped_column(Integer)  # start lane; the robot's goal
    robot_lane: Mapped[int] = mapped_column(Integer)  # start lane; the human's goal
    human_speed_mps: Mapped[float] = mapped_column(Double)  # start speed
    robot_speed_mps: Mapped[float] = mapped_column(Double)
    planner_mode: Mapped[str] = mapped_column(String(32))
    safety: Mapped[str | None] = mapped_column(String(16))  # the safety layer that ran (NULL: before it existed)
    # What else decides the robot's drive, for `merge-study replay` (NULL: stored before it was recorded):
    tiebreak_seed: Mapped[int | None] = mapped_column(BigInteger)  # seed of the robot's tie-break generator
    planner_budget_s: Mapped[float | None] = mapped_column(Double)  # paper mode's budget per call [s]; NULL: exact
    world: Mapped[str] = mapped_column(String(16))
    # The view the participant drove in (the schedule's TrialSpec.view); trials stored before views
    # existed were all top-down.
    view: Mapped[str] = mapped_column(String(16), default="top-down", server_default="top-down")
    outcome: Mapped[str | None] = mapped_column(String(16))  # NULL until the trial ended
    collision: Mapped[bool | None] = mapped_column(Boolean)
    collision_cause: Mapped[str | None] = mapped_column(String(8))  # robot / human / both (server/sim/attribution.py)
    human_success: Mapped[bool | None] = mapped_column(Boolean)
    robot_success: Mapped[bool | None] = mapped_column(Boolean)
    human_merge_time_s: Mapped[float | None] = mapped_column(Double)
    robot_merge_time_s: Mapped[float | None] = mapped_column(Double)
    human_reward: Mapped[float | None] = mapped_column(Double)
    robot_reward: Mapped[float | None] = mapped_column(Double)
    duration_s: Mapped[float | None] = mapped_column(Double)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # the server node that runs the live trial (NULL: headless runs, and trials from before nodes)
    node_id: Mapped[str | None] = mapped_column(String(64), index=True)
    # Surrogate safety measures of the ended trial (server/sim/criticality.py, docs/task_model.md,
    # "Criticality measures"); NULL where the situation never arose, all NULL when not computed (a
    # trial stored before them: min_lateral_gap_m exists for every computed trial).
    min_ttc_s: Mapped[float | None] = mapped_column(Double)  # [s] minimum time to collision
    min_time_headway_s: Mapped[float | None] = mapped_column(Double)  # [s] minimum bumper-to-bumper time gap
    pet_s: Mapped[float | None] = mapped_column(Double)  # [s] post-encroachment time at the merge
    min_lateral_gap_m: Mapped[float | None] = mapped_column(Double)  # [m] signed, while side by side
    min_longitudinal_gap_m: Mapped[float | None] = mapped_column(Double)  # [m] signed, while in one band
    max_drac_mps2: Mapped[float | None] = mapped_column(Double)  # [m/s^2] deceleration rate to avoid a crash
    # The input device the participant drove this trial with ("keyboard" or "gamepad") and the device's
    # mapping (JSON: gamepad id, axis and buttons, thresholds, dead zones); NULL for bots and older trials.
    input_device: Mapped[str | None] = mapped_column(String(16))
    input_mapping: Mapped[str | None] = mapped_column(Text)
    # Who drove the other car (issue 29): "robot" (the paper), "human" (another participant: the pair's
    # drive) or "fallback" (a human-partner trial driven with the robot: no partner within the lobby's
    # timeout). A pair's drive has ONE record of ticks: the first to arrive drove the "human" car and its
    # row holds the ticks (both participants' keys: ticks.keys and ticks.partner_keys); the second drove
    # the "robot" car and its row points there (`drive_trial_id`), with the drive's start state seen from
    # its side (human and robot swapped) and the drive's outcome and measures copied when it ends.
    partner: Mapped[str] = mapped_column(String(16), default="robot", server_default="robot")
    # the other participant's id (participants.id; no foreign key: trials join participants by participant_id
    # alone, and a partner's deleted data leave their tombstone row)
    partner_participant_id: Mapped[int | None] = mapped_column(Integer)
    # no foreign key (as partner_participant_id): SQLite cannot add one to a table with data without
    # rebuilding it (migration 0017); deleting the first participant's data sets it NULL (db/rights.py)
    drive_trial_id: Mapped[int | None] = mapped_column(Integer)
    # The tick from which the robot planner drove the partner's car (the partner disconnected past the
    # grace period or withdrew; [pairing] on_partner_lost = "robot"), or at which the drive was aborted.
    partner_left_tick: Mapped[int | None] = mapped_column(Integer)
    # The tick at which this row's own participant left the pair's drive (their car driven on by the robot)
    left_tick: Mapped[int | None] = mapped_column(Integer)
    lobby_wait_s: Mapped[float | None] = mapped_column(Double)  # [s] in the lobby before pairing or fallback

    participant: Mapped[Participant] = relationship(back_populates="trials", foreign_keys=[participant_id])
    response: Mapped[Response | None] = relationship(back_populates="trial")

    @property
    def ended(self) -> bool:
        return self.outcome is not None

    def __repr__(self) -> str:
        return (f"Trial(id={self.id}, participant_id={self.participant_id}, index={self.index}, "
                f"outcome={self.outcome!r})")


class Tick(Base):
    __tablename__ = "ticks"

    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), primary_key=True)
    tick: Mapped[int] = mapped_column(Integer, primary_key=True)  # t = tick * dt
    t: Mapped[float] = mapped_column(Double)  # [s] from the trial's start
    human_y: Mapped[float | None] = mapped_column(Double)  # [m] along the road, centre of the car
    human_x: Mapped[float | None] = mapped_column(Double)  # [m] from the road's right edge
    human_v: Mapped[float | None] = mapped_column(Double)  # [m/s]
    human_lane: Mapped[int | None] = mapped_column(Integer)
    robot_y: Mapped[float | None] = mapped_column(Double)
    robot_x: Mapped[float | None] = mapped_column(Double)
    robot_v: Mapped[float | None] = mapped_column(Double)
    robot_lane: Mapped[int | None] = mapped_column(Integer)
    human_action: Mapped[str | None] = mapped_column(String(16))  # NULL at tick 0 and once the car left
    robot_action: Mapped[str | None] = mapped_column(String(16))
    keys: Mapped[str] = mapped_column(String(64), default="")  # keys held, e.g. "up+left"
    # the keys the second participant of a pair's drive held (they drove the "robot" car); NULL: the robot drove
    partner_keys: Mapped[str | None] = mapped_column(String(64))
    human_reward: Mapped[float] = mapped_column(Double)  # reward earned by this step
    robot_reward: Mapped[float] = mapped_column(Double)
    collision: Mapped[bool] = mapped_column(Boolean)  # the task model's footprint test
    world_collision: Mapped[bool] = mapped_column(Boolean, default=False)  # the world's own signal (SUMO)
    planner_value: Mapped[float | None] = mapped_column(Double)
    planner_elapsed_ms: Mapped[float | None] = mapped_column(Double)  # [ms]
    planner_exact: Mapped[bool | None] = mapped_column(Boolean)
    planner_nodes: Mapped[int | None] = mapped_column(BigInteger)
    safety_override: Mapped[bool | None] = mapped_column(Boolean)  # the layer chose a non-optimal action
    safety_rejected: Mapped[str | None] = mapped_column(String(64))  # actions the layer rejected, e.g. "left+stay"
    # the layer's proper response to a human closing on the robot, e.g. "speed-away", "brake", "steer-away";
    # NULL: none taken (or no layer ran)
    safety_response: Mapped[str | None] = mapped_column(String(32))
    # False: a budgeted paper-mode call stopped at its deadline (its result depends on wall time, so a
    # replay drives the stored action); NULL: no planner call, or stored before it was recorded
    planner_replayable: Mapped[bool | None] = mapped_column(Boolean)
    tiebreak_state: Mapped[str | None] = mapped_column(Text)  # tie-break generator state after such a call (JSON)
    # The robot's estimate of the human's selfishness (server/planning/estimator.py), after this step's decision.
    estimate_mean: Mapped[float | None] = mapped_column(Double)  # E[alpha_H]
    estimate: Mapped[str | None] = mapped_column(Text)  # the posterior on the protocol's grid, JSON list
    estimate_updated: Mapped[bool | None] = mapped_column(Boolean)  # this step's observation updated it
    estimator_ms: Mapped[float | None] = mapped_column(Double)  # [ms] the estimator's cost at this tick
    robot_alpha: Mapped[float | None] = mapped_column(Double)  # the alpha the robot planned with


class Response(Base):
    __tablename__ = "responses"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), unique=True)
    q1: Mapped[int] = mapped_column(Integer)  # option value of the protocol's first question
    q2: Mapped[int] = mapped_column(Integer)  # option value of the second
    response_time_s: Mapped[float | None] = mapped_column(Double)  # [s] from showing the questions
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    trial: Mapped[Trial] = relationship(back_populates="response")


class Event(Base):
    __tablename__ = "events"
    __table_args__ = (Index(None, "participant_id", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"))
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trials.id"))
    kind: Mapped[str] = mapped_column(String(32))
    detail: Mapped[str] = mapped_column(Text, default="")
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class ClientMeasurement(Base):
    """The page's own measurements of one trial (docs/protocol.md, "Client measurements")."""

    __tablename__ = "client_measurements"

    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), primary_key=True)
    received_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    user_agent: Mapped[str] = mapped_column(String(512))
    viewport_w: Mapped[int] = mapped_column(Integer)  # [CSS px]
    viewport_h: Mapped[int] = mapped_column(Integer)
    device_pixel_ratio: Mapped[float] = mapped_column(Double)
    tz_offset_min: Mapped[int] = mapped_column(Integer)  # [min] UTC minus local time (JavaScript's sign)
    keyboard_used: Mapped[bool] = mapped_column(Boolean)  # an arrow key was pressed in the drive
    touch_only: Mapped[bool] = mapped_column(Boolean)  # the device has a touch screen and no fine pointer
    frames: Mapped[int] = mapped_column(Integer)  # animation frames drawn
    fps_median: Mapped[float | None] = mapped_column(Double)  # [1/s]
    fps_p5: Mapped[float | None] = mapped_column(Double)  # [1/s] 5th percentile
    frame_gaps: Mapped[int] = mapped_column(Integer)  # frame intervals over 100 ms
    max_frame_gap_ms: Mapped[float | None] = mapped_column(Double)  # [ms]
    rtt_median_ms: Mapped[float | None] = mapped_column(Double)  # [ms] ping/pong over the driving socket
    rtt_max_ms: Mapped[float | None] = mapped_column(Double)
    rtt_samples: Mapped[int] = mapped_column(Integer)
    blur_count: Mapped[int] = mapped_column(Integer)  # times the window lost focus
    blur_s: Mapped[float] = mapped_column(Double)  # [s] out of focus during the drive
    hidden_s: Mapped[float] = mapped_column(Double)  # [s] the page hidden during the drive
    focus_events: Mapped[str] = mapped_column(Text, default="[]")  # JSON [{"kind", "t_s"}], at most 200
    glances: Mapped[int | None] = mapped_column(Integer)  # looks over the shoulder (first-person glance keys)
    glance_s: Mapped[float | None] = mapped_column(Double)  # [s] spent looking over the shoulder
    # the raw input log's clock and frames (migration 0015; server/db/inputlog.py); NULL before it
    time_origin_ms: Mapped[float | None] = mapped_column(Double)  # [Unix ms] the page's performance.timeOrigin
    clock_offset_ms: Mapped[float | None] = mapped_column(Double)  # [ms] server clock - page clock, at min rtt
    clock_rtt_ms: Mapped[float | None] = mapped_column(Double)  # [ms] round trip of that sample
    clock_samples: Mapped[int | None] = mapped_column(Integer)  # ping/pong samples it was chosen from
    frame_hist: Mapped[str | None] = mapped_column(Text)  # JSON [[bin_ms, count], ...], 1 ms bins


class KeyEvent(Base):
    """One key down or up on the participant's page (or the session bot's), as the server received it
    (docs/protocol.md, "keys"; migration 0015). Stored when the drive ends or its socket drops."""

    __tablename__ = "key_events"

    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)  # 0, 1, ... in the order received
    key: Mapped[str] = mapped_column(String(8))  # up / down / left / right
    down: Mapped[bool] = mapped_column(Boolean)  # True: pressed, False: released
    client_t_ms: Mapped[float] = mapped_column(Double)  # [ms] the page's performance.now() timestamp
    time_origin_ms: Mapped[float] = mapped_column(Double)  # [Unix ms] the page's performance.timeOrigin
    received_at_s: Mapped[float] = mapped_column(Double)  # [Unix s] the server's clock on arrival
    server_tick: Mapped[int | None] = mapped_column(Integer)  # the last tick relayed to the page by then
    tick_sent_at_s: Mapped[float | None] = mapped_column(Double)  # [Unix s] when that tick's frame was made
    drive_state: Mapped[str] = mapped_column(String(16))  # countdown / running / paused at arrival


class Deletion(Base):
    """One deletion of a participant's data. Append-only: no route changes it, triggers refuse it."""

    __tablename__ = "deletions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id"), index=True)
    participant_public_id: Mapped[str] = mapped_column(String(32))
    kind: Mapped[str] = mapped_column(String(16))  # withdrawal (by the participant) / experimenter
    actor: Mapped[str] = mapped_column(String(100))  # the admin's user name, or "participant"
    reason: Mapped[str] = mapped_column(Text, default="")
    trials_deleted: Mapped[int] = mapped_column(Integer, default=0)


class Admin(Base):
    __tablename__ = "admins"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(100), unique=True)
    password_hash: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class AdminSession(Base):
    """A logged-in admin session: the cookie names it; logout deletes the row (server-side, issue 13)."""

    __tablename__ = "admin_sessions"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)  # random; carried in the signed cookie
    admin_id: Mapped[int] = mapped_column(ForeignKey("admins.id"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


def heartbeat_fresh(expiry_s: float):
    """``Node.heartbeat_at`` younger than ``expiry_s``, by the database's clock: the stamps are the
    database's too (`func.now()`), so the nodes' own clocks never enter the comparison."""
    return Node.heartbeat_at >= func.now() - timedelta(seconds=expiry_s)


class Node(Base):
    """A `merge-study serve` process on the database, alive while ``heartbeat_at`` is recent
    (server/runtime/nodes.py): its open trials are recovered by another node once it has expired.
    Stamped with the database's clock (`heartbeat_fresh`)."""

    __tablename__ = "nodes"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    heartbeat_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class LoginAttempt(Base):
    """An admin login attempt counted against a key (``user:NAME``, ``ip:ADDR``), shared by all nodes
    (PostgreSQL; one SQLite node counts in memory). Deleted when it leaves the window or succeeds."""

    __tablename__ = "login_attempts"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key: Mapped[str] = mapped_column(String(200), index=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class LiveSession(Base):
    """A trial running now on some node (PostgreSQL): what ``/api/admin/live`` lists for the other
    nodes' drives, refreshed by the running node's heartbeat, deleted at the trial's end."""

    __tablename__ = "live_sessions"

    participant_id: Mapped[int] = mapped_column(ForeignKey("participants.id"), primary_key=True)
    node_id: Mapped[str] = mapped_column(String(64), index=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id"))
    public_id: Mapped[str] = mapped_column(String(32))
    state: Mapped[str] = mapped_column(String(16))
    connected: Mapped[bool] = mapped_column(Boolean)
    spectators: Mapped[int] = mapped_column(Integer, default=0)
    tick: Mapped[int | None] = mapped_column(Integer)
    t_s: Mapped[float | None] = mapped_column(Double)
    lateness_last_ms: Mapped[float | None] = mapped_column(Double)
    lateness_mean_ms: Mapped[float | None] = mapped_column(Double)
    lateness_max_ms: Mapped[float | None] = mapped_column(Double)
    lateness_samples: Mapped[int] = mapped_column(Integer, default=0)
    # of those samples, the ticks that started a whole tick or more late (migration 0011)
    lateness_missed: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    store_backlog: Mapped[int] = mapped_column(Integer, default=0, server_default="0")  # ticks not stored yet
    started_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
