"""Every message of docs/protocol.md as a pydantic model (requests, replies, socket messages).

Request models (`StrictIn`, server/api/guards.py) forbid unknown fields so a misspelt field is an
error, not silently ignored, and are strict: a bool is ``true``/``false``, an int a JSON integer, a
string a JSON string (``{"agree": 0}`` is 422, never a declined consent); no text holds a control
character.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, Field, field_validator, model_validator

from server.api.guards import StrictIn

INT32_MAX = 2**31 - 1  # every integer a request carries fits the database's 32-bit columns (issue 13)


class _In(StrictIn):
    pass


# --- HTTP: participant flow ---------------------------------------------------------------------

class ConsentIn(_In):
    agree: bool


class DemographicsIn(_In):
    gender: str = Field(max_length=32)
    age: int = Field(ge=-INT32_MAX, le=INT32_MAX)  # the protocol's own range is checked by the flow
    driving_licence: bool


class InstructionsIn(_In):
    pass


class AnswersIn(_In):
    trial_index: int = Field(ge=0, le=INT32_MAX)
    q1: int = Field(ge=-INT32_MAX, le=INT32_MAX)  # the question's own options are checked by the flow
    q2: int = Field(ge=-INT32_MAX, le=INT32_MAX)
    response_time_s: float | None = Field(default=None, ge=0, le=86400)


class WithdrawIn(_In):
    # the confirm page's button: a withdrawal is never a side effect of another request; JSON true only
    # (a Literal[True] would take 1: a literal's check compares values)
    confirm: bool = Field(json_schema_extra={"const": True})

    @field_validator("confirm")
    @classmethod
    def _confirmed(cls, value: bool) -> bool:
        if value is not True:
            raise ValueError("a withdrawal needs confirm: true")
        return value


class FocusEventIn(_In):
    kind: Literal["blur", "focus", "hidden", "visible"]
    t_s: float = Field(ge=0, le=86400)  # [s] from the start of the drive's page


class ClockPingIn(_In):
    """One ping/pong round trip of the driving socket, for the clock offset (server/db/inputlog.py)."""

    sent_ms: float = Field(ge=0, le=1e10)  # the page's performance.now() at the ping [ms]
    server_time: float = Field(ge=0, le=1e11)  # the pong's server_time [Unix s, server clock]
    received_ms: float = Field(ge=0, le=1e10)  # performance.now() at the pong [ms]


class ClientMeasurementsIn(_In):
    """What the page measured during one drive (docs/protocol.md, "Client measurements"); bounded."""

    user_agent: str = Field(max_length=512)
    viewport_w: int = Field(ge=0, le=100_000)  # [CSS px] window.innerWidth
    viewport_h: int = Field(ge=0, le=100_000)
    device_pixel_ratio: float = Field(gt=0, le=20)
    tz_offset_min: int = Field(ge=-1440, le=1440)  # Date.getTimezoneOffset(): UTC minus local [min]
    keyboard_used: bool
    touch_only: bool
    frames: int = Field(ge=0, le=10_000_000)
    fps_median: float | None = Field(default=None, ge=0, le=1000)
    fps_p5: float | None = Field(default=None, ge=0, le=1000)
    frame_gaps: int = Field(ge=0, le=10_000_000)  # frame intervals over 100 ms
    max_frame_gap_ms: float | None = Field(default=None, ge=0, le=86_400_000)
    rtt_median_ms: float | None = Field(default=None, ge=0, le=600_000)
    rtt_max_ms: float | None = Field(default=None, ge=0, le=600_000)
    rtt_samples: int = Field(ge=0, le=100_000)
    blur_count: int = Field(ge=0, le=100_000)
    blur_s: float = Field(ge=0, le=86400)
    hidden_s: float = Field(ge=0, le=86400)
    focus_events: list[FocusEventIn] = Field(default_factory=list, max_length=200)
    glances: int | None = Field(default=None, ge=0, le=100_000)  # looks over the shoulder (glance keys)
    glance_s: float | None = Field(default=None, ge=0, le=86400)  # [s] spent looking over the shoulder
    # the raw input log (issue 27; server/db/inputlog.py); absent from pages older than it
    time_origin_ms: float | None = Field(default=None, ge=0, le=1e14)  # performance.timeOrigin [Unix ms]
    clock_pings: list[ClockPingIn] = Field(default_factory=list, max_length=30)
    frame_hist: list[Annotated[list[Annotated[int, Field(ge=0, le=INT32_MAX)]], Field(min_length=2, max_length=2)]] = \
        Field(default_factory=list, max_length=1001)  # [[bin_ms, count], ...]

    @field_validator("frame_hist")
    @classmethod
    def _histogram(cls, value: list[list[int]]) -> list[list[int]]:
        from server.db.inputlog import frame_histogram

        return frame_histogram(value)


class ClientStoredOut(BaseModel):
    trial_index: int
    stored: bool


class OptionOut(BaseModel):
    value: int
    label: str


class QuestionOut(BaseModel):
    id: str
    text: str
    help: str
    options: list[OptionOut]


class GenderOut(BaseModel):
    value: str
    label: str


class DemographicsOptions(BaseModel):
    genders: list[GenderOut]
    age_min: int
    age_max: int


class CompletionOut(BaseModel):
    code: str | None
    url: str | None


class ParticipantState(BaseModel):
    step: Literal["consent", "demographics", "instructions", "trial", "questions", "debrief", "declined",
                  "screened_out", "withdrawn", "removed"]
    trial_index: int
    trials_total: int
    practice: bool
    analysed_done: int
    analysed_total: int
    views: list[Literal["top-down", "first-person", "vr"]] = ["top-down"]
    view: Literal["top-down", "first-person", "vr"] | None = None
    text_html: str | None = None
    questions: list[QuestionOut] | None = None
    demographics: DemographicsOptions | None = None
    completion: CompletionOut | None = None
    preview: PreviewOut | None = None
    on_withdraw: Literal["delete", "flag"] = Field(
        "delete", description="what withdrawing does to the participant's data (the protocol's rights.on_withdraw)")
    language: str = Field("en", description="the participant's language (a BCP 47 tag of the protocol's "
                          "[languages]): the pages' words from GET /api/i18n/{language}, the texts in it")
    pair_route: str | None = Field(None, description="the current trial has a human partner: the study's pair "
                                   "route, which the page adds to the driving socket (?pair=) so a proxy in front "
                                   "of several nodes sends the study's waiting participants to one node's lobby")


class ErrorDetail(BaseModel):
    code: str
    message: str
    step: str | None = None


class ErrorOut(BaseModel):
    detail: ErrorDetail


# --- WebSocket: page -> server ------------------------------------------------------------------

class KeyEventIn(_In):
    """One key going down or up on the page (its KeyboardEvent's timeStamp, performance.now()-based)."""

    key: Literal["up", "down", "left", "right"]
    down: bool
    t_ms: float = Field(ge=0, le=1e10)  # [ms] since the page's performance.timeOrigin


class KeysMsg(_In):
    """Strict: the keys are JSON booleans, not strings or numbers that happen to coerce."""

    type: Literal["keys"]
    up: bool = False
    down: bool = False
    left: bool = False
    right: bool = False
    seq: int | None = Field(default=None, ge=0, le=INT32_MAX)
    # the raw input log (issue 27): the key events that made this held set, with the page's clock;
    # optional, so pages and bots from before it still drive
    events: list[KeyEventIn] = Field(default_factory=list, max_length=16)
    time_origin_ms: float | None = Field(default=None, ge=0, le=1e14)  # performance.timeOrigin [Unix ms]

    @model_validator(mode="after")
    def _events_agree(self) -> KeysMsg:
        if not self.events:
            return self
        if self.time_origin_ms is None:
            raise ValueError("events need time_origin_ms")
        last: dict[str, bool] = {}
        for i, e in enumerate(self.events):
            if i and e.t_ms < self.events[i - 1].t_ms:
                raise ValueError(f"events[{i}].t_ms is before the event before it")
            last[e.key] = e.down
        for key, down in last.items():
            if getattr(self, key) != down:
                raise ValueError(f"events: the last {key} event says {'down' if down else 'up'}, "
                                 f"the held keys say otherwise")
        return self


class PingMsg(_In):
    """The page's round-trip probe: the server answers `pong` with the same id at once."""

    type: Literal["ping"]
    id: int = Field(ge=0, le=INT32_MAX)


class PedalIn(_In):
    """Where a pedal (faster or slower) is read: a button's analogue value or an axis (from its rest value)."""

    source: Literal["button", "axis"]
    index: int = Field(ge=0, le=63)
    rest: Literal[-1, 0, 1] = 0  # an axis's value at rest (wheels' pedals often rest at +1 or -1)


class GamepadMappingIn(_In):
    """How the page turns a gamepad into keys (web/participant/gamepad.js; issue 28)."""

    id: str = Field(max_length=120)  # the Gamepad API's `id`, its first 120 characters (names the device)
    gamepad_mapping: str = Field(max_length=32)  # the Gamepad API's `mapping`: "standard" or ""
    kind: Literal["triggers", "pedal-axes"]
    steer_axis: int = Field(ge=0, le=63)
    steer_invert: bool
    faster: PedalIn
    slower: PedalIn
    engage: float = Field(ge=0, le=1)  # |axis| at which a lane change starts
    release: float = Field(ge=0, le=1)  # |axis| below which it lets go (hysteresis)
    dead_zone: float = Field(ge=0, le=1)
    pedal_engage: float = Field(ge=0, le=1)
    pedal_release: float = Field(ge=0, le=1)
    pedal_dead_zone: float = Field(ge=0, le=1)

    @model_validator(mode="after")
    def _ordered(self) -> GamepadMappingIn:
        if not self.dead_zone <= self.release <= self.engage:
            raise ValueError("needs dead_zone <= release <= engage")
        if not self.pedal_dead_zone <= self.pedal_release <= self.pedal_engage:
            raise ValueError("needs pedal_dead_zone <= pedal_release <= pedal_engage")
        return self


class InputMsg(_In):
    """The input device this trial is driven with: `gamepad` once a gamepad pressed a key of the drive,
    else `keyboard`; `mapping` the gamepad's (null: none connected)."""

    type: Literal["input"]
    device: Literal["keyboard", "gamepad"]
    mapping: GamepadMappingIn | None = None

    @model_validator(mode="after")
    def _gamepad_has_mapping(self) -> InputMsg:
        if self.device == "gamepad" and self.mapping is None:
            raise ValueError("a gamepad needs its mapping")
        return self


# --- WebSocket: server -> page (documented shapes; built as dicts on the hot path) -------------

class RoadInfo(BaseModel):
    length_m: float
    lanes: int
    lane_width_m: float


class CarInfo(BaseModel):
    length_m: float
    width_m: float


class AgentInfo(BaseModel):
    colour: str
    goal_lane: int


class HelloMsg(BaseModel):
    type: Literal["hello"]
    trial_index: int
    practice: bool
    trials_total: int
    resumed: bool
    road: RoadInfo
    car: CarInfo
    human: AgentInfo
    robot: AgentInfo
    tick_s: float
    view: Literal["top-down", "first-person", "vr"]


class CarFrame(BaseModel):
    y: float
    x: float
    v: float
    lane: int | None


class FrameMsg(BaseModel):
    type: Literal["frame"]
    tick: int
    t: float
    human: CarFrame | None
    robot: CarFrame | None
    robot_signal: Literal["left", "right"] | None
    distance_to_end_m: float
    sent_at: float


class CountdownMsg(BaseModel):
    type: Literal["countdown"]
    seconds: int


class PausedMsg(BaseModel):
    type: Literal["paused"]
    reason: str
    grace_s: float


class TrialEndMsg(BaseModel):
    type: Literal["trial_end"]
    outcome: Literal["completed", "collision", "timeout"]
    next_step: str | None


class PongMsg(BaseModel):
    type: Literal["pong"]
    id: int
    server_time: float  # [Unix s] the server's clock when it answered (the page's clock offset)


class ErrorMsg(BaseModel):
    type: Literal["error"]
    code: str
    message: str


class PreviewFrame(BaseModel):
    type: Literal["frame"]
    tick: int
    t: float
    human: CarFrame
    robot: CarFrame
    robot_signal: Literal["left", "right"] | None
    distance_to_end_m: float


class PreviewOut(BaseModel):
    """The instructions' pictures: the renderer's part of `hello` and one frame to draw."""

    road: RoadInfo
    car: CarInfo
    human: AgentInfo
    robot: AgentInfo
    view_options: dict = Field(default_factory=dict, description="as hello's view_options: the first-person "
                               "view's settings ([view.first_person]) and [view] sound")
    frame: PreviewFrame


SERVER_MESSAGES = {"hello": HelloMsg, "frame": FrameMsg, "countdown": CountdownMsg, "paused": PausedMsg,
                   "trial_end": TrialEndMsg, "error": ErrorMsg, "pong": PongMsg}

ParticipantState.model_rebuild()  # its `preview` is defined below it, beside the socket shapes it reuses
