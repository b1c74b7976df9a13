// The driving step: the WebSocket of docs/protocol.md ("Driving"), the keyboard (and a wheel, pedals or a
// gamepad alongside it: web/participant/gamepad.js, the `input` message), and the render
// loop that draws the road at the display's frame rate: top-down with web/common/road.js, or from the
// driver's seat with web/common/firstperson.js (WebGL; loaded only when a trial's `hello` asks for
// the first-person view), or in a VR headset with web/common/vr.js (WebXR; a VR trial's drive runs only
// while the headset shows it: see _waitForVr). All draw the same interpolated frames (FrameBuffer).
//
// Test hook: with `debug=view` in the page's query string, `window.__driveDebug` gives the view
// drawing now, the frame it drew last, `onDraw` (a function called right after every picture drawn,
// with { sample, now, frame }: the interpolation drawn, its clock and the frame) and draw(sample,
// nowMs), which draws a sample at once at the clock given (the indicator's blink is a function of
// that clock). From `onDraw` a test reads the picture in the very task that drew it, on the frame
// where what it checks holds, however slowly the machine runs. `gamepad` gives the key events the
// gamepad made ({key, down, t_ms} as sent), whether it drove (`used`), its `mapping` and `connected`
// (tests/browser/test_gamepad.py). Nothing is exposed without the flag.

import { jitter } from "/web/common/backoff.js";
import { FrameBuffer } from "/web/common/road.js";
import { DriveSound } from "/web/common/sound.js"; // the protocol's [view] sound: engine and indicator tick
import { SwitchableView } from "/web/common/viewswitch.js";
import { h } from "./dom.js";
import { formatMetres, formatNumber, formatSpeedKmh, N_, t } from "./i18n.js";
import { KeySender, arrowOf, eventTime } from "./keys.js";
import { GAMEPAD_TEXT, GamepadInput, InputMerger, mappingFor } from "./gamepad.js"; // wheels, pedals, gamepads
import { createStore } from "./store.js";
import { ClientMeter, PING_EVERY_MS } from "./measure.js";

const RECONNECT_DELAYS_MS = [500, 1000, 2000, 4000, 5000];
const SILENCE_TIMEOUT_MS = 5000; // no message for this long on an open socket: treat it as dead
const CONNECT_TIMEOUT_MS = 8000; // no hello this long after opening a connection: try again
const RESTORED_BANNER_MS = 4000;
const END_MESSAGE_MS = 1200; // how long the end-of-drive message shows before the next step
const COUNTDOWN_FALLBACK_MS = 1600;
const GO_MS = 700;
const VIEW_LABELS = {
  "top-down": N_("Top-down view of the road: your white car and the other car"),
  "first-person": N_("View from the driver's seat of your car: the road ahead through the windscreen and the side "
    + "windows, the other car, three mirrors and the speedometer"),
  vr: N_("The drive is shown in a VR headset; on the screen, the view from the driver's seat of your car"),
};
// the view named on screen at every drive (below the road, where it covers nothing)
const VIEW_NAMES = {
  "top-down": N_("View: from above the road"),
  "first-person": N_("View: from the driver's seat"),
  vr: N_("View: from the driver's seat, in the VR headset"),
};
const GLANCE_KEYS = { KeyA: "left", KeyD: "right" }; // by position on the keyboard, whatever its layout

// What ended the drive, in words true for every way it can end: nothing here says whether anyone
// reached their lane ("completed" only means both cars have passed the end of the road).
const END_TITLE = N_("The drive is over");
const OUTCOME_TEXT = {
  completed: N_("Both cars have passed the end of the road."),
  collision: N_("The cars touched."),
  timeout: N_("The time for this drive ran out."),
};
// the server's reasons for a pause (docs/protocol.md, `paused`), said in the participant's language
const PAUSE_REASONS = {
  "connection lost": N_("connection lost"),
  "partner connection lost": N_("the other participant's connection was lost"),
};

// A human-partner drive's socket carries its study's pair route (the state's `pair_route`): a proxy in
// front of several nodes sends every socket of one route to one node, whose lobby pairs them
// (deploy/nginx/merge-study.conf). The server itself does not read it.
function wsUrl(token, pairRoute) {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const query = pairRoute ? `?pair=${encodeURIComponent(pairRoute)}` : "";
  return `${scheme}://${location.host}/ws/p/${encodeURIComponent(token)}${query}`;
}

/**
 * createDriveView({ token, state, title, onHello, onTrialOver, onStateNeeded, onEnd })
 *   onHello(hello)        every hello (the trial index may change after an aborted trial)
 *   onTrialOver(trialIdx) the drive ended (trial_end or close 1000): fetch the state
 *   onStateNeeded()       the server says this is not the driving step (4409): fetch the state
 *   onEnd(kind)           "finished" (4410) or "invalid" (4404)
 * returns { el, focusTarget, destroy() }
 */
export function createDriveView(options) {
  const session = new DriveSession(options);
  return { el: session.el, focusTarget: session.titleEl, destroy: () => session.destroy() };
}

class DriveSession {
  constructor({ token, state, title, onHello, onTrialOver, onStateNeeded, onEnd }) {
    this.token = token;
    this.trialIndex = state?.trial_index ?? null;
    this.pairRoute = state?.pair_route ?? null;
    this.callbacks = { onHello, onTrialOver, onStateNeeded, onEnd };
    this.ws = null;
    this.hello = null;
    this.everConnected = false;
    this.lost = false;
    this.paused = false;
    this.over = false;
    this.stopped = false;
    this.destroyed = false;
    this.reconnectAttempt = 0;
    this.timers = {};
    this.countdownTick = null;
    this.hud = { distance: null, speed: null };
    this.meter = new ClientMeter();

    this._build(title);
    this.view = new SwitchableView(this.canvas, null, VIEW_LABELS);
    this.lastFrame = null;
    this.sound = null; // web/common/sound.js, made at the hello when the protocol's [view] sound is on
    this.onDrawn = null; // test hook only (debug=view): called after every picture drawn
    if (new URLSearchParams(location.search).get("debug") === "view") {
      const session = this;
      window.__driveDebug = {
        owner: session,
        get view() { return session.view.view; },
        get viewKind() { return session.view.kind; },
        get frame() { return session.lastFrame; },
        get over() { return session.over || session.destroyed; },
        get sound() { return session.sound?.state ?? null; }, // null: no sound (no AudioContext made)
        get onDraw() { return session.onDrawn; },
        set onDraw(fn) { session.onDrawn = typeof fn === "function" ? fn : null; },
        // the gamepad's part: the events it made (as sent), whether it drove, the mapping in use
        get gamepad() {
          return { events: session.padEvents, used: session.padUsed, mapping: session.padMapping,
            connected: !!session.gamepad?.pad };
        },
        draw(sample, nowMs) { return session.view.draw(sample.frameA, sample.frameB, sample.alpha, { nowMs }); },
      };
    }
    this.buffer = new FrameBuffer(0.2);
    this.keys = new KeySender((msg) => this._send(msg), { maxPerSecond: 30 });
    this.input = new InputMerger(this.keys); // the keyboard, a gamepad and a VR controller into one held set
    this._bindInput();
    this._bindGamepad();
    this.raf = requestAnimationFrame(this._render);
    this.vrGate = false; // a VR trial: the socket is open only while the headset shows the drive
    if (state?.view === "vr") this._waitForVr(null);
    else this._connect();
  }

  // --- DOM ---

  _build(title) {
    this.titleEl = h("h1", { class: "visually-hidden", id: "drive-title", tabindex: "-1" }, title);
    this.distanceEl = h("span", { class: "hud-value", id: "hud-distance" }, "—");
    this.speedEl = h("span", { class: "hud-value", id: "hud-speed" }, "—");
    const hud = h(
      "div",
      { class: "hud", id: "hud" },
      h("p", { class: "hud-row" }, h("span", { class: "hud-label" }, t("Distance to the end of the road:"), " "), this.distanceEl),
      h("p", { class: "hud-row" }, h("span", { class: "hud-label" }, t("Speed:"), " "), this.speedEl),
    );
    this.hudEl = hud;
    this.canvas = h("canvas", { id: "road", role: "img" });
    // the countdown, banner and message are seen; a screen reader hears them from #drive-live (_announce)
    this.countdownEl = h("div", { class: "countdown", id: "countdown", hidden: true });
    this.bannerEl = h("div", { class: "banner", id: "banner", hidden: true });
    this.messageEl = h("div", { class: "drive-message", id: "drive-message", hidden: true });
    // the drive's state changes, said by a screen reader as they happen: the countdown, "Go!", a lost and
    // a restored connection, the end (one live region, always in the page: a hidden one is not heard)
    this.liveEl = h("p", { class: "visually-hidden", id: "drive-live", "aria-live": "assertive", "aria-atomic": "true" });
    this.stageEl = h("div", { class: "stage" }, this.canvas, hud, this.bannerEl, this.countdownEl, this.messageEl);
    this.viewNameEl = h("span", { class: "hint-item hint-view", id: "drive-view-name" });
    this.glanceHintEl = h(
      "span",
      { class: "hint-item", id: "drive-glance-hint", hidden: true },
      h("kbd", {}, "A"), " ", h("kbd", {}, "D"), " ", t("look over your shoulder"),
    );
    this.padHintEl = h(
      "span",
      { class: "hint-item", id: "drive-gamepad-hint", hidden: true },
      `${t(GAMEPAD_TEXT.hintWheel)}: ${t(GAMEPAD_TEXT.hintChangeLane)} · ${t(GAMEPAD_TEXT.hintPedals)}: ${t(GAMEPAD_TEXT.hintSpeed)}`,
    );
    const hint = h(
      "p",
      { class: "hint", id: "drive-hint" },
      this.viewNameEl,
      h("span", { class: "hint-item" }, h("kbd", {}, "↑"), " ", t("faster")),
      h("span", { class: "hint-item" }, h("kbd", {}, "↓"), " ", t("slower")),
      h("span", { class: "hint-item" }, h("kbd", {}, "←"), " ", h("kbd", {}, "→"), " ", t("change lane")),
      this.glanceHintEl,
      this.padHintEl,
    );
    this.el = h("section", { class: "drive", "aria-labelledby": "drive-title" }, this.titleEl, this.liveEl, this.stageEl, hint);
    this._showMessage(t("Connecting to the drive…"), "quiet");
  }

  /** Draw with the view the trial asks for (a new canvas when it changes). */
  async _useView(kind, hello) {
    this.view.setConfig(hello);
    try {
      await this.view.setKind(kind);
    } catch (err) {
      console.warn("the view could not start", err);
      this._showMessage(t("This drive cannot be shown in this browser"), "stop",
        t("It needs WebGL (3D graphics). Please contact the experimenter."));
    }
    this.canvas = this.view.canvas;
    this._viewShown(this.view.kind, hello);
  }

  /** Name the view on screen, offer the glance keys where the view has them, and lay the overlays out
   * for it: in the first-person view they go in the zones the view leaves free of mirrors. */
  _viewShown(kind, hello) {
    const fp = kind !== "top-down";
    this.viewNameEl.textContent = t(VIEW_NAMES[kind] ?? VIEW_NAMES["first-person"]);
    // in a VR headset the participant turns their own head: no glance keys there
    this.glanceOn = fp && kind !== "vr" && (hello?.view_options?.glance ?? true);
    this.glanceHintEl.hidden = !this.glanceOn;
    if (this.glanceOn) this.meter.glancesOn();
    this.stageEl.classList.toggle("stage-fp", fp);
    this.overlayKey = null;
    if (!fp) for (const el of this._overlays()) el.removeAttribute("style");
  }

  _overlays() {
    return [this.hudEl, this.countdownEl, this.bannerEl, this.messageEl];
  }

  /**
   * First-person: put each overlay in its zone (web/common/firstperson.js, pictureLayout), wrapped to
   * the zone's width and scaled down until it fits, so that no window size lets one cover a mirror or
   * the speedometer. Done again only when the picture's size or an overlay's text changed.
   */
  _layoutOverlays() {
    const zones = this.view.kind !== "top-down" ? this.view.view?.zones : null;
    if (!zones) return;
    const size = this.view.view._size;
    const key = `${size?.w}x${size?.h}|${this.hudEl.textContent}|${this.countdownEl.textContent}|`
      + `${this.countdownEl.hidden}|${this.bannerEl.textContent}|${this.bannerEl.hidden}|${this.messageEl.textContent}|${this.messageEl.hidden}`;
    if (key === this.overlayKey) return;
    this.overlayKey = key;
    // the countdown pops in at 1.25 times its size (style.css, @keyframes pop)
    const place = [
      [this.hudEl, zones.hud, "bottom-left", 1],
      [this.bannerEl, zones.banner, "centre", 1],
      [this.countdownEl, zones.centre, "centre", 1.25],
      [this.messageEl, zones.centre, "centre", 1],
    ];
    for (const [el, zone, align, grow] of place) {
      if (el.hidden) continue;
      el.style.maxWidth = `${Math.max(1, zone.w)}px`;
      el.style.scale = "1";
      const w = el.offsetWidth;
      const hgt = el.offsetHeight;
      const k = Math.min(1, zone.w / (w * grow), zone.h / (hgt * grow));
      // scaled about its centre (transform-origin: center): the centre goes where the box must be
      const cx = align === "centre" ? zone.x + zone.w / 2 : zone.x + (k * w) / 2;
      const cy = align === "centre" ? zone.y + zone.h / 2 : zone.y + zone.h - (k * hgt) / 2;
      el.style.left = `${cx - w / 2}px`;
      el.style.top = `${cy - hgt / 2}px`;
      el.style.scale = String(k);
    }
  }

  /** A VR trial is driven only in the headset (docs/protocol.md, "Views"): the socket, and so the drive,
   * opens when the participant enters VR and closes when they leave it (the server pauses the drive
   * until they are back); where VR cannot start, the view's panel says why and the drive never starts. */
  async _waitForVr(hello) {
    this.vrGate = true;
    this._dropSocket();
    clearInterval(this.pingTimer);
    this._hideCountdown();
    await this._useView("vr", hello);
    const vr = this.view.kind === "vr" ? this.view.view : null;
    if (!vr || this.destroyed) return;
    this._hideMessage();
    vr.onControl = (key, down) => this.input.set("vr", key, down); // a controller's thumbstick
    vr.onPresentingChange = (on) => {
      if (on) this._connect();
      else if (!this.over) {
        this._releaseAll();
        this._dropSocket();
        clearTimeout(this.timers.reconnect);
        this._hideCountdown();
      }
    };
    if (vr.presenting) this._connect();
  }

  /** Say `text` to a screen reader (#drive-live); the same words again are said again. */
  _announce(text) {
    if (!text || !this.liveEl) return;
    this.liveEl.textContent = this.liveEl.textContent === text ? `${text}\u00a0` : text;
  }

  _showBanner(text, kind = "warn") {
    clearTimeout(this.timers.banner);
    if (this.bannerEl.hidden || this.bannerEl.textContent !== text) this._announce(text); // not again as it turns green
    this.bannerEl.textContent = text;
    this.bannerEl.className = `banner banner-${kind}`;
    this.bannerEl.hidden = false;
  }

  _hideBanner() {
    clearTimeout(this.timers.banner);
    this.bannerEl.hidden = true;
  }

  _flashBanner(text, kind, ms) {
    this._showBanner(text, kind);
    this.timers.banner = setTimeout(() => {
      this.bannerEl.hidden = true;
    }, ms);
  }

  _showMessage(text, kind = "normal", detail = null) {
    delete this.messageEl.dataset.reason;
    this._announce(detail ? `${text}${/[.!?…。]$/.test(text) ? "" : "."} ${detail}` : text);
    this.messageEl.replaceChildren(
      h("p", { class: "drive-message-title" }, text),
      detail ? h("p", { class: "drive-message-detail" }, detail) : null,
    );
    this.messageEl.className = `drive-message drive-message-${kind}`;
    this.messageEl.hidden = false;
  }

  _hideMessage() {
    this.messageEl.hidden = true;
  }

  _showCountdown(text, go = false) {
    this._announce(text);
    this.countdownEl.textContent = text;
    this.countdownEl.classList.toggle("countdown-go", go);
    this.countdownEl.hidden = false;
    // Restart the entrance animation for each number.
    this.countdownEl.classList.remove("countdown-pop");
    void this.countdownEl.offsetWidth;
    this.countdownEl.classList.add("countdown-pop");
  }

  _hideCountdown() {
    clearTimeout(this.timers.countdown);
    this.countdownEl.hidden = true;
    this.countdownTick = null;
  }

  _go() {
    // The first frame after the countdown: the drive is moving.
    clearTimeout(this.timers.countdown);
    this.countdownTick = null;
    this._showCountdown(t("Go!"), true);
    this.timers.countdown = setTimeout(() => this._hideCountdown(), GO_MS);
    if (this.paused) {
      this.paused = false;
      if (!this.restoredShown) this._hideBanner();
      else if (!this.bannerEl.hidden) this._flashBanner(this.bannerEl.textContent, "ok", 1500);
    }
  }

  // --- rendering ---

  _render = (now) => {
    if (this.destroyed || this.over) return; // after the end the last picture stays, still
    this.raf = this.view.requestFrame(this._render); // VR: the headset's frames (web/common/vr.js)
    this.meter.frame(now);
    const sample = this.buffer.sample(now);
    const frame = this.view.draw(sample.frameA, sample.frameB, sample.alpha, { nowMs: now });
    this.lastFrame = frame;
    this.sound?.update(frame, now);
    this._updateHud(frame);
    this._layoutOverlays();
    if (this.onDrawn) this.onDrawn({ sample, now, frame });
  };

  _updateHud(frame) {
    let distance = "—";
    let speed = "—";
    if (frame) {
      if (frame.distance_to_end_m != null) distance = formatMetres(Math.max(0, frame.distance_to_end_m));
      if (frame.human) speed = formatSpeedKmh(frame.human.v * 3.6);
      else distance = formatMetres(0);
    }
    if (distance !== this.hud.distance) this.distanceEl.textContent = this.hud.distance = distance;
    if (speed !== this.hud.speed) this.speedEl.textContent = this.hud.speed = speed;
  }

  // --- keyboard ---

  _bindInput() {
    this.onKeyDown = (e) => {
      if (this._glanceKey(e, true)) return;
      const key = arrowOf(e);
      if (!key || e.altKey || e.ctrlKey || e.metaKey) return;
      e.preventDefault(); // the page must not scroll
      this.meter.key();
      this.input.set("keyboard", key, true, eventTime(e)); // a held key's repeats change nothing and send nothing
    };
    this.onKeyUp = (e) => {
      if (this._glanceKey(e, false)) return;
      const key = arrowOf(e);
      if (!key) return;
      e.preventDefault();
      this.input.set("keyboard", key, false, eventTime(e));
    };
    this.onBlur = () => {
      this._releaseAll();
      this._endGlances();
    };
    this.onVisibility = () => {
      if (document.visibilityState === "hidden") {
        this._releaseAll();
        this._endGlances();
      }
    };
    this.onOnline = () => {
      if (this.timers.reconnect != null && !this.ws) {
        clearTimeout(this.timers.reconnect);
        this.timers.reconnect = null;
        this._connect();
      }
    };
    window.addEventListener("keydown", this.onKeyDown, true);
    window.addEventListener("keyup", this.onKeyUp, true);
    window.addEventListener("blur", this.onBlur);
    document.addEventListener("visibilitychange", this.onVisibility);
    window.addEventListener("online", this.onOnline);
  }

  /** A glance key (A, D) held or let go: the head turns over that shoulder (first-person only). */
  _glanceKey(e, down) {
    const side = GLANCE_KEYS[e.code];
    if (!side || !this.glanceOn || e.altKey || e.ctrlKey || e.metaKey) return false;
    e.preventDefault();
    if (e.repeat) return true;
    this.glancing = { ...(this.glancing ?? {}), [side]: down };
    this.view.view?.setGlance?.(side, down);
    this.meter.glance(Object.values(this.glancing).some(Boolean));
    return true;
  }

  _endGlances() {
    for (const side of Object.keys(this.glancing ?? {})) this.view.view?.setGlance?.(side, false);
    this.glancing = {};
    this.meter.glance(false);
  }

  /** Let go of every key, from every source (the window lost focus); a gamepad still turned or pressed
   * takes its keys again at its next reading. */
  _releaseAll() {
    this.input.releaseAll();
    this.gamepad?.reset();
  }

  // --- gamepad (web/participant/gamepad.js) ---

  /** A wheel, pedals or a gamepad: its keys join the keyboard's. The trial's device is "gamepad" once
   * the pad has pressed a key of the drive (the `input` message, docs/protocol.md), else "keyboard". */
  _bindGamepad() {
    this.padUsed = false;
    this.padMapping = null;
    this.padEvents = []; // what the pad sent (the test hook shows them)
    const store = createStore(this.token ?? "none");
    this.gamepad = new GamepadInput({
      getMapping: (pad) => mappingFor(store, pad),
      onConnect: (pad) => {
        this.padHintEl.hidden = !pad;
        if (!this.padUsed) this._sendInput(); // the mapping of the pad now connected (null: it went away)
      },
      onKey: (key, down, tMs) => {
        if (this.over || this.destroyed) return;
        if (!this.input.set("gamepad", key, down, tMs)) return;
        this.padEvents.push({ key, down, t_ms: this.keys.lastEventMs });
        if (down && !this.padUsed) {
          this.padUsed = true;
          this.padMapping = this.gamepad.mapping;
          this._sendInput();
        }
      },
    });
  }

  /** Tell the server what this trial is driven with (after every hello, and when it changes). */
  _sendInput() {
    const mapping = this.padUsed ? this.padMapping : this.gamepad?.mapping ?? null;
    return this._send({ type: "input", device: this.padUsed ? "gamepad" : "keyboard", mapping });
  }

  _send(message) {
    const ws = this.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN || !this.hello) return false;
    try {
      ws.send(JSON.stringify(message));
      return true;
    } catch {
      return false;
    }
  }

  // --- connection ---

  _connect() {
    if (this.destroyed || this.stopped || this.over) return;
    if (this.vrGate && !this.view.presenting) return; // VR: not before the headset shows the drive
    this.timers.reconnect = null;
    this.hello = null;
    let ws;
    try {
      ws = new WebSocket(wsUrl(this.token, this.pairRoute));
    } catch {
      this._scheduleReconnect();
      return;
    }
    this.ws = ws;
    ws.addEventListener("message", (ev) => this._onMessage(ws, ev));
    ws.addEventListener("close", (ev) => this._onClose(ws, ev));
    this._armWatchdog(CONNECT_TIMEOUT_MS);
  }

  _armWatchdog(ms) {
    clearTimeout(this.timers.watchdog);
    this.timers.watchdog = setTimeout(() => this._onSilence(), ms);
  }

  _onSilence() {
    // A socket that says nothing may be dead without the browser noticing: drop it and reconnect.
    const ws = this.ws;
    if (!ws || this.quiet || this.over) return;
    this._dropSocket();
    this._scheduleReconnect();
  }

  _dropSocket() {
    const ws = this.ws;
    this.ws = null; // its late events are ignored
    clearTimeout(this.timers.watchdog);
    if (ws) {
      try {
        ws.close();
      } catch {
        /* already closing */
      }
    }
  }

  _onMessage(ws, ev) {
    if (ws !== this.ws || this.destroyed) return;
    let msg;
    try {
      msg = JSON.parse(ev.data);
    } catch {
      return;
    }
    // While paused the server may be silent for as long as its grace period; otherwise it talks
    // at least once a second (frames at 5 Hz, countdown steps).
    this.quiet = msg?.type === "paused";
    if (this.quiet || this.over) clearTimeout(this.timers.watchdog);
    else this._armWatchdog(SILENCE_TIMEOUT_MS);
    switch (msg?.type) {
      case "hello":
        this._onHello(msg);
        break;
      case "frame":
        this._onFrame(msg);
        break;
      case "countdown":
        this._onCountdown(msg);
        break;
      case "paused":
        this._onPaused(msg);
        break;
      case "trial_end":
        this._finish(msg.outcome, msg.next_step);
        break;
      case "lobby": // human partners (issue 29): waiting for another participant
        this._onLobby(msg);
        break;
      case "partner": // nobody came within the lobby's timeout: this drive is with the computer's car
        this._hideMessage();
        this._flashBanner(t("No other participant came: you drive with the computer-driven car."), "ok",
          RESTORED_BANNER_MS + 2000);
        break;
      case "partner_left":
        this._showBanner(msg.then === "robot"
          ? t("The other participant has left. The computer drives their car now; please drive on.")
          : t("The other participant has left. This drive ends here."), "warn");
        break;
      case "pong":
        this.meter.pong(msg.id, msg.server_time);
        break;
      case "error":
        // The close that follows decides what to do; keep the reason for debugging.
        console.warn("server error message", msg.code, msg.message);
        this.lastErrorCode = msg.code;
        break;
      default:
        break;
    }
  }

  /** The lobby's wait (docs/protocol.md, `lobby`): how long, how many wait, the timeout. */
  _onLobby(msg) {
    this.lobbyWaiting = msg;
    this._showMessage(
      t("Waiting for another participant to drive the other car…"),
      "quiet",
      t("Waiting for {seconds} s ({count} waiting). If nobody comes within {timeout} s, you drive with the computer-driven car.",
        { seconds: formatNumber(Math.round(msg.waiting_s)), count: formatNumber(msg.waiting),
          timeout: formatNumber(Math.round(msg.timeout_s)) }),
    );
  }

  _onHello(hello) {
    if (hello.view === "vr" && !this.view.presenting) return void this._waitForVr(hello); // only in the headset
    this.vrGate = hello.view === "vr";
    const newTrial = this.trialIndex != null && hello.trial_index !== this.trialIndex;
    const wasLost = this.lost;
    this.hello = hello;
    this.everConnected = true;
    this.lost = false;
    this.reconnectAttempt = 0;
    this.trialIndex = hello.trial_index;
    if (hello.view_options?.sound && !this.sound && !this.over) this.sound = new DriveSound();
    this._useView(["first-person", "vr"].includes(hello.view) ? hello.view : "top-down", hello);
    this.buffer = new FrameBuffer(hello.tick_s ?? 0.2);
    this._hideMessage();
    this._hideCountdown();
    this.paused = false;
    this.restoredShown = false;
    this.reachedEnd = false;
    if (newTrial) {
      this._flashBanner(
        t("The last drive was stopped because the connection was lost. A new drive starts after the countdown."),
        "ok",
        RESTORED_BANNER_MS + 2000,
      );
    } else if (hello.resumed) {
      this._flashBanner(t("Connection restored — the drive continues after the countdown"), "ok", RESTORED_BANNER_MS);
      this.restoredShown = true;
    } else if (wasLost) {
      this._hideBanner();
    }
    if (hello.partner === "human" && !hello.resumed) {
      this._flashBanner(t("Another participant drives the other car in this drive."), "ok", RESTORED_BANNER_MS + 2000);
    }
    this.callbacks.onHello?.(hello);
    clearInterval(this.pingTimer);
    this._send(this.meter.ping()); // the round trip to the server, measured all through the drive
    this.pingTimer = setInterval(() => this._send(this.meter.ping()), PING_EVERY_MS);
    if (newTrial) {
      this.keys.unsent = []; // key events of the drive that was stopped are not this one's
      this.padUsed = false; // nor is its device
      this.padMapping = null;
    }
    this._sendInput(); // the device and its mapping (a gamepad that drove, else the keyboard)
    this.keys.resync(); // the server may still think a key is held from before the drop
  }

  _onFrame(frame) {
    this.buffer.push(frame, performance.now());
    if (frame.human === null && !this.reachedEnd && !this.over) {
      // The participant's car has left the road; the other car may still be driving.
      this.reachedEnd = true;
      this._showMessage(
        t("You have passed the end of the road"),
        "quiet",
        frame.robot ? t("The drive goes on until the other car has passed it too, or the time is up.") : t("The drive ends in a moment."),
      );
    }
    if (this.countdownTick != null && frame.tick > this.countdownTick) this._go();
  }

  _onCountdown(msg) {
    this.countdownTick = this.buffer.latest?.tick ?? -1;
    this._showCountdown(formatNumber(msg.seconds));
    clearTimeout(this.timers.countdown);
    // the number goes after a while even if the drive is slow to move; "Go!" still comes with the
    // first frame that moves (countdownTick stays set for it)
    this.timers.countdown = setTimeout(() => { this.countdownEl.hidden = true; }, COUNTDOWN_FALLBACK_MS);
  }

  _onPaused(msg) {
    this.paused = true;
    if (this.restoredShown && !this.bannerEl.hidden) {
      // Just reconnected: "Connection restored — … after the countdown" already says it all; keep
      // it up until the drive moves again.
      clearTimeout(this.timers.banner);
      return;
    }
    const reason = PAUSE_REASONS[msg.reason];
    this._showBanner(reason ? t("The drive is paused ({reason}). It continues after a countdown.", { reason: t(reason) })
      : t("The drive is paused. It continues after a countdown."), "warn");
  }

  _onClose(ws, ev) {
    if (ws !== this.ws || this.destroyed) return;
    this.ws = null;
    clearTimeout(this.timers.watchdog);
    if (this.over) return;
    switch (ev.code) {
      case 1000: // trial over
        this._finish(null);
        return;
      case 4000: // replaced by a newer connection: do not fight over it
        this.stopped = true;
        this._releaseAll();
        this._hideCountdown();
        this._hideBanner();
        this._showMessage(
          t("This study is open in another tab or window. Please continue there."),
          "stop",
          t("You can close this tab."),
        );
        return;
      case 4409: // not the driving step (any more)
        this.stopped = true;
        this.callbacks.onStateNeeded?.();
        return;
      case 4410:
        this.stopped = true;
        this.callbacks.onEnd?.("finished");
        return;
      case 4411: // withdrawn (in another tab) or the data deleted: the state says which
        this.stopped = true;
        this.callbacks.onStateNeeded?.();
        return;
      case 4404:
        this.stopped = true;
        this.callbacks.onEnd?.("invalid");
        return;
      case 1013: // try again later: this node has no session worker free (error "busy"), or the drive
        // runs on another node; reconnect on the jittered back-off, so that waiting pages spread out
        this._scheduleReconnect(this.lastErrorCode === "busy");
        return;
      default: // network drop (1006), server failure (1011), restarts: reconnect
        this._scheduleReconnect();
    }
  }

  _scheduleReconnect(busy = false) {
    if (this.destroyed || this.stopped || this.over) return;
    this.lost = true;
    this.paused = false;
    this.quiet = false;
    this.lastErrorCode = null;
    this._hideCountdown();
    // The held keys are kept (keyboard events still arrive) and re-sent after the next hello.
    if (busy) {
      // Not a connection problem: the server is full for the moment. Say so plainly; the page keeps trying.
      this._hideBanner();
      this._showMessage(
        t("Many people are driving right now"),
        "quiet",
        t("Your drive starts as soon as a place is free. Please keep this page open."),
      );
      this.messageEl.dataset.reason = "busy";
    } else if (this.everConnected) {
      this._hideMessage();
      this._showBanner(t("Connection lost — trying to reconnect…"), "warn");
    } else if (this.reconnectAttempt >= 1) {
      this._showMessage(t("Connecting to the drive…"), "quiet");
      this._showBanner(t("Connection problem — trying to reconnect…"), "warn");
    }
    const delay = jitter(RECONNECT_DELAYS_MS[Math.min(this.reconnectAttempt, RECONNECT_DELAYS_MS.length - 1)]);
    this.reconnectAttempt += 1;
    clearTimeout(this.timers.reconnect);
    this.timers.reconnect = setTimeout(() => this._connect(), delay);
  }

  _finish(outcome, nextStep = "questions") {
    if (this.over) return;
    this.over = true;
    this.hello = null; // nothing more is sent on this socket
    clearInterval(this.pingTimer);
    this._endGlances();
    this.meter.send(this.token, this.trialIndex);
    clearTimeout(this.timers.watchdog);
    this.keys.destroy();
    this.gamepad.destroy();
    this._hideCountdown();
    this._hideBanner();
    this.view.cancelFrame(this.raf);
    this.sound?.stop();
    const next = nextStep === "questions" ? t("Next: two short questions.") : null;
    const why = OUTCOME_TEXT[outcome] ? t(OUTCOME_TEXT[outcome]) : null;
    this._showMessage(t(END_TITLE), "normal", [why, next].filter(Boolean).join(" ") || null);
    const trialIndex = this.trialIndex;
    this.timers.finish = setTimeout(() => this.callbacks.onTrialOver?.(trialIndex), END_MESSAGE_MS);
  }

  destroy() {
    if (this.destroyed) return;
    this.destroyed = true;
    this.view.cancelFrame(this.raf);
    clearInterval(this.pingTimer);
    this.meter.destroy();
    this.sound?.stop();
    this.view.dispose();
    if (window.__driveDebug?.owner === this) delete window.__driveDebug;
    for (const t of Object.values(this.timers)) clearTimeout(t);
    window.removeEventListener("keydown", this.onKeyDown, true);
    window.removeEventListener("keyup", this.onKeyUp, true);
    window.removeEventListener("blur", this.onBlur);
    document.removeEventListener("visibilitychange", this.onVisibility);
    window.removeEventListener("online", this.onOnline);
    this.keys.destroy();
    this.gamepad.destroy();
    const ws = this.ws;
    this.ws = null;
    if (ws && ws.readyState <= WebSocket.OPEN) {
      try {
        ws.close(1000, "page moved on");
      } catch {
        /* ignore */
      }
    }
  }
}
