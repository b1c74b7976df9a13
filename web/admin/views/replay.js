// Replay of a stored trial from its ticks, drawn with the participant page's renderer: play, pause,
// scrub, speed; beside it the trial's outcome, the participant's answers and the trial's events.

import { EstimatePlot, framesAtTime } from "/web/common/road.js";
import { SwitchableView } from "/web/common/viewswitch.js";
import { viewSelect } from "./spectate.js";
import { get } from "../api.js";
import { badge, fill, h, kv, num, outcomeBadge, shortId, when, yesNo } from "../dom.js";

const SPEEDS = [0.5, 1, 2, 4];

/** Protocol `frame` messages from the stored ticks (columns as arrays). */
export function framesFromTicks(ticks, config) {
  const n = ticks.tick.length;
  const roadM = config.road.length_m;
  const robotGoal = config.robot.goal_lane;
  const car = (who, i) =>
    ticks[`${who}_y`][i] == null
      ? null
      : { y: ticks[`${who}_y`][i], x: ticks[`${who}_x`][i], v: ticks[`${who}_v`][i], lane: ticks[`${who}_lane`][i] };
  const frames = [];
  for (let i = 0; i < n; i++) {
    const human = car("human", i);
    const robot = car("robot", i);
    const lane = ticks.robot_lane[i];
    frames.push({
      type: "frame",
      tick: ticks.tick[i],
      t: ticks.t[i],
      human,
      robot,
      robot_signal: robot && lane !== robotGoal ? (robotGoal > lane ? "left" : "right") : null,
      distance_to_end_m: human ? Math.max(roadM - human.y, 0) : 0,
    });
  }
  return frames;
}

/** The safety layer's record of tick i: override, rejected actions, its proper response. */
export function safetyText(k, i) {
  const parts = [];
  if (k.safety_override?.[i]) parts.push("override");
  if (k.safety_rejected?.[i]) parts.push(`rejected ${k.safety_rejected[i]}`);
  if (k.safety_response?.[i]) parts.push(`response: ${k.safety_response[i]}`);
  if (parts.length) return parts.join(" · ");
  return k.safety_override?.[i] == null ? "–" : "optimum driven";
}

/** A trial's criticality measures (server/sim/criticality.py); "–" where undefined or not computed. */
export function criticalityText(t) {
  if (t.min_lateral_gap_m == null) return "not computed";
  const s = (v, unit, d = 2) => (v == null ? "–" : `${num(v, d)} ${unit}`);
  return `min TTC ${s(t.min_ttc_s, "s")} · min headway ${s(t.min_time_headway_s, "s")} · PET ${s(t.pet_s, "s")} · `
    + `min gap lateral ${s(t.min_lateral_gap_m, "m")}, longitudinal ${s(t.min_longitudinal_gap_m, "m")} · `
    + `max DRAC ${s(t.max_drac_mps2, "m/s²")}`;
}

/** What the participant drove with (issue 28): the keyboard, or a gamepad with its id and mapping. */
export function inputText(t) {
  if (!t.input_device) return "not reported";
  let m = null;
  try {
    m = t.input_mapping ? JSON.parse(t.input_mapping) : null;
  } catch {
    m = null;
  }
  if (!m) return t.input_device;
  const pedal = (p) => `${p.source} ${p.index}`;
  const pad = `${m.id || "unnamed pad"}: axis ${m.steer_axis}${m.steer_invert ? " (reversed)" : ""}, `
    + `faster ${pedal(m.faster)}, slower ${pedal(m.slower)}, turn at ${m.engage} / ${m.release}, dead zone ${m.dead_zone}`;
  return t.input_device === "gamepad" ? `gamepad · ${pad}` : `keyboard (connected, not used: ${pad})`;
}

/** A pair's drive (issue 29): "P1" drove the "human" car (waited first; keys in ticks.keys), "P2" the "robot"
 * car (ticks.partner_keys); `self` is the car of the participant whose trial this is. */
function pairCars(d) {
  if (!d.drive) return null;
  const self = d.drive.human.trial_id === d.trial.trial_id ? "human" : "robot";
  return { self, human: d.drive.human, robot: d.drive.robot };
}

/** The outcome panel's robot row: its colour, planner and world; in a pair's drive, who drove the cars. */
function robotText(t, pair) {
  const swatch = h("span", { class: "swatch", style: { color: t.robot_colour } }, "■");
  if (!pair) return [swatch, ` ${t.robot_colour} · planner ${t.planner_mode} · world ${t.world}`];
  const took = [pair.human, pair.robot].filter((car) => car?.left_tick != null)
    .map((car) => `${car === pair.human ? "P1" : "P2"}'s car from tick ${car.left_tick}`);
  return [swatch, ` ${t.robot_colour} (P2's car) · `,
    took.length ? `the robot planner (${t.planner_mode}) drove ${took.join(" and ")}` : "no robot drove",
    ` · world ${t.world}`];
}

function carWho(car, name) {
  if (!car) return "–";
  const id = car.public_id
    ? h("span", { class: "mono", title: car.public_id }, shortId(car.public_id))
    : h("span", { class: "muted" }, "data deleted");
  return [`${name} `, id, car.label ? ` (${car.label})` : "",
    car.trial_id != null ? [" · ", h("a", { href: `#/trials/${car.trial_id}` }, `trial #${car.trial_id}`)] : null,
    car.left_tick != null ? [" · ", badge(`left at tick ${car.left_tick}`, "warn")] : null];
}

/** The partner row of the outcome panel: robot, fallback (no partner within the lobby's timeout) or human. */
function partnerText(t) {
  const wait = t.lobby_wait_s != null ? ` · lobby wait ${num(t.lobby_wait_s, 1)} s` : "";
  if (t.partner === "human") {
    return [badge("human", "info"), " ", t.partner_public_id ? h("span", { class: "mono", title: t.partner_public_id }, shortId(t.partner_public_id)) : "(data deleted)",
      wait, t.partner_left_tick != null ? ` · the partner left at tick ${t.partner_left_tick} (then the robot drove their car)` : "",
      t.left_tick != null ? ` · this participant left at tick ${t.left_tick}` : ""];
  }
  if (t.partner === "fallback") return [badge("fallback", "warn"), " no partner within the lobby's timeout: driven with the robot", wait];
  return "robot";
}

export async function render(root, [trialId], ctx) {
  const d = await get(`/api/admin/trials/${trialId}`);
  const t = d.trial;
  const pair = pairCars(d);
  const labels = pair ? { human: "P1", robot: "P2" } : { human: "P", robot: "R" };
  const sides = pair ? "own / partner" : "human / robot";  // the row's own car first
  ctx.setStudy(t.study_id);
  const frames = framesFromTicks(d.ticks, d.config);
  const t0 = frames.length ? frames[0].t : 0;
  const tEnd = frames.length ? frames[frames.length - 1].t : 0;
  // state.pos is the replayed time [s]; the stored frames carry their own t
  const state = { playing: false, pos: t0, speed: 1, stopped: false, lastMs: null };

  const canvas = h("canvas", { id: "replay-canvas", role: "img", "aria-label": "Replay of the trial" });
  const hud = h("div", { class: "hud", id: "replay-hud" });
  const overlay = h("div", { class: "overlay", hidden: frames.length > 0 }, h("div", { class: "box" }, "This trial has no stored ticks."));
  const play = h("button", { type: "button", class: "btn btn-primary", id: "replay-play" }, "Play");
  const slider = h("input", { type: "range", id: "replay-scrub", min: String(t0), max: String(tEnd), step: "any", value: String(t0), "aria-label": "Time in the trial [s]" });
  const time = h("span", { class: "time", id: "replay-time" });
  const speed = h("select", { id: "replay-speed", "aria-label": "Speed" },
    SPEEDS.map((s) => h("option", { value: String(s), selected: s === 1 }, `${s}×`)));
  const camera = h("select", { id: "replay-camera", "aria-label": "Camera" },
    h("option", { value: "human" }, pair ? "Follow P1" : "Follow the participant"),
    h("option", { value: "robot" }, pair ? "Follow P2" : "Follow the robot"),
    h("option", { value: "whole" }, "Whole road"));
  const tickInfo = h("div", { id: "replay-tick" });
  // the robot's estimate of the participant's selfishness at the shown tick (never shown to them)
  const estimateCanvas = h("canvas", { id: "replay-estimate", class: "estimate-plot", width: 220, height: 110,
    role: "img", "aria-label": "The robot's estimate of the participant's selfishness" });
  const estimate = new EstimatePlot(estimateCanvas);
  const view = new SwitchableView(canvas, d.config);
  const viewPick = viewSelect("replay-view", view, (msg) => {
    overlay.hidden = false;
    fill(overlay, h("div", { class: "box" }, msg));
  });
  // the view the participant drove in (a VR drive is replayed from the same seat, on the screen)
  viewPick.value = d.config.view === "vr" ? "first-person" : d.config.view ?? "top-down";
  viewPick.dispatchEvent(new Event("change"));

  const answers = t.answers.length
    ? h("ul", { class: "answers", id: "replay-answers" },
        t.answers.map((a) => h("li", {}, h("div", { class: "q" }, `${a.column.toUpperCase()}: ${a.question}`),
          h("div", { class: "a" }, `${a.label} (${a.value})`))))
    : h("p", { class: "muted", id: "replay-answers" }, t.outcome === "aborted" ? "Not asked: the trial was aborted." : "Not answered (yet).");

  root.append(
    h("div", { class: "page-head" },
      // the trial's id (as in the URL and the trial table's ID column), then whose and which in the schedule
      h("h1", { id: "replay-title" }, `Trial #${t.trial_id}`, t.practice ? [" ", badge("practice")] : null),
      h("p", { class: "muted", id: "replay-subtitle" }, "participant ",
        h("span", { class: "mono", title: t.public_id }, shortId(t.public_id)), t.label ? ` (${t.label})` : "",
        ` · trial index ${t.index} in their schedule`,
        pair ? [" · a pair's drive", t.drive_trial_id != null ? [" (the shared record: ", h("a", { href: `#/trials/${t.drive_trial_id}` }, `trial #${t.drive_trial_id}`), ")"] : ""] : ""),
      outcomeBadge(t.outcome),
      h("div", { class: "actions" },
        h("a", { class: "btn", href: `#/studies/${t.study_id}/trials?participant=${t.public_id}` }, "This participant's trials"),
        h("a", { class: "btn", href: `#/studies/${t.study_id}/trials` }, "All trials"))),
    h("div", { class: "viewer" },
      h("section", {},
        h("div", { class: "panel" }, h("h2", {}, "Answers"), answers,
          t.response_time_s != null ? h("p", { class: "muted small" }, `answered in ${num(t.response_time_s, 1)} s`) : null),
        h("div", { class: "panel" }, h("h2", {}, "Outcome"), kv([
          ["Outcome", outcomeBadge(t.outcome)],
          ["Condition", pair ? `${t.road_length_m} m road, human partner (α ${t.alpha} on a takeover)`
            : `${t.road_length_m} m road, α ${t.alpha}`],
          ["Partner", h("span", { id: "replay-partner" }, partnerText(t))],
          [`Success (${sides})`, `${yesNo(t.human_success)} / ${yesNo(t.robot_success)}`],
          ["Merge time [s]", `${num(t.human_merge_time_s, 2)} / ${num(t.robot_merge_time_s, 2)}`],
          ["Reward", `${num(t.human_reward, 2)} / ${num(t.robot_reward, 2)}`],
          ["Duration", `${num(t.duration_s, 1)} s, ${frames.length} ticks`],
          ["Criticality", criticalityText(t)],
          ["Robot", h("span", { id: "replay-robot" }, robotText(t, pair))],
          ["Input", inputText(t)],
          ["Started", when(t.started_at, true)],
        ])),
        pair
          ? h("div", { class: "panel", id: "replay-pair" }, h("h2", {}, "The pair's cars"), kv([
            ["Car P1 (\"human\" car)", carWho(pair.human, pair.self === "human" ? "this participant" : "the partner")],
            ["Car P2 (\"robot\" car)", carWho(pair.robot, pair.self === "robot" ? "this participant" : "the partner")],
          ]))
          : null,
        h("div", { class: "panel" }, h("h2", {}, "At this tick"), tickInfo),
        // a pair's drive in which no robot took a car over has no estimate to show
        pair && !(d.ticks.estimate ?? []).some((x) => x)
          ? null
          : h("div", { class: "panel", id: "replay-estimate-panel" },
            h("h2", {}, "Robot's estimate of the participant's selfishness"), estimateCanvas,
            h("p", { class: "muted small" }, "posterior over αH; white: its mean, orange dashed: the robot's α")),
        h("div", { class: "panel" }, h("h2", {}, "Events"),
          d.events.length
            ? h("ul", { class: "small" }, d.events.map((e) => h("li", {}, `${when(e.at, true)} `, h("strong", {}, e.kind), e.detail ? `: ${e.detail}` : "")))
            : h("p", { class: "muted" }, "none"))),
      h("section", {},
        h("div", { class: "stage" }, canvas, hud, overlay),
        h("div", { class: "controls" }, play, speed, slider, time, camera, viewPick),
        h("p", { class: "muted small" }, "Space: play / pause · ← →: one tick"))),
  );

  function setPlaying(on) {
    if (on && state.pos >= tEnd) state.pos = t0;
    state.playing = on && frames.length > 1;
    play.textContent = state.playing ? "Pause" : "Play";
  }

  function showTick(i) {
    const k = d.ticks;
    if (!frames.length) return;
    fill(tickInfo, kv([
      ["Tick", `${k.tick[i]} (t = ${num(k.t[i], 1)} s)`],
      ...(pair
        ? [["Keys held by P1", h("span", { id: "replay-keys-p1", class: "mono" }, k.keys[i] || "none")],
          ["Keys held by P2", h("span", { id: "replay-keys-p2", class: "mono" },
            k.partner_keys?.[i] == null ? "robot drove" : k.partner_keys[i] || "none")]]
        : [["Keys held", k.keys[i] || "none"]]),
      ["Actions (human / robot)", `${k.human_action[i] ?? "–"} / ${k.robot_action[i] ?? "–"}`],
      ["Speed [km/h]", `${k.human_v[i] == null ? "–" : num(k.human_v[i] * 3.6, 0)} / ${k.robot_v[i] == null ? "–" : num(k.robot_v[i] * 3.6, 0)}`],
      ["Lane", `${k.human_lane[i] ?? "–"} / ${k.robot_lane[i] ?? "–"}`],
      ["Reward", `${num(k.human_reward[i], 2)} / ${num(k.robot_reward[i], 2)}`],
      ["Collision", k.collision[i] ? badge("collision", "bad") : "no"],
      ["Planner time", k.planner_elapsed_ms[i] == null ? "–" : `${num(k.planner_elapsed_ms[i], 1)} ms`],
      ["Safety layer", safetyText(k, i)],
      ["Estimate E[αH] / robot α", `${k.estimate_mean?.[i] == null ? "–" : num(k.estimate_mean[i], 2)} / ${k.robot_alpha?.[i] == null ? "–" : num(k.robot_alpha[i], 2)}`],
    ]));
    const post = k.estimate?.[i];
    if (post) estimate.draw(d.config.estimator_grid, post, k.estimate_mean[i], k.robot_alpha?.[i] ?? null);
  }

  let shownTick = -1;
  function frame(nowMs) {
    if (state.stopped) return;
    const dt = state.lastMs == null ? 0 : (nowMs - state.lastMs) / 1000;
    state.lastMs = nowMs;
    if (state.playing) {
      state.pos += dt * state.speed;
      if (state.pos >= tEnd) {
        state.pos = tEnd;
        setPlaying(false);
      }
      slider.value = String(state.pos);
    }
    const { frameA, frameB, alpha } = framesAtTime(frames, state.pos);
    const mode = camera.value;
    const f = view.draw(frameA, frameB, alpha, {
      nowMs,
      camera: mode === "whole" ? "whole" : "follow",
      follow: mode === "robot" ? "robot" : "human",
      labels,
    });
    const tNow = state.pos;
    time.textContent = `${num(tNow, 1)} / ${num(tEnd, 1)} s`;
    if (f) {
      hud.textContent = `t ${num(tNow, 1)} s · ${pair ? "P1" : "participant"} ${f.human ? num(f.human.v * 3.6, 0) + " km/h" : "left"} · ${pair ? "P2" : "robot"} ${f.robot ? num(f.robot.v * 3.6, 0) + " km/h" : "left"}`;
    }
    const rounded = frames.length ? (alpha < 0.5 ? frames.indexOf(frameA) : frames.indexOf(frameB)) : -1;
    if (rounded !== shownTick && rounded >= 0) {
      shownTick = rounded;
      showTick(rounded);
    }
    requestAnimationFrame(frame);
  }

  play.addEventListener("click", () => setPlaying(!state.playing));
  speed.addEventListener("change", () => (state.speed = Number(speed.value)));
  slider.addEventListener("input", () => (state.pos = Number(slider.value)));
  const onKey = (e) => {
    const tag = document.activeElement?.tagName;
    if (tag === "INPUT" && document.activeElement.type !== "range") return;
    if (tag === "SELECT" || tag === "TEXTAREA") return;
    if (e.key === " ") {
      e.preventDefault();
      setPlaying(!state.playing);
    } else if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
      setPlaying(false);
      const i = Math.max(0, Math.min(frames.length - 1, (shownTick < 0 ? 0 : shownTick) + (e.key === "ArrowRight" ? 1 : -1)));
      if (frames[i]) state.pos = frames[i].t;
      slider.value = String(state.pos);
    }
  };
  document.addEventListener("keydown", onKey);
  requestAnimationFrame(frame);
  return () => {
    state.stopped = true;
    document.removeEventListener("keydown", onKey);
    view.dispose();
  };
}
