"""The session bot: one simulated participant playing a whole session through the public HTTP and
WebSocket protocol (docs/protocol.md), as the participant page does, and nothing else.

It joins through a study-wide link (`GET /join/{link}?label=bot:MODEL&simulated=1` -> 303 to `/p/{token}`,
flagged simulated so the analysis leaves it out unless asked) or
uses a participant token, then follows the state the server holds: consent (agrees), demographics
(response model), instructions, and at every `trial` step opens `WS /ws/p/{token}`. From `hello`
(goal lanes, road, car size, tick) and each `frame` it rebuilds the driver's `Observation` (its own
car is `human`), runs the driver model on every new frame and sends a `keys` message only when the
held set changes (accelerate -> up, decelerate -> down, left -> left, right -> right, stay -> none),
re-sending the held keys after every `hello` as the page does. `trial_end` and close 1000 end the
drive; the bot then fetches the state and answers the questions with the response model
(server/bots/response.py) from the frames it saw. Like the page it pings after every `hello` and
every 2 s (the server answers `pong` at once), so a socket is silent only when it is dead, not while a
loaded server stores the end of a trial (no frames then, for seconds). An unexpected close or a silent
socket (5 s; no limit while `paused`) is retried with the page's back-off (0.5, 1, 2, 4, 5 s), and so are HTTP
network errors and 5xx replies; a bot gives up after 12 failures in a row, where a person would keep
trying. Close 4000 (replaced by another connection) and 4404 (unknown participant) stop it.

At a human-partner trial (issue 29) the server holds the socket in its lobby, sending `lobby` every second
(which keeps the silence timeout away), until another participant arrives (the `hello` says
`"partner": "human"`) or the lobby's timeout passes (`partner`, kind robot: the drive is with the robot). A
bot paired second drives the drive's "robot" car: the server mirrors its hello and frames (its car is
`human`), so it drives as in any trial. `partner_left` (the partner left: the robot drives their car, or
the drive ends aborted) is recorded in the trial's log.

A participant who left the study (step `withdrawn`: they withdrew, or `removed`: the experimenter
deleted their data) ends the bot's session where it is, as an end of the study and not an error: the
drive running then is closed with 4411 and stored aborted by the server, the bot fetches the state and
returns its result with that step (`BotResult.left`); the other bots go on.

The driver models need the task model's dynamics, which `hello` does not carry: the bot takes them
from its own protocol file (default: the paper's) with the geometry and tick of `hello`.

The server samples the held keys at each tick, so keys decided on frame k drive tick k+1 (or, when
they arrive late, k+2): the delay of a real keyboard, on top of the model's reaction delay.

The raw input log (issue 27) as the page sends it: every `keys` message carries its key events,
stamped on the bot's monotonic clock (ms since it started, its "time origin" the wall time then), and
after every drive that ended the bot posts its client measurements (`/trials/{index}/client`: user
agent `merge-study-bot/...`, no frames drawn, the ping/pong round trips for the clock offset), so
client.csv and keyevents.csv hold bots' rows too (flagged by the participant's `simulated`).
"""

from __future__ import annotations

import asyncio
import json
import random
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from urllib.parse import urlencode, urlsplit

import httpx
import numpy as np
import websockets

from server.bots.drivers import HumanDriver
from server.bots.keys import keys_for
from server.bots.response import Answers, ResponseModel, TrackPoint, demographics
from server.bots.virtual import HumanSpec
from server.db.inputlog import MAX_CLOCK_SAMPLES, key_events_between
from server.runtime.keys import KEY_NAMES
from server.runtime.lobby import LOBBY_EVERY_S
from server.sim.model import CarState, TaskModel
from server.sim.trial import Observation
from study_protocol.schema import Protocol, Question

RECONNECT_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 5.0)  # the page's back-off, jittered as the page does (`jitter`)
HTTP_RETRY_DELAYS_S = (0.5, 1.0, 2.0, 4.0, 5.0)
REQUEST_TIMEOUT_S = 15.0
CONNECT_TIMEOUT_S = 8.0  # no hello this long after opening: try again
SILENCE_TIMEOUT_S = 5.0  # no message this long on an open socket (not paused): treat it as dead
PING_EVERY_S = 2.0  # the page's ping (web/participant/measure.js, PING_EVERY_MS): the server answers `pong`
# at once, so a live server is never silent for SILENCE_TIMEOUT_S, even while it stores a trial's end
def jitter(delay_s: float) -> float:
    """A retry delay drawn from [d/2, 3d/2) (web/common/backoff.js): bots that lost the same server
    come back spread out, not in lockstep. Not from the bot's seeded generator: the timing of a retry
    must not shift the simulated driver's draws."""
    return delay_s * (0.5 + random.random())


MAX_FAILURES = 12  # failed attempts in a row before the bot gives up
PAUSED_SLACK_S = 15.0  # waiting while paused: the grace period plus this

CLOSE_TRIAL_OVER, CLOSE_REPLACED, CLOSE_UNKNOWN, CLOSE_NOT_DRIVING, CLOSE_FINISHED = 1000, 4000, 4404, 4409, 4410
CLOSE_WITHDRAWN = 4411

# where a session ends: the debrief, declined consent, screened out after the demographics, or the
# participant left the study (withdrew, or their data were deleted: LEFT_STEPS)
LEFT_STEPS = ("withdrawn", "removed")
FINAL_STEPS = ("debrief", "declined", "screened_out", *LEFT_STEPS)


class BotError(RuntimeError):
    """The session could not be played (the message says where it stopped)."""


class ApiError(Exception):
    def __init__(self, status: int, code: str | None, message: str, step: str | None = None):
        super().__init__(f"HTTP {status} {code}: {message}")
        self.status, self.code, self.step = status, code, step


@dataclass
class TrialLog:
    index: int
    practice: bool
    outcome: str | None = None  # from trial_end; "aborted" when the server moved on without one
    frames: int = 0
    keys_sent: int = 0
    connections: int = 0
    answers: Answers | None = None
    # human partners (issue 29): "human" (paired: the hello said so), "robot" (fell back after the lobby's
    # timeout), None (a robot trial); the last wait the lobby reported [s]; what followed a partner's leaving
    partner: str | None = None
    lobby_s: float | None = None
    partner_left: str | None = None


@dataclass
class BotResult:
    token: str
    # where the session ended: debrief (or declined, or screened_out by the protocol's eligibility, or
    # withdrawn / removed: the participant left the study while the bot played it)
    step: str
    completion_code: str | None
    trials: list[TrialLog] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def left(self) -> bool:
        """The participant left the study (withdrew, or their data were deleted) before its end."""
        return self.step in LEFT_STEPS

    def as_dict(self) -> dict:
        return {"token": self.token, "step": self.step, "completion_code": self.completion_code,
                "seconds": round(self.seconds, 1), "trials": [asdict(t) for t in self.trials]}


def split_url(url: str) -> tuple[str, str | None, str | None]:
    """(server base URL, study link, token) of a base URL, a /join/{link} URL or a /p/{token} URL."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise BotError(f"--url {url!r} is not an http(s) URL")
    base = f"{parts.scheme}://{parts.netloc}"
    segments = [s for s in parts.path.split("/") if s]
    if len(segments) == 2 and segments[0] == "join":
        return base, segments[1], None
    if len(segments) == 2 and segments[0] == "p":
        return base, None, segments[1]
    return base, None, None


def _page_text(r: httpx.Response) -> str:
    """A non-JSON error reply in one line: an HTML page's title and message, else its first 200 characters."""
    import html
    import re

    text = r.text
    if "html" in r.headers.get("content-type", ""):
        title = re.search(r"<title>(.*?)</title>", text, re.S)
        body = re.search(r"<body[^>]*>(.*)</body>", text, re.S)
        words = re.sub(r"<[^>]+>", " ", body.group(1)) if body else ""
        text = " ".join(html.unescape(words).split()) or (html.unescape(title.group(1)) if title else "")
    return " ".join(text.split())[:200]


def _car(d: dict | None) -> CarState | None:
    return None if d is None else CarState(float(d["y"]), float(d["x"]), float(d["v"]))


def _sub_seed(*words: int) -> int:
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


@dataclass
class _Drive:
    """The trial being driven: its hello, the driver and what has been seen."""

    log: TrialLog
    hello: dict
    driver: HumanDriver
    track: list[TrackPoint] = field(default_factory=list)
    last_tick: int = -1


class SessionBot:
    def __init__(self, base_url: str, *, human: HumanSpec, token: str | None = None, study_link: str | None = None,
                 seed: int = 0, label: str | None = None, protocol: Protocol | None = None,
                 response: ResponseModel | None = None, log: Callable[[str], None] | None = None):
        if (token is None) == (study_link is None):
            raise BotError("give exactly one of a participant token and a study link")
        from study_protocol import load_protocol

        self.base = base_url.rstrip("/")
        self.ws_base = "ws" + self.base[len("http"):]
        self.human = human
        self.token = token
        self.study_link = study_link
        self.seed = int(seed)
        self.label = label or f"bot:{human.model}"
        self.protocol = protocol or load_protocol()
        human.make(self.protocol)  # refuse bad parameters before joining
        self.response = response or ResponseModel()
        self._log = log or (lambda line: None)
        self._http: httpx.AsyncClient | None = None
        self._drive: _Drive | None = None
        self._drivers: dict[tuple, HumanDriver] = {}
        self._held = dict.fromkeys(KEY_NAMES, False)
        self._seq = 0
        self._ping_id = 0
        # the input log's clock: ms on the monotonic clock since this origin (Unix ms then)
        self._clock0 = time.monotonic()
        self._time_origin_ms = time.time() * 1000.0
        self._pings: dict[int, float] = {}  # ping id -> its sent time [ms on the bot's clock]
        self._clock_pings: list[dict] = []  # this drive's round trips (ClockPingIn)
        self._key_events = 0  # key events sent in this drive
        self._trials: dict[int, TrialLog] = {}
        self._lobby: float | None = None  # the last wait the lobby reported on this connection [s]
        self._fell_back = False  # the lobby's timeout passed: this drive is with the robot
        self._tracks: dict[int, tuple[dict, list[TrackPoint]]] = {}

    # --- HTTP ---------------------------------------------------------------------------------
    async def _request(self, method: str, path: str, body: dict | None = None,
                       follow_redirects: bool = True) -> httpx.Response:
        """One request, retried on network errors and 5xx as the page does; 4xx raise ApiError."""
        assert self._http is not None
        for attempt in range(MAX_FAILURES):
            try:
                r = await self._http.request(method, path, json=body, follow_redirects=follow_redirects)
            except httpx.HTTPError as exc:
                problem = f"{type(exc).__name__}: {exc}"
            else:
                if r.status_code < 400 or r.status_code in (301, 302, 303, 307, 308):
                    return r
                if r.status_code < 500:
                    detail = {}
                    try:
                        detail = r.json().get("detail") or {}
                    except ValueError:
                        pass
                    if not isinstance(detail, dict):
                        detail = {"message": str(detail)}
                    raise ApiError(r.status_code, detail.get("code"), detail.get("message") or _page_text(r),
                                   detail.get("step"))
                problem = f"HTTP {r.status_code}"
            self._log(f"{method} {path}: {problem}; retrying")
            await asyncio.sleep(jitter(HTTP_RETRY_DELAYS_S[min(attempt, len(HTTP_RETRY_DELAYS_S) - 1)]))
        raise BotError(f"{method} {path} failed {MAX_FAILURES} times in a row")

    async def _api(self, method: str, action: str, body: dict | None = None) -> dict:
        return (await self._request(method, f"/api/p/{self.token}/{action}", body)).json()

    async def _join(self) -> str:
        try:
            params = {"label": self.label, "simulated": "1"}
            if self.human.alpha is not None:  # the collaborative model's own selfishness, recorded with it
                params["human_alpha"] = repr(self.human.alpha)
            query = urlencode(params)
            r = await self._request("GET", f"/join/{self.study_link}?{query}", None, follow_redirects=False)
        except ApiError as exc:
            raise BotError(f"joining the study failed: {exc}") from None
        location = r.headers.get("location", "")
        if r.status_code != 303 or "/p/" not in location:
            raise BotError(f"joining the study answered {r.status_code} {location!r}, not 303 to /p/{{token}}")
        return location.rsplit("/p/", 1)[1].split("?")[0]

    # --- the session --------------------------------------------------------------------------
    async def run(self) -> BotResult:
        start = time.monotonic()
        person = np.random.default_rng(_sub_seed(self.seed, 0))
        async with httpx.AsyncClient(base_url=self.base, timeout=REQUEST_TIMEOUT_S) as http:
            self._http = http
            if self.token is None:
                self.token = await self._join()
            state = await self._api("GET", "state")
            seen: dict[tuple, int] = {}
            while state["step"] not in FINAL_STEPS:
                where = (state["step"], state["trial_index"])
                seen[where] = seen.get(where, 0) + 1
                if seen[where] > MAX_FAILURES:
                    raise BotError(f"stuck at step {where[0]!r} of trial {where[1]}")
                try:
                    state = await self._step(state, person)
                except ApiError as exc:
                    if exc.status in (409, 410):  # the server holds another step: follow it
                        self._log(f"{exc}; fetching the state")
                        state = await self._api("GET", "state")
                    else:
                        raise BotError(f"the server refused the bot at step {state['step']!r}: {exc}") from None
        completion = (state.get("completion") or {}).get("code")
        return BotResult(token=self.token, step=state["step"], completion_code=completion,
                         trials=[self._trials[i] for i in sorted(self._trials)], seconds=time.monotonic() - start)

    async def _step(self, state: dict, person: np.random.Generator) -> dict:
        step = state["step"]
        if step == "consent":
            return await self._api("POST", "consent", {"agree": True})
        if step == "demographics":
            opts = state["demographics"]
            body = demographics(person, [g["value"] for g in opts["genders"]], opts["age_min"], opts["age_max"])
            return await self._api("POST", "demographics", body)
        if step == "instructions":
            return await self._api("POST", "instructions", {})
        if step == "trial":
            self._clock_pings, self._key_events = [], 0
            await self._drive_trial(state)
            await self._post_client(state["trial_index"])
            return await self._api("GET", "state")
        if step == "questions":
            answers = self._answers(state)
            return await self._api("POST", "answers", {"trial_index": state["trial_index"], "q1": answers.q1,
                                                       "q2": answers.q2, "response_time_s": answers.response_time_s})
        raise BotError(f"unknown step {step!r}")

    def _answers(self, state: dict) -> Answers:
        index = state["trial_index"]
        questions = [Question.model_validate(q) for q in state["questions"]]
        rng = np.random.default_rng(_sub_seed(self.seed, index + 1, 2))
        log = self._trials.setdefault(index, TrialLog(index=index, practice=state["practice"]))
        if index not in self._tracks:  # not driven by this bot (started at the questions): no opinion
            mid = [q.options[len(q.options) // 2].value for q in questions]
            log.answers = Answers(mid[0], mid[1], self.response.response_time_min_s)
            return log.answers
        hello, track = self._tracks[index]
        log.answers = self.response.answer(self._model(hello), questions, track, hello["human"]["goal_lane"],
                                           hello["robot"]["goal_lane"], log.outcome == "collision", rng)
        self._log(f"trial {index}: {log.outcome}, answers q1={log.answers.q1} q2={log.answers.q2}")
        return log.answers

    # --- driving ------------------------------------------------------------------------------
    def _protocol_for(self, hello: dict) -> Protocol:
        """The bot's protocol with the geometry and tick the server announced."""
        p = self.protocol
        return p.model_copy(update={
            "road": p.road.model_copy(update={"lanes": int(hello["road"]["lanes"]),
                                              "lane_width_m": float(hello["road"]["lane_width_m"])}),
            "car": p.car.model_copy(update={"length_m": float(hello["car"]["length_m"]),
                                            "width_m": float(hello["car"]["width_m"])}),
            "dynamics": p.dynamics.model_copy(update={"dt_s": float(hello["tick_s"])}),
        })

    def _model(self, hello: dict) -> TaskModel:
        return TaskModel.from_protocol(self._protocol_for(hello))

    def _driver(self, hello: dict) -> HumanDriver:
        key = (hello["road"]["lanes"], hello["road"]["lane_width_m"], hello["car"]["length_m"],
               hello["car"]["width_m"], hello["tick_s"])
        if key not in self._drivers:
            self._drivers[key] = self.human.make(self._protocol_for(hello))
        return self._drivers[key]

    def _on_hello(self, hello: dict) -> None:
        index = hello["trial_index"]
        if self._drive is None or self._drive.log.index != index:
            if self._drive is not None and self._drive.log.outcome is None:
                self._drive.log.outcome = "aborted"  # the server moved on without an end
            driver = self._driver(hello)
            driver.reset(_sub_seed(self.seed, index + 1, 1))
            log = self._trials.setdefault(index, TrialLog(index=index, practice=hello["practice"]))
            self._drive = _Drive(log=log, hello=hello, driver=driver)
            self._tracks[index] = (hello, self._drive.track)
        self._drive.log.connections += 1

    def _on_frame(self, frame: dict) -> dict[str, bool] | None:
        """The keys to hold after this frame (None: a frame already seen, after a resume)."""
        d = self._drive
        if d is None or frame["tick"] <= d.last_tick:
            return None
        d.last_tick = frame["tick"]
        d.log.frames += 1
        me, other = _car(frame["human"]), _car(frame["robot"])
        d.track.append(TrackPoint(float(frame["t"]), me, other))
        if me is None:
            return keys_for(None)
        obs = Observation(t=float(frame["t"]), me=me, other=other, my_goal=int(d.hello["human"]["goal_lane"]),
                          other_goal=int(d.hello["robot"]["goal_lane"]),
                          road_length_m=float(d.hello["road"]["length_m"]))
        return keys_for(d.driver.act(obs).action)

    async def _send_keys(self, ws, held: dict[str, bool]) -> None:
        """Send the held keys. On a connection the server has closed already this sends nothing and
        returns: the messages the server sent before its close (the last frames, `trial_end`) may still
        wait to be read, and the receiving loop reads them before it sees the close. (A bot that lags
        behind its frames on a loaded machine decides keys on frame k after the server has sent
        `trial_end` and closed; raising here lost that `trial_end` and the trial's outcome.)"""
        events = key_events_between(self._held, held, self._now_ms())
        self._held = dict(held)
        self._seq += 1
        message = {"type": "keys", **self._held, "seq": self._seq}
        if events:
            message.update(events=events, time_origin_ms=self._time_origin_ms)
            self._key_events += len(events)
        try:
            await ws.send(json.dumps(message))
        except websockets.ConnectionClosed:
            return
        if self._drive is not None:
            self._drive.log.keys_sent += 1

    async def _ping(self, ws) -> None:
        """Ping now and every PING_EVERY_S until the connection ends, as the page does after a hello."""
        try:
            while True:
                self._ping_id = self._ping_id % (2**31 - 1) + 1  # the id is an int32
                self._pings[self._ping_id] = self._now_ms()
                if len(self._pings) > 20:  # lost answers
                    self._pings.pop(next(iter(self._pings)))
                await ws.send(json.dumps({"type": "ping", "id": self._ping_id}))
                await asyncio.sleep(PING_EVERY_S)
        except (websockets.ConnectionClosed, OSError):
            return  # the connection's loop sees the close

    def _now_ms(self) -> float:
        return (time.monotonic() - self._clock0) * 1000.0

    def _on_pong(self, msg: dict) -> None:
        sent = self._pings.pop(msg.get("id"), None)
        server_time = msg.get("server_time")
        if sent is not None and isinstance(server_time, int | float):
            self._clock_pings.append({"sent_ms": sent, "server_time": float(server_time),
                                      "received_ms": self._now_ms()})

    async def _post_client(self, index: int) -> None:
        """The drive's client measurements, as the page posts them (once, after a drive that ended)."""
        log = self._trials.get(index)
        if log is None or log.outcome in (None, "aborted"):
            return
        fastest = sorted(self._clock_pings, key=lambda p: p["received_ms"] - p["sent_ms"])[:MAX_CLOCK_SAMPLES]
        rtts = sorted(p["received_ms"] - p["sent_ms"] for p in self._clock_pings)
        body = {
            "user_agent": f"merge-study-bot/{self.human.model} (simulated participant)", "viewport_w": 0,
            "viewport_h": 0, "device_pixel_ratio": 1.0, "tz_offset_min": 0, "keyboard_used": self._key_events > 0,
            "touch_only": False, "frames": 0, "frame_gaps": 0,
            "rtt_median_ms": float(np.median(rtts)) if rtts else None, "rtt_max_ms": rtts[-1] if rtts else None,
            "rtt_samples": len(rtts), "blur_count": 0, "blur_s": 0.0, "hidden_s": 0.0,
            "time_origin_ms": self._time_origin_ms, "clock_pings": sorted(fastest, key=lambda p: p["sent_ms"]),
        }
        try:
            await self._request("POST", f"/api/p/{self.token}/trials/{index}/client", body)
        except ApiError as exc:  # never fatal: the page logs a refusal too
            self._log(f"trial {index}: client measurements not stored: {exc}")

    async def _drive_trial(self, state: dict) -> None:
        failures = 0
        route = state.get("pair_route")  # a human-partner trial: the proxy's route to the lobby's node
        query = f"?pair={route}" if route else ""
        while True:
            result = await self._connection(query)
            if result in ("over", "state"):
                return
            failures += 1
            if failures >= MAX_FAILURES:
                raise BotError(f"the drive of trial {state['trial_index']} lost its connection {failures} times")
            delay = jitter(RECONNECT_DELAYS_S[min(failures - 1, len(RECONNECT_DELAYS_S) - 1)])
            self._log(f"trial {state['trial_index']}: connection lost ({result}); reconnecting in {delay:.2f} s")
            await asyncio.sleep(delay)

    async def _connection(self, query: str = "") -> str:
        """One connection of the driving socket: "over" (the trial ended), "state" (the server says
        this is not the driving step) or a reason to reconnect."""
        try:
            ws = await websockets.connect(f"{self.ws_base}/ws/p/{self.token}{query}", open_timeout=CONNECT_TIMEOUT_S,
                                          max_size=2**20)
        except (OSError, TimeoutError, websockets.InvalidHandshake) as exc:
            return f"connect failed: {type(exc).__name__}"
        ended = False
        pinger: asyncio.Task | None = None
        try:
            async with ws:
                timeout, hello_seen = CONNECT_TIMEOUT_S, False
                while True:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), timeout))
                    kind = msg.get("type")
                    timeout = SILENCE_TIMEOUT_S
                    if kind == "hello":
                        hello_seen = True
                        self._on_hello(msg)
                        log = self._drive.log
                        log.lobby_s = self._lobby if self._lobby is not None else log.lobby_s
                        if msg.get("partner") == "human":
                            log.partner = "human"
                        elif self._fell_back:
                            log.partner = "robot"
                        self._lobby, self._fell_back = None, False
                        if pinger is not None:
                            pinger.cancel()
                        pinger = asyncio.create_task(self._ping(ws))
                        await self._send_keys(ws, self._held)  # the server may hold keys from before a drop
                    elif kind == "frame" and hello_seen:
                        held = self._on_frame(msg)
                        if held is not None and held != self._held:
                            await self._send_keys(ws, held)
                    elif kind == "pong":
                        self._on_pong(msg)
                    elif kind == "lobby":
                        self._lobby = float(msg.get("waiting_s") or 0.0)
                        timeout = max(SILENCE_TIMEOUT_S, 2 * LOBBY_EVERY_S)
                    elif kind == "partner":
                        self._fell_back = True
                    elif kind == "partner_left" and self._drive is not None:
                        self._drive.log.partner_left = msg.get("then")
                    elif kind == "paused":
                        timeout = float(msg.get("grace_s") or 60.0) + PAUSED_SLACK_S
                    elif kind == "trial_end":
                        ended = True
                        if self._drive is not None:
                            self._drive.log.outcome = msg.get("outcome")
                    elif kind == "error":
                        self._log(f"server error {msg.get('code')}: {msg.get('message')}")
        except TimeoutError:
            return "over" if ended else "silent socket"
        except OSError as exc:  # the network under the socket failed
            return "over" if ended else f"network error: {type(exc).__name__}"
        except websockets.ConnectionClosed:
            code = ws.close_code
            if ended or code == CLOSE_TRIAL_OVER:
                if not ended and self._drive is not None:  # the trial's outcome stays unknown
                    self._log(f"trial {self._drive.log.index}: closed {code} {ws.close_reason or ''} without "
                              f"trial_end after {self._drive.log.frames} frames")
                return "over"
            if code in (CLOSE_NOT_DRIVING, CLOSE_FINISHED, CLOSE_WITHDRAWN):
                if code == CLOSE_WITHDRAWN and self._drive is not None and self._drive.log.outcome is None:
                    self._drive.log.outcome = "aborted"  # the server stored the drive aborted
                return "state"
            if code == CLOSE_REPLACED:
                raise BotError("the driving socket was replaced by another connection of this participant") from None
            if code == CLOSE_UNKNOWN:
                raise BotError("the server does not know this participant") from None
            return f"closed {code} {ws.close_reason or ''}".strip()
        finally:
            if pinger is not None:
                pinger.cancel()
            if ended:  # the next trial starts with no key held
                self._held = dict.fromkeys(KEY_NAMES, False)
        return "over" if ended else "closed"


async def run_bots(base_url: str, humans: list[HumanSpec], *, study_link: str | None = None,
                   token: str | None = None, seed: int = 0, protocol: Protocol | None = None,
                   log: Callable[[str], None] | None = None) -> list[BotResult | BaseException]:
    """Play one session per entry of `humans`, all at once; bot j is seeded from (seed, j)."""
    if token is not None and len(humans) != 1:
        raise BotError("one participant token plays one session: --participants must be 1 with --token")

    def bot_log(j: int):
        return None if log is None else (lambda line: log(f"bot {j}: {line}"))

    bots = [SessionBot(base_url, human=h, token=token, study_link=study_link, seed=_sub_seed(seed, j),
                       protocol=protocol, log=bot_log(j)) for j, h in enumerate(humans)]
    return list(await asyncio.gather(*(b.run() for b in bots), return_exceptions=True))
