// The page's own measurements of one drive (docs/protocol.md, "Client measurements"): the device
// (user agent, viewport, pixel ratio, time zone, keyboard or touch), the frame rate the page drew,
// the round trip to the server (ping/pong over the driving socket) and when the window lost focus or
// was hidden, and, in a first-person drive with the glance keys, the looks over the shoulder. Sent once,
// at the drive's end, to POST /api/p/{token}/trials/{index}/client.
//
// For the raw input log (issue 27) also: the page's time origin, the ping/pong round trips with the
// pong's server_time (the server estimates the clock offset from the fastest: server/db/inputlog.py)
// and every frame interval as a histogram of 1 ms bins.

const GAP_MS = 100; // a frame interval longer than this is a gap (the page stalled)
const MAX_INTERVALS = 100000;
const MAX_EVENTS = 200; // the server takes at most this many focus events
const MAX_CLOCK_PINGS = 30; // the server takes at most this many round trips: the fastest are sent
const FRAME_BIN_MAX_MS = 1000; // the histogram's last bin: 1000 ms and over
export const PING_EVERY_MS = 2000;

/** A touch screen without a mouse or other fine pointer: the study needs a keyboard (or a gamepad). */
export function touchOnly() {
  const touch = (navigator.maxTouchPoints ?? 0) > 0 || matchMedia("(pointer: coarse)").matches;
  return touch && !matchMedia("(any-pointer: fine)").matches;
}

function quantile(sorted, q) {
  if (!sorted.length) return null;
  const pos = (sorted.length - 1) * q;
  const lo = Math.floor(pos);
  const hi = Math.ceil(pos);
  return sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo);
}

const round = (v, digits = 3) => (v == null ? null : Math.round(v * 10 ** digits) / 10 ** digits);

export class ClientMeter {
  constructor() {
    this.t0 = performance.now();
    this.lastFrame = null;
    this.intervals = [];
    this.frameBins = new Map(); // 1 ms bin -> count, every interval (not capped like `intervals`)
    this.clockPings = []; // {sent_ms, server_time, received_ms}
    this.keyboardUsed = false;
    this.rtts = [];
    this.pings = new Map();
    this.pingId = 0;
    this.events = [];
    this.blurCount = 0;
    this.blurMs = 0;
    this.hiddenMs = 0;
    this.glances = null; // null: this drive has no glance keys; else the count of looks over a shoulder
    this.glanceMs = 0;
    this.glanceSince = null;
    this.blurSince = null; // only what happens during the drive counts (headless windows never focus)
    this.hiddenSince = null;
    this.onBlur = () => {
      this.blurCount += 1;
      if (this.blurSince == null) this.blurSince = performance.now();
      this._event("blur");
    };
    this.onFocus = () => {
      if (this.blurSince != null) this.blurMs += performance.now() - this.blurSince;
      this.blurSince = null;
      this._event("focus");
    };
    this.onVisibility = () => {
      if (document.visibilityState === "hidden") {
        if (this.hiddenSince == null) this.hiddenSince = performance.now();
        this._event("hidden");
      } else {
        if (this.hiddenSince != null) this.hiddenMs += performance.now() - this.hiddenSince;
        this.hiddenSince = null;
        this._event("visible");
      }
    };
    window.addEventListener("blur", this.onBlur);
    window.addEventListener("focus", this.onFocus);
    document.addEventListener("visibilitychange", this.onVisibility);
  }

  _event(kind) {
    if (this.events.length < MAX_EVENTS) {
      this.events.push({ kind, t_s: round((performance.now() - this.t0) / 1000) });
    }
  }

  frame(now) {
    if (this.lastFrame != null) {
      const dt = now - this.lastFrame;
      if (this.intervals.length < MAX_INTERVALS) this.intervals.push(dt);
      const bin = Math.min(FRAME_BIN_MAX_MS, Math.max(0, Math.floor(dt)));
      this.frameBins.set(bin, (this.frameBins.get(bin) ?? 0) + 1);
    }
    this.lastFrame = now;
  }

  key() {
    this.keyboardUsed = true;
  }

  /** This drive has glance keys: its glances are counted (0 if none). */
  glancesOn() {
    if (this.glances == null) this.glances = 0;
  }

  /** The driver's head turned over a shoulder (looking = true) or back to the road. */
  glance(looking) {
    if (this.glances == null) return;
    const now = performance.now();
    if (looking && this.glanceSince == null) {
      this.glances += 1;
      this.glanceSince = now;
    } else if (!looking && this.glanceSince != null) {
      this.glanceMs += now - this.glanceSince;
      this.glanceSince = null;
    }
  }

  /** The next ping message to send over the driving socket. */
  ping() {
    const id = this.pingId++;
    this.pings.set(id, performance.now());
    if (this.pings.size > 20) this.pings.delete(this.pings.keys().next().value); // lost answers
    return { type: "ping", id };
  }

  pong(id, serverTime) {
    const sent = this.pings.get(id);
    if (sent == null) return;
    this.pings.delete(id);
    const received = performance.now();
    this.rtts.push(received - sent);
    if (typeof serverTime === "number" && Number.isFinite(serverTime) && serverTime > 0) {
      this.clockPings.push({ sent_ms: round(sent), server_time: serverTime, received_ms: round(received) });
    }
  }

  /** The round trips for the clock offset: the fastest MAX_CLOCK_PINGS, in the order they were made. */
  _clockPings() {
    const rtt = (p) => p.received_ms - p.sent_ms;
    return [...this.clockPings].sort((a, b) => rtt(a) - rtt(b)).slice(0, MAX_CLOCK_PINGS)
      .sort((a, b) => a.sent_ms - b.sent_ms);
  }

  /** The body of POST .../client (ClientMeasurementsIn). */
  summary() {
    const now = performance.now();
    const blurMs = this.blurMs + (this.blurSince != null ? now - this.blurSince : 0);
    const hiddenMs = this.hiddenMs + (this.hiddenSince != null ? now - this.hiddenSince : 0);
    const frames = [...this.intervals].sort((a, b) => a - b);
    const rtts = [...this.rtts].sort((a, b) => a - b);
    const medianFrame = quantile(frames, 0.5);
    const slowFrame = quantile(frames, 0.95);
    return {
      user_agent: navigator.userAgent.slice(0, 512),
      viewport_w: window.innerWidth,
      viewport_h: window.innerHeight,
      device_pixel_ratio: window.devicePixelRatio || 1,
      tz_offset_min: new Date().getTimezoneOffset(),
      keyboard_used: this.keyboardUsed,
      touch_only: touchOnly(),
      frames: this.intervals.length + (this.lastFrame != null ? 1 : 0),
      fps_median: medianFrame ? round(1000 / medianFrame) : null,
      fps_p5: slowFrame ? round(1000 / slowFrame) : null,
      frame_gaps: this.intervals.filter((d) => d > GAP_MS).length,
      max_frame_gap_ms: frames.length ? round(frames[frames.length - 1]) : null,
      rtt_median_ms: round(quantile(rtts, 0.5)),
      rtt_max_ms: rtts.length ? round(rtts[rtts.length - 1]) : null,
      rtt_samples: rtts.length,
      blur_count: this.blurCount,
      blur_s: round(blurMs / 1000),
      hidden_s: round(hiddenMs / 1000),
      focus_events: this.events,
      glances: this.glances,
      glance_s: this.glances == null ? null
        : round((this.glanceMs + (this.glanceSince != null ? now - this.glanceSince : 0)) / 1000),
      time_origin_ms: round(performance.timeOrigin),
      clock_pings: this._clockPings(),
      frame_hist: [...this.frameBins.entries()].sort((a, b) => a[0] - b[0]),
    };
  }

  /** Send the summary for the trial (once); a refusal is logged, never shown to the participant. */
  send(token, trialIndex) {
    if (this.sent || trialIndex == null) return;
    this.sent = true;
    fetch(`/api/p/${encodeURIComponent(token)}/trials/${trialIndex}/client`, {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "application/json" },
      body: JSON.stringify(this.summary()),
      credentials: "same-origin",
      keepalive: true,
    }).then(
      (r) => (r.ok ? null : console.warn("client measurements not stored", r.status)),
      () => console.warn("client measurements not sent"),
    );
  }

  destroy() {
    window.removeEventListener("blur", this.onBlur);
    window.removeEventListener("focus", this.onFocus);
    document.removeEventListener("visibilitychange", this.onVisibility);
  }
}
