// Watch a running session: the spectator socket gets the participant's own messages (hello, frame,
// countdown, paused), drawn with the participant page's renderer. Between trials it waits and
// reconnects when the participant's next trial starts. A pair's drive (human partners, issue 29): the other
// car is another participant's; each frame then carries both cars' held keys (spectators only).

import { jitter } from "/web/common/backoff.js";
import { EstimatePlot, FrameBuffer } from "/web/common/road.js";
import { SwitchableView } from "/web/common/viewswitch.js";
import { get } from "../api.js";
import { badge, fill, h, kv, num, shortId } from "../dom.js";
import { latenessText } from "./live.js";

const RECONNECT_MS = 2000;

export function render(root, [publicId]) {
  const canvas = h("canvas", { id: "spectator-canvas", role: "img", "aria-label": "The participant's road, live" });
  const overlay = h("div", { class: "overlay" }, h("div", { class: "box" }, "Connecting…"));
  const hud = h("div", { class: "hud", id: "spectator-hud" }, "");
  const camera = h(
    "select",
    { id: "camera" },
    h("option", { value: "human" }, "Follow the participant"),
    h("option", { value: "robot" }, "Follow the robot"),
    h("option", { value: "whole" }, "Whole road"),
  );
  const info = h("div", { id: "spectator-info" });
  // a pair's drive: whose car is whose, and the keys each participant holds now
  const pairInfo = h("div", { id: "spectator-pair", hidden: true });
  // the robot's estimate of the participant's selfishness: sent to spectators only, with each frame
  const estimateCanvas = h("canvas", { id: "spectator-estimate", class: "estimate-plot", width: 220, height: 110,
    role: "img", "aria-label": "The robot's estimate of the participant's selfishness" });
  const estimate = new EstimatePlot(estimateCanvas);
  // hidden in a pair's drive while no robot drives either car (nobody estimates then)
  const estimatePanel = h("div", { id: "spectator-estimate-panel" },
    h("h2", {}, "Robot's estimate of the participant's selfishness"), estimateCanvas,
    h("p", { class: "muted small" }, "posterior over αH; white: its mean, orange dashed: the robot's α"));
  const state = { ws: null, stopped: false, hello: null, timer: null, lastFrame: null, messages: 0, row: null };
  const view = new SwitchableView(canvas, null);
  const viewPick = viewSelect("spectator-view", view, (msg) => say(msg));
  let buffer = new FrameBuffer(0.2);

  root.append(
    h("div", { class: "page-head" },
      h("h1", {}, "Watching ", h("span", { class: "mono" }, shortId(publicId))),
      h("div", { class: "actions" }, h("a", { class: "btn", href: "#/live" }, "All live sessions"))),
    h("div", { class: "viewer" },
      h("section", { class: "panel" }, h("h2", {}, "Session"), info, pairInfo,
        h("div", { class: "controls" }, h("label", { class: "field" }, h("span", {}, "Camera"), camera),
          h("label", { class: "field" }, h("span", {}, "View"), viewPick)),
        estimatePanel),
      h("div", { class: "stage" }, canvas, hud, overlay)),
  );

  function say(text, big = false) {
    overlay.className = big ? "overlay big" : "overlay";
    fill(overlay, text ? (big ? text : h("div", { class: "box" }, text)) : "");
    overlay.hidden = !text;
  }

  function draw() {
    if (state.stopped) return;
    const { frameA, frameB, alpha } = buffer.sample();
    const mode = camera.value;
    const pair = isPair();
    const frame = view.draw(frameA, frameB, alpha, {
      camera: mode === "whole" ? "whole" : "follow",
      follow: mode === "robot" ? "robot" : "human",
      labels: pair ? { human: "P", robot: "P2" } : { human: "P", robot: "R" },
    });
    if (frame) {
      hud.textContent = `t ${num(frame.t, 1)} s · participant ${frame.human ? num(frame.human.v * 3.6, 0) + " km/h" : "left the road"}`
        + ` · ${pair ? "partner" : "robot"} ${frame.robot ? num(frame.robot.v * 3.6, 0) + " km/h" : "left the road"}`
        + (frame.distance_to_end_m != null ? ` · ${num(frame.distance_to_end_m, 0)} m to the end` : "");
    }
    requestAnimationFrame(draw);
  }

  function isPair() {
    return state.hello?.partner === "human" || state.row?.partner === "human";
  }

  /** A pair's drive: both participants (which car is whose) and the keys each holds in the last frame. */
  function showPair() {
    pairInfo.hidden = !isPair();
    camera.querySelector('option[value="robot"]').textContent = isPair() ? "Follow P2 (the partner)" : "Follow the robot";
    estimatePanel.hidden = isPair() && !state.lastFrame?.estimate;
    if (!isPair()) return;
    const keys = state.lastFrame?.keys ?? {};
    const held = (k) => (k == null ? "robot drives (participant left)" : k || "none");
    const other = state.row?.partner_public_id;
    fill(pairInfo, h("h2", {}, "Pair's drive"), kv([
      ["Partner", badge("human", "info")],
      ["Car P (watched)", [h("span", { class: "mono" }, shortId(publicId)), state.row ? ` · drives the "${state.row.car}" car` : ""]],
      ["Car P2 (partner)", other ? h("a", { class: "mono", href: `#/live/${other}` }, shortId(other)) : "–"],
      ["Keys held by P", h("span", { id: "keys-own", class: "mono" }, held(keys.human))],
      ["Keys held by P2", h("span", { id: "keys-partner", class: "mono" }, held(keys.robot))],
    ]));
  }

  function connect() {
    if (state.stopped) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/api/admin/live/${publicId}/ws`);
    state.ws = ws;
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      state.messages += 1;
      if (msg.type === "hello") {
        state.hello = msg;
        view.setConfig(msg);
        showPair();
        if (state.hello.view && !viewPick.dataset.touched) {
          // the participant's own view, until the experimenter picks one (VR: the same seat, on the screen)
          viewPick.value = msg.view === "vr" ? "first-person" : msg.view;
          viewPick.dispatchEvent(new Event("change"));
        }
        buffer = new FrameBuffer(msg.tick_s);
        say("");
      } else if (msg.type === "frame") {
        buffer.push(msg);
        state.lastFrame = msg;
        if (msg.keys) showPair();
        if (msg.estimate) estimate.draw(msg.estimate.grid, msg.estimate.posterior, msg.estimate.mean, msg.estimate.robot_alpha);
        if (msg.tick > 0) say("");
      } else if (msg.type === "countdown") {
        say(String(msg.seconds), true);
      } else if (msg.type === "paused") {
        say("The participant's connection dropped: the trial is paused.");
      } else if (msg.type === "error" && msg.code !== "not_live") {
        say(msg.message);
      }
    };
    ws.onclose = (event) => {
      if (state.stopped) return;
      if (event.code === 4401) {
        location.assign(`/admin/login?next=${encodeURIComponent("/admin")}${location.hash}`);
        return;
      }
      say(event.code === 1000 ? "Trial over. Waiting for the next trial…" : "Not driving right now. Waiting for a trial to start…");
      state.timer = setTimeout(waitForTrial, jitter(RECONNECT_MS));
    };
  }

  async function waitForTrial() {
    if (state.stopped) return;
    try {
      const rows = await get("/api/admin/live");
      if (rows.some((r) => r.public_id === publicId)) return connect();
    } catch {
      // keep waiting
    }
    state.timer = setTimeout(waitForTrial, jitter(RECONNECT_MS));
  }

  async function refreshInfo() {
    if (state.stopped) return;
    try {
      const row = (await get("/api/admin/live")).find((r) => r.public_id === publicId);
      state.row = row ?? null;
      showPair();
      fill(info, 
        row
          ? kv([
              ["Participant", h("span", { class: "mono" }, publicId)],
              ["Label", row.label ?? "–"],
              ["Study", row.study_id != null ? h("a", { href: `#/studies/${row.study_id}/dashboard` }, `#${row.study_id}`) : "–"],
              ["Trial", [`${row.trial_index + 1} of ${row.trials_total} `, row.practice ? badge("practice") : null]],
              ["Condition", row.partner === "human"
                ? `${row.road_length_m} m, human partner (α ${row.alpha} on a takeover)`
                : `${row.road_length_m} m, α ${row.alpha}`],
              ["Partner", row.partner === "human"
                ? ["another participant ", h("a", { class: "mono", href: `#/live/${row.partner_public_id}` }, shortId(row.partner_public_id))]
                : "the robot"],
              ["State", badge(row.state, row.state === "running" ? "live" : row.state === "paused" ? "warn" : "info")],
              ["Page", row.connected ? "connected" : badge("disconnected", "warn")],
              ["Tick lateness [ms]", [latenessText(row.lateness), h("span", { class: "muted small" }, " last / mean / max")]],
              ["Watching", String(row.spectators)],
            ])
          : h("p", { class: "muted" }, "Not driving right now (answering questions, between trials, or finished)."),
      );
    } catch {
      // shown again on the next beat
    }
    state.infoTimer = setTimeout(refreshInfo, 2000);
  }

  requestAnimationFrame(draw);
  connect();
  refreshInfo();
  return () => {
    state.stopped = true;
    clearTimeout(state.timer);
    clearTimeout(state.infoTimer);
    view.dispose();
    if (state.ws) state.ws.close(1000, "left the page");
  };
}

/** The "View" picker of the spectator and the replay: top-down or first-person (the participant's own
 * view is the default). `onError(text)` says why the first-person view cannot be shown here. */
export function viewSelect(id, view, onError) {
  const pick = h("select", { id, "aria-label": "View" },
    h("option", { value: "top-down" }, "Top-down"),
    h("option", { value: "first-person" }, "First-person (driver's seat)"));
  pick.addEventListener("change", (ev) => {
    if (ev.isTrusted) pick.dataset.touched = "1";
    view.setKind(pick.value).catch(() => {
      onError("The first-person view needs WebGL, which this browser does not offer.");
      pick.value = "top-down";
      view.setKind("top-down");
    });
  });
  return pick;
}
