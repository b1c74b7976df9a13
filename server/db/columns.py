"""The columns of the export: one definition of every table's columns (name, type, unit, meaning), its
keys and its description, and the stages of the participant flow.

This is the one source of the export's files (server/db/export.py writes exactly these columns, in
this order, and refuses a row with any other), of the codebook and of the machine-readable
descriptions of the same tables (server/db/codebook.py: `codebook.md`, the Frictionless Table Schemas
and `datapackage.json`, Psych-DS `variableMeasured`). Nothing here reads the database or writes a
file: a column added here appears in all of them at once, and only here.

- `TABLES`: table -> its columns (`Col`), in file order;
- `KEYS`: table -> its primary key and foreign keys (`Keys`);
- `TABLE_TEXT`: table -> one line saying what a row is;
- `FLOW_STAGES`: the stages of flow.csv, (stage, the stage it is part of, meaning).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Col:
    name: str
    kind: str  # integer | float | boolean | string | datetime
    unit: str  # "" when it has none
    meaning: str


def _c(name: str, kind: str, unit: str, meaning: str) -> Col:
    return Col(name, kind, unit, meaning)


_PID = _c("participant_id", "string", "", "the participant's public id (32 hex digits); key of participants.csv")
_STUDY = _c("study_id", "integer", "", "the study's id; key of studies.csv")
_TRIAL_INDEX = _c("trial_index", "integer", "", "position in the participant's schedule: 0 = first practice "
                  "trial, analysed trials follow in the order they were run")
_PRACTICE = _c("practice", "boolean", "", "a practice trial (never analysed)")
_SIMULATED = _c("simulated", "boolean", "", "the participant was a bot (virtual study), not a person")
_PILOT = _c("pilot", "boolean", "", "the experimenter's own preview run from the admin page (never analysed, like "
            "simulated data)")


# The trial's criticality measures (server/sim/criticality.py; docs/task_model.md, "Criticality measures").
# In one band: |dx| < W (one car behind the other); side by side: |dy| < L; gap = |dy| - L (bumper to bumper).
_NOT_COMPUTED = "; all six empty: not computed (a trial without ticks, or stored before the measures)"
CRITICALITY = (
    _c("min_ttc_s", "float", "s", "minimum time to collision: min gap / closing speed over the ticks the cars were "
       "in one band (|dx| < W) with the rear car faster (Hayward 1972); empty: never closing in one band"
       + _NOT_COMPUTED),
    _c("min_time_headway_s", "float", "s", "minimum time headway, net (bumper to bumper): min gap / the rear "
       "car's speed over the ticks in one band (Vogel 2003's headway less L / speed); empty: never in one band "
       "with a moving rear car"),
    _c("pet_s", "float", "s", "post-encroachment time at the merge: the least time between one car leaving a point "
       "of the road and the other reaching it (any tick of each whose footprints overlap; Allen et al. 1978); 0: "
       "both at once (a collision); empty: the cars never covered the same piece of road"),
    _c("min_lateral_gap_m", "float", "m", "minimum lateral gap |dx| - W over the ticks the cars were side by side "
       "(|dy| < L); negative: the footprints overlapped (a collision) by that much"),
    _c("min_longitudinal_gap_m", "float", "m", "minimum longitudinal gap |dy| - L over the ticks in one band; "
       "negative: the footprints overlapped by that much; empty: never in one band"),
    _c("max_drac_mps2", "float", "m/s^2", "maximum deceleration rate to avoid a crash, closing speed^2 / (2 gap), "
       "over the ticks of min_ttc_s (Cooper & Ferguson 1976); empty: never closing in one band"),
)


def _q(col: str, which: str) -> list[Col]:
    return [
        _c(col, "string", "", f"answer to the {which} question ({col}), as the option label shown; see Questions"),
        _c(f"{col}_value", "integer", "", f"answer to the {which} question ({col}), as the option value"),
    ]


TABLES: dict[str, tuple[Col, ...]] = {
    "studies": (
        _STUDY,
        _c("name", "string", "", "the study's name"),
        _c("status", "string", "", "open, paused or closed at export time"),
        _c("seed", "integer", "", "study seed: with participant_id it regenerates every schedule"),
        _c("protocol_hash", "string", "", "SHA-256 of the protocol's canonical JSON (protocol_study<ID>.json)"),
        _c("created_at", "datetime", "UTC", "when the study was created"),
        _c("participants", "integer", "", "participants who joined"),
        _c("software_version", "string", "", "version of the merge-study package that created the study "
           "(empty: created before versions were recorded)"),
        _c("software_commit", "string", "", "git commit of the code that created the study (empty: it did not "
           "run from a git checkout, or created before commits were recorded)"),
    ),
    "participants": (
        _PID, _STUDY,
        _c("label", "string", "", "label given by the experimenter (empty if none)"),
        _c("external_id", "string", "", "crowdsourcing id, e.g. the Prolific PID (empty if none)"),
        _SIMULATED, _PILOT,
        _c("human_alpha", "float", "", "a simulated participant's own selfishness: the weight its driver model "
           "puts on its own reward (the collaborative model's alpha, the truth the robot's estimate is held to); "
           "empty for people and other models"),
        _c("human_params", "string", "", "a simulated participant's driver model and its parameters as a JSON "
           "object (`model` and each parameter the run set or its population drew; the others are the model's "
           "defaults); empty for people, for session bots through the server (merge-study bot) and for rows stored "
           "before it was recorded"),
        _c("gender", "string", "", "self-reported gender, as answered (empty if not answered)"),
        _c("age", "integer", "years", "self-reported age"),
        _c("driving_licence", "boolean", "", "self-reported: holds a driving licence"),
        _c("consent_at", "datetime", "UTC", "when consent was given (empty: never)"),
        _c("step", "string", "", "where in the flow the participant is or stopped (consent, demographics, "
           "instructions, trial, questions, debrief, done; declined: did not consent; screened_out: did not "
           "meet the protocol's eligibility rules, ended after the demographics without a trial)"),
        _c("current_trial_index", "integer", "", "the trial index the participant is at or stopped at"),
        _c("completed", "boolean", "", "finished the whole study (reached the end of the flow)"),
        _c("completed_at", "datetime", "UTC", "when the study was finished (empty: not finished)"),
        _c("completion_code", "string", "", "the completion code shown at the end (empty: not finished); "
           "a screened-out participant's is the protocol's eligibility.completion_code or starts MS-SO-"),
        _c("created_at", "datetime", "UTC", "when the participant joined"),
        _c("last_seen_at", "datetime", "UTC", "last activity seen by the server"),
        _c("trials_ended", "integer", "", "analysed (non-practice) trials that ended, any outcome"),
        _c("responses", "integer", "", "trials answered (practice included)"),
        _c("view", "string", "", "the participant's view in a design with the view between participants "
           "(top-down or first-person, balanced over participants in join order); empty in other designs"),
        _c("language", "string", "", "the language the participant's pages and texts were in (a BCP 47 tag of "
           "the protocol's [languages], e.g. en, de, ja; chosen at join: the protocol's fixed language, the "
           "link's ?lang=, the browser's Accept-Language, else the protocol's default); empty: never opened a "
           "page (or joined before languages were recorded)"),
        _c("partner", "string", "", "the participant's partner kind in a design with partners between participants "
           "([pairing] design between: robot or human, balanced over participants in join order); empty in other "
           "designs (trials.csv's partner says who drove the other car in each trial)"),
    ),
    "trials": (
        _c("trial_id", "integer", "", "the trial's id; key of ticks.csv rows via participant_id + trial_index too"),
        _STUDY, _PID, _TRIAL_INDEX, _PRACTICE, _SIMULATED,
        _c("road_length_m", "float", "m", "condition: length of the road the cars must swap lanes on"),
        _c("alpha", "float", "", "condition: the robot's selfishness factor (1 = only its own reward, "
           "0 = only the human's)"),
        _c("adaptive_rule", "string", "", "adaptive condition: the rule that sets the robot's alpha from its "
           "estimate of the human's selfishness (complement: 1 - E[alpha_H], match: E[alpha_H], fixed: a "
           "number); alpha is then the robot's alpha at the start; empty: a fixed alpha"),
        _c("seed", "integer", "", "seeds the planner's tie-breaking (and bots) in this trial"),
        _c("robot_colour", "string", "", "colour of the robot car (#rrggbb)"),
        _c("human_start_lane", "integer", "", "the human car's start lane (0 = right lane); the robot's goal"),
        _c("robot_start_lane", "integer", "", "the robot car's start lane (0 = right lane); the human's goal"),
        _c("human_goal_lane", "integer", "", "the human car's goal lane (= robot_start_lane)"),
        _c("robot_goal_lane", "integer", "", "the robot car's goal lane (= human_start_lane)"),
        _c("human_start_speed_mps", "float", "m/s", "the human car's start speed"),
        _c("robot_start_speed_mps", "float", "m/s", "the robot car's start speed"),
        _c("planner_mode", "string", "", "the robot's planner (e.g. exact, paper)"),
        _c("safety", "string", "", "the safety layer over the robot's planner: viable, one-step, or none (the "
           "planner as published); empty for trials stored before the layer existed"),
        _c("world", "string", "", "the simulator the trial ran in: sumo or kinematic"),
        _c("node_id", "string", "", "the server node that ran the trial (MERGE_STUDY_NODE_ID; several nodes on one "
           "database); empty: a headless or virtual trial, or stored before it was recorded"),
        _c("tiebreak_seed", "integer", "", "seed of the robot planner's tie-break generator in this trial "
           "(merge-study replay; empty: stored before it was recorded)"),
        _c("planner_budget_s", "float", "s", "paper mode's time budget per planner call as it ran (empty: exact "
           "mode, which has none)"),
        _c("view", "string", "", "the view the participant drove in: top-down (the paper's), first-person (from "
           "the driver's seat on a screen) or vr (the same seat in an immersive WebXR "
           "headset); drawn by the schedule from the protocol's [view]"),
        _c("input_device", "string", "", "what the participant drove with: keyboard (the arrow keys only) or gamepad "
           "(a steering wheel, pedals or a gamepad through the browser's Gamepad API pressed at least one key of the "
           "drive; the keyboard works alongside); empty: not reported (bots, trials stored before it)"),
        _c("input_mapping", "string", "", "the gamepad's mapping as JSON (docs/protocol.md, `input`): its id, "
           "gamepad_mapping (standard or empty), kind (triggers or pedal-axes), steer_axis, steer_invert, faster and "
           "slower ({source: button or axis, index, rest}), engage, release and dead_zone of the steering (|axis|), "
           "pedal_engage, pedal_release, pedal_dead_zone (0..1 pressed); empty: no gamepad connected"),
        _c("partner", "string", "", "who drove the other car: robot (the robot's planner, the paper's condition), "
           "human (another participant: a pair's drive, each participant's row seen from their own side, their own "
           "car as the human car) or fallback (a human-partner trial driven with the robot because no partner came "
           "within the protocol's [pairing] timeout_s); trials stored before partners existed: robot"),
        _c("partner_public_id", "string", "", "a pair's drive: the other participant's public id (participants.csv's "
           "participant_id); empty: no human partner, or the partner's data are not in the export (withdrawn or "
           "deleted)"),
        _c("drive_trial_id", "integer", "", "a pair's drive: the trial_id of the first participant's row, which holds "
           "the drive's ticks (ticks.csv, with the second participant's keys in partner_keys); the same on both "
           "participants' rows, so it names the drive (the second's row has n_ticks 0: the drive's ticks are "
           "stored once); empty: not a pair's drive"),
        _c("partner_left_tick", "integer", "", "a pair's drive: the tick from which the robot drove the partner's car "
           "(the partner disconnected past [pairing] partner_grace_s or withdrew; on_partner_lost robot) or at which "
           "the drive was aborted (abort); empty: the partner stayed, or no human partner"),
        _c("left_tick", "integer", "", "a pair's drive: the tick at which this row's own participant left the drive "
           "(their car then driven on by the robot); empty: they stayed, or no human partner"),
        _c("lobby_wait_s", "float", "s", "a human-partner trial: time in the lobby before pairing (human) or before "
           "the fallback to the robot (fallback); empty: a robot trial"),
        _c("outcome", "string", "", "completed (both cars left the road), collision, timeout (time cap reached) "
           "or aborted (the participant left or the server stopped); empty: never ended"),
        _c("collision", "boolean", "", "the cars' footprints overlapped (the trial then ended; a failure for both "
           "agents)"),
        _c("collision_cause", "string", "", "who caused the collision: robot, human or both (the car whose own move "
           "closed the last gap the other could not have escaped; docs/task_model.md); empty: no collision"),
        _c("human_success", "boolean", "", "the human car was in its goal lane when it reached the end of the road; "
           "empty for a trial aborted without its result"),
        _c("robot_success", "boolean", "", "the robot car was in its goal lane when it reached the end of the road; "
           "empty for a trial aborted without its result"),
        _c("human_merge_time_s", "float", "s", "time of the human car's last entry into its goal lane, from the "
           "trial's start; empty when it did not succeed"),
        _c("robot_merge_time_s", "float", "s", "time of the robot car's last entry into its goal lane; empty when it "
           "did not succeed"),
        _c("human_reward", "float", "", "the human agent's trial reward: sum of its per-step rewards"),
        _c("robot_reward", "float", "", "the robot agent's trial reward: sum of its per-step rewards"),
        _c("duration_s", "float", "s", "simulated time from the start to the trial's end"),
        *CRITICALITY,
        _c("n_ticks", "integer", "", "ticks stored for this trial (rows in ticks.csv)"),
        _c("started_at", "datetime", "UTC", "when the trial started"),
        _c("ended_at", "datetime", "UTC", "when the trial ended (empty: never ended)"),
        *_q("q1", "first"), *_q("q2", "second"),
        _c("response_time_s", "float", "s", "time from showing the questions to the answer (empty: not answered)"),
        _c("client_fps_median", "float", "1/s", "frames per second the participant's page drew during the drive, "
           "median (client.csv; empty: not measured, e.g. bots)"),
        _c("client_lost_focus_s", "float", "s", "time the page was out of focus or hidden during the drive, the "
           "larger of client.csv's blur_s and hidden_s (empty: not measured)"),
    ),
    "client": (
        _PID, _c("trial_id", "integer", "", "the trial's id (trials.csv)"), _TRIAL_INDEX,
        _c("received_at", "datetime", "UTC", "when the page sent the measurements (at the drive's end)"),
        _c("user_agent", "string", "", "the browser's user agent string"),
        _c("viewport_w", "integer", "CSS px", "width of the browser window's viewport (window.innerWidth)"),
        _c("viewport_h", "integer", "CSS px", "height of the viewport (window.innerHeight)"),
        _c("device_pixel_ratio", "float", "", "device pixels per CSS pixel (window.devicePixelRatio)"),
        _c("tz_offset_min", "integer", "min", "UTC minus local time (JavaScript's getTimezoneOffset; -60 = UTC+1)"),
        _c("keyboard_used", "boolean", "", "an arrow key was pressed during the drive"),
        _c("touch_only", "boolean", "", "the device has a touch screen and no mouse or other fine pointer"),
        _c("frames", "integer", "", "animation frames the page drew during the drive"),
        _c("fps_median", "float", "1/s", "frames per second, median (1000 / median frame interval in ms)"),
        _c("fps_p5", "float", "1/s", "frames per second, 5th percentile (1000 / 95th percentile frame interval)"),
        _c("frame_gaps", "integer", "", "frame intervals longer than 100 ms (the page stalled)"),
        _c("max_frame_gap_ms", "float", "ms", "the longest frame interval"),
        _c("rtt_median_ms", "float", "ms", "round trip page -> server -> page, median of ping/pong over the "
           "driving socket (every 2 s)"),
        _c("rtt_max_ms", "float", "ms", "the longest round trip measured"),
        _c("rtt_samples", "integer", "", "round trips measured"),
        _c("blur_count", "integer", "", "times the window lost focus during the drive"),
        _c("blur_s", "float", "s", "time the window was out of focus during the drive"),
        _c("hidden_s", "float", "s", "time the page was hidden (another tab, minimised) during the drive"),
        _c("focus_events", "string", "", "JSON list of the focus and visibility events, "
           "[{\"kind\": blur|focus|hidden|visible, \"t_s\": seconds from the drive's page opening}], at most 200"),
        _c("glances", "integer", "", "looks over the shoulder (first-person and VR drives with the protocol's "
           "glance keys, A and D); empty for other drives"),
        _c("glance_s", "float", "s", "time spent looking over the shoulder; empty for other drives"),
        _c("time_origin_ms", "float", "ms", "the page's performance.timeOrigin: Unix time on the client's clock "
           "that keyevents.csv's client_t_ms count from (the last page of the drive; empty: stored before the "
           "input log)"),
        _c("clock_offset_ms", "float", "ms", "the server's clock minus the page's (time_origin_ms + "
           "performance.now()), NTP-style from the drive's ping/pong: the offset of the round trip with the "
           "smallest rtt, (server_time - (sent + received) / 2); a page event's server time is time_origin_ms + "
           "client_t_ms + clock_offset_ms (empty: no round trip measured)"),
        _c("clock_rtt_ms", "float", "ms", "the round trip of the ping that clock_offset_ms was taken at: the offset "
           "is good to half of it"),
        _c("clock_samples", "integer", "", "ping/pong round trips the offset was chosen from (the page sends its "
           "30 fastest)"),
        _c("frame_hist", "string", "", "every interval between two animation frames the page drew during the drive, "
           "as a histogram in 1 ms bins: a JSON list [[bin_ms, count], ...] of the bins that hold any, bin k "
           "counting the intervals of k to k + 1 ms, bin 1000 those of 1000 ms or more (empty: not sent)"),
    ),
    "keyevents": (
        _PID, _c("trial_id", "integer", "", "the trial's id (trials.csv)"), _TRIAL_INDEX,
        _c("event", "integer", "", "the key event's number within the trial, 0, 1, ... in the order the server "
           "received them"),
        _SIMULATED,
        _c("key", "string", "", "the arrow key: up, down, left or right (a gamepad's steering and pedals make the "
           "same keys: trials.csv's input_device)"),
        _c("action", "string", "", "down (pressed) or up (released)"),
        _c("client_t_ms", "float", "ms", "when the page saw it: the KeyboardEvent's timeStamp (a gamepad's: the "
           "reading's Gamepad.timestamp), ms since the page's time_origin_ms (performance.now() clock; the session "
           "bot: its own monotonic clock)"),
        _c("time_origin_ms", "float", "ms", "the page's performance.timeOrigin (Unix ms on the client's clock); "
           "a reloaded page has a new one"),
        _c("server_t_s", "float", "s", "the event's time on the server's clock (Unix s): (time_origin_ms + "
           "client_t_ms + client.csv's clock_offset_ms) / 1000; empty without an offset"),
        _c("received_at_s", "float", "s", "when it reached the server process (Unix s, the server's clock)"),
        _c("server_tick", "integer", "", "the last tick whose frame the server had relayed to the page when the "
           "event arrived (its keys drive the next tick); empty: none yet"),
        _c("tick_sent_at_s", "float", "s", "when the worker made that tick's frame (Unix s, the server's clock; "
           "the frame's sent_at)"),
        _c("drive_state", "string", "", "the drive when the event arrived: countdown, running or paused (keys "
           "drive the car only while running)"),
    ),
    "responses": (
        _STUDY, _PID,
        _c("trial_id", "integer", "", "the trial's id (trials.csv)"),
        _TRIAL_INDEX, _PRACTICE, _SIMULATED,
        *_q("q1", "first"), *_q("q2", "second"),
        _c("response_time_s", "float", "s", "time from showing the questions to the answer"),
        _c("answered_at", "datetime", "UTC", "when the answer was stored"),
    ),
    "ticks": (
        _PID,
        _c("trial_id", "integer", "", "the trial's id (trials.csv)"),
        _TRIAL_INDEX,
        _c("tick", "integer", "", "simulation step number; 0 = the start state (no actions)"),
        _c("t_s", "float", "s", "time from the trial's start (tick x dt)"),
        _c("human_y_m", "float", "m", "human car: longitudinal position of its centre, 0 at the start line; "
           "empty once it left the road"),
        _c("human_x_m", "float", "m", "human car: lateral position of its centre from the road's right edge "
           "(grows to the left)"),
        _c("human_v_mps", "float", "m/s", "human car: longitudinal speed"),
        _c("human_lane", "integer", "", "human car: lane of its centre (0 = right lane)"),
        _c("robot_y_m", "float", "m", "robot car: longitudinal position of its centre; empty once it left the road"),
        _c("robot_x_m", "float", "m", "robot car: lateral position of its centre from the road's right edge"),
        _c("robot_v_mps", "float", "m/s", "robot car: longitudinal speed"),
        _c("robot_lane", "integer", "", "robot car: lane of its centre (0 = right lane)"),
        _c("human_action", "string", "", "action applied to the human car in the step that led here "
           "(accelerate, decelerate, stay, right, left); empty at tick 0 and once the car left"),
        _c("robot_action", "string", "", "action applied to the robot car in the step that led here"),
        _c("keys", "string", "", "keys the participant held in that step, joined by + (e.g. up+left); empty: none"),
        _c("partner_keys", "string", "", "a pair's drive: keys the second participant (trials.csv's row whose "
           "drive_trial_id is this trial, driving the robot car) held in that step, joined by +; empty: none held, "
           "or the robot drove that car (every trial without a human partner, and a pair's drive after "
           "partner_left_tick)"),
        _c("human_reward", "float", "", "the human agent's reward earned by this step"),
        _c("robot_reward", "float", "", "the robot agent's reward earned by this step"),
        _c("collision", "boolean", "", "the cars' footprints overlap at this tick (the task model's test)"),
        _c("world_collision", "boolean", "", "the simulator's own collision signal (SUMO's list); logged only"),
        _c("planner_value", "float", "", "value of the plan the robot's planner chose in that step"),
        _c("planner_elapsed_ms", "float", "ms", "wall time of that planner call"),
        _c("planner_exact", "boolean", "", "the planner proved its choice optimal within the budget"),
        _c("planner_nodes", "integer", "", "search nodes the planner expanded in that call"),
        _c("safety_override", "boolean", "", "the safety layer replaced the planner's optimum by a non-optimal "
           "action in that step (empty: no layer ran)"),
        _c("safety_rejected", "string", "", "robot actions the safety layer rejected in that step, joined by + "
           "(empty: none, or no layer ran)"),
        _c("safety_response", "string", "", "the safety layer's proper response to a human closing on the robot "
           "in that step (e.g. speed-away, brake, steer-away); empty: none taken, or no layer ran"),
        _c("planner_replayable", "boolean", "", "False: that step's paper-mode planner call stopped at its time "
           "budget, so its result depends on wall time and a replay drives the stored action (empty: no planner "
           "call, or stored before it was recorded)"),
        _c("planner_tiebreak_state", "string", "", "for a planner call that stopped at its budget "
           "(planner_replayable False): the tie-break generator's state after it, as JSON, which a replay goes "
           "on from; empty otherwise"),
        _c("estimate_mean", "float", "", "the robot's estimate of the human's selfishness, E[alpha_H] under its "
           "posterior, when it chose that step's action (never shown to the participant)"),
        _c("estimate", "string", "", "that posterior: a JSON list of probabilities, one per value of the "
           "protocol's estimator.grid, in order"),
        _c("estimate_updated", "boolean", "", "the human's last step updated the estimate (once per planner "
           "step while both cars are on the road)"),
        _c("estimator_ms", "float", "ms", "wall time of the estimator at that step"),
        _c("robot_alpha", "float", "", "the alpha the robot planned that step with (adaptive conditions: set "
           "by the rule from the estimate)"),
    ),
    "events": (
        _c("event_id", "integer", "", "the event's id (unique: the database row's key)"),
        _STUDY, _PID,
        _c("trial_index", "integer", "", "the trial the event belongs to (empty: none)"),
        _c("kind", "string", "", "what happened: connect, disconnect, resume, abort, ..."),
        _c("detail", "string", "", "free text about the event"),
        _c("at", "datetime", "UTC", "when it happened"),
    ),
    "flow": (
        _STUDY,
        _c("stage", "string", "", "the stage of the participant flow (FLOW_STAGES; the codebook's flow.csv "
           "section lists them): joined, then where they left or ended"),
        _c("part_of", "string", "", "the stage this one is a part of (empty: joined, the whole); the parts of a "
           "stage add up to it"),
        _c("participants", "integer", "", "participants at this stage, bots and the experimenter's pilots included"),
        _c("simulated", "integer", "", "of them, simulated participants (bots)"),
        _c("pilot", "integer", "", "of them, the experimenter's pilots"),
        _c("description", "string", "", "what the stage means, as the database records it"),
    ),
    "deletions": (
        _c("deletion_id", "integer", "", "the deletion's id in the audit (its order; no link to any participant)"),
        _STUDY,
        _c("at", "datetime", "UTC", "when the data were deleted"),
        _c("kind", "string", "", "withdrawal: the participant withdrew and the protocol deletes their data "
           "(rights.on_withdraw = delete); experimenter: an experimenter deleted them"),
        _c("actor", "string", "", "who deleted them: the experimenter's user name on this server (an account "
           "name, kept as the audit records it), or participant"),
        _c("reason", "string", "", "why, as the experimenter typed it (free text: check it holds nothing that "
           "identifies the participant before publishing) or the fixed text of a withdrawal"),
        _c("trials_deleted", "integer", "", "trials (with their ticks, answers and page measurements) deleted"),
    ),
}

# The participant flow (flow.csv), from what the database keeps of every participant, also of those
# who withdrew or whose data were deleted (their tombstone row: step, withdrawn_at, data_deleted_at,
# simulated, pilot). Each participant is at exactly one leaf stage; a stage's parts add up to it.
FLOW_STAGES: tuple[tuple[str, str, str], ...] = (
    ("joined", "", "opened the study's link (the server made a participant), bots and pilots included"),
    ("data_deleted_by_participant", "joined", "withdrew, and their data were deleted with the withdrawal "
     "(rights.on_withdraw = delete); not in participants.csv; deletions.csv has the audit row"),
    ("data_deleted_by_experimenter", "joined", "an experimenter deleted their data (before or after a withdrawal "
     "that kept them); not in participants.csv; deletions.csv has the audit row"),
    ("withdrawn_data_kept", "joined", "withdrew; their data are kept in the database, flagged, and never exported "
     "(rights.on_withdraw = flag); not in participants.csv"),
    ("in_data", "joined", "the participants of participants.csv"),
    ("no_consent_answer", "in_data", "opened the link and never answered the consent page (step consent)"),
    ("declined_consent", "in_data", "did not consent (step declined)"),
    ("screened_out", "in_data", "did not meet the protocol's [eligibility] rules: ended after the demographics "
     "without a trial (step screened_out)"),
    ("not_finished", "in_data", "consented and eligible, did not finish: stopped during the study, or still "
     "taking part when the data were exported"),
    ("completed", "in_data", "finished the whole study (participants.csv completed = True)"),
)

@dataclass(frozen=True)
class Keys:
    """A table's keys: its primary key and, per column, the table whose key it refers to."""

    primary: tuple[str, ...] = ()
    foreign: tuple[tuple[str, str], ...] = ()  # (column, referenced table: its primary key of that name)


# The tables' keys, beside `TABLES`: the codebook, datapackage.json and dataset_description.json all
# come from these two (events have no key of their own: several can share a participant and a time).
KEYS: dict[str, Keys] = {
    "studies": Keys(("study_id",)),
    "participants": Keys(("participant_id",), (("study_id", "studies"),)),
    "trials": Keys(("trial_id",), (("study_id", "studies"), ("participant_id", "participants"))),
    "responses": Keys(("trial_id",), (("study_id", "studies"), ("participant_id", "participants"),
                                      ("trial_id", "trials"))),
    "ticks": Keys(("trial_id", "tick"), (("participant_id", "participants"), ("trial_id", "trials"))),
    "events": Keys(("event_id",), (("study_id", "studies"), ("participant_id", "participants"))),
    "flow": Keys(("study_id", "stage"), (("study_id", "studies"),)),
    "deletions": Keys(("deletion_id",), (("study_id", "studies"),)),
    "client": Keys(("trial_id",), (("participant_id", "participants"), ("trial_id", "trials"))),
    "keyevents": Keys(("trial_id", "event"), (("participant_id", "participants"), ("trial_id", "trials"))),
}


TABLE_TEXT = {
    "studies": "one row per study: its protocol's hash, seed and the code that created it",
    "participants": "one row per participant (or bot) who joined: demographics, progress, completion",
    "trials": "one row per trial started: condition, start state, planner, outcome, per-agent results, answers",
    "responses": "one row per answered trial: the two questions' answers",
    "ticks": "one row per simulation step (0.2 s) of every trial: both cars' states, actions, rewards",
    "events": "connects, disconnects, resumes, aborts and the like, with their times",
    "client": "one row per trial a browser page drove: the device and how the page ran (frame rate, round "
              "trip, focus, its clock against the server's, the frame intervals)",
    "keyevents": "the raw input log: one row per arrow key pressed or released on the page during a trial, "
                  "with the page's timestamp and the server's tick and clock when it arrived",
    "flow": "the participant flow: one row per study and stage (joined, data deleted, withdrawn, in the data; "
            "no consent answer, declined consent, screened out, not finished, completed) with its count",
    "deletions": "the deletions audit: one row per deletion of a participant's data (when, which kind, by whom, "
                 "why, how many trials), without the participant's id",
}
assert set(TABLE_TEXT) == set(TABLES) == set(KEYS)
