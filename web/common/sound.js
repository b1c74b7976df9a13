// The drive's sound (the protocol's `[view] sound`, off by default; docs/protocol.md, "Sound"), made
// with the Web Audio API, nothing loaded: every sound is made here.
//  - the engine: a low hum whose pitch (and a little of its volume) follows the participant's speed
//    (frame.human.v, 0 to 30 m/s), silent once their car has left the road;
//  - the indicator's tick: a short, quiet click at each on/off change of the other car's indicator
//    blink (indicatorLit of web/common/road.js, the clock every view draws the lamp with), panned a
//    little to the side the other car is on. This is a cue that the other car signals, lent from the
//    sound of one's own indicator relay: nobody hears another car's indicator in real traffic, and
//    neither sound models any physics.
// Both views (top-down and first-person) use it the same way, from the drive's render loop:
//   const sound = new DriveSound();  sound.update(frameDrawn, nowMs) on every picture;  sound.stop().
// Browsers let an AudioContext run only after a user gesture: one made after a click on the page (the
// consent and instructions buttons) runs at once; otherwise it waits, and the first key press or click
// resumes it. `state` says what it is doing (the test hook of web/participant/drive.js shows it).

import { clamp, indicatorLit } from "/web/common/road.js";

const TOP_SPEED_MPS = 30; // the speed the pitch stops rising at [m/s]
const ENGINE_IDLE_HZ = 45; // the engine's pitch at a standstill [Hz]
const ENGINE_TOP_HZ = 160; // ... and at TOP_SPEED_MPS [Hz]
const ENGINE_GAIN_IDLE = 0.05; // its volume at a standstill (of the whole sound's 1)
const ENGINE_GAIN_TOP = 0.08; // ... and at TOP_SPEED_MPS
const SMOOTHING_S = 0.08; // time constant of the engine's changes of pitch and volume [s]
const TICK_GAIN = 0.06; // the tick's peak volume: a cue, quieter than the engine's hum
const TICK_S = 0.015; // the tick's length [s]
const TICK_PAN = 0.6; // how far to the side the tick is panned (1: all the way)
const MASTER_GAIN = 0.7;
const UNLOCK_EVENTS = ["keydown", "pointerdown", "touchend"];

/** The engine's pitch [Hz] at a speed [m/s]. */
export function engineHz(speedMps) {
  const s = clamp((speedMps ?? 0) / TOP_SPEED_MPS, 0, 1);
  return ENGINE_IDLE_HZ + (ENGINE_TOP_HZ - ENGINE_IDLE_HZ) * s;
}

function engineGain(speedMps) {
  const s = clamp((speedMps ?? 0) / TOP_SPEED_MPS, 0, 1);
  return ENGINE_GAIN_IDLE + (ENGINE_GAIN_TOP - ENGINE_GAIN_IDLE) * s;
}

export class DriveSound {
  /** Makes the AudioContext (only ever made here: a drive without sound makes none). */
  constructor() {
    this.ticks = 0; // ticks played (scheduled on a running context)
    this.lamp = null; // the other car's lamp as last drawn: lit (true), dark (false), none yet (null)
    this.targetHz = ENGINE_IDLE_HZ;
    this.setHz = null; // the pitch and volume last given to the engine's parameters
    this.setGain = null;
    this.stopped = false;
    this.ctx = null;
    const Context = window.AudioContext ?? window.webkitAudioContext;
    if (!Context) return; // no Web Audio: the drive goes on silent
    try {
      this.ctx = new Context();
    } catch (err) {
      console.warn("no sound: the AudioContext could not be made", err);
      return;
    }
    this._buildGraph();
    this.unlock = () => this._resume();
    for (const type of UNLOCK_EVENTS) window.addEventListener(type, this.unlock, true);
    this.onVisibility = () => {
      if (document.visibilityState === "hidden") this.ctx.suspend().catch(() => {});
      else this._resume();
    };
    document.addEventListener("visibilitychange", this.onVisibility);
    this._resume();
  }

  _buildGraph() {
    const ctx = this.ctx;
    this.master = ctx.createGain();
    this.master.gain.value = MASTER_GAIN;
    this.master.connect(ctx.destination);
    // the engine: a sawtooth and a square an octave below it, through a low-pass that opens with the pitch
    this.engineGain = ctx.createGain();
    this.engineGain.gain.value = 0; // silent until the first frame with the participant's car
    this.filter = ctx.createBiquadFilter();
    this.filter.type = "lowpass";
    this.filter.Q.value = 0.7;
    this.filter.frequency.value = 300 + 5 * ENGINE_IDLE_HZ;
    this.filter.connect(this.engineGain).connect(this.master);
    this.osc = ctx.createOscillator();
    this.osc.type = "sawtooth";
    this.osc.frequency.value = ENGINE_IDLE_HZ;
    this.sub = ctx.createOscillator();
    this.sub.type = "square";
    this.sub.frequency.value = ENGINE_IDLE_HZ / 2;
    const subGain = ctx.createGain();
    subGain.gain.value = 0.4;
    this.osc.connect(this.filter);
    this.sub.connect(subGain).connect(this.filter);
    this.osc.start();
    this.sub.start();
    // the tick: a few milliseconds of noise through a band-pass, made once and played at each change
    const n = Math.ceil(ctx.sampleRate * TICK_S);
    this.tickBuffer = ctx.createBuffer(1, n, ctx.sampleRate);
    const data = this.tickBuffer.getChannelData(0);
    for (let i = 0; i < n; i++) data[i] = (Math.random() * 2 - 1) * Math.exp(-i / (n / 5));
    this.tickFilter = ctx.createBiquadFilter();
    this.tickFilter.type = "bandpass";
    this.tickFilter.frequency.value = 2200;
    this.tickFilter.Q.value = 1.2;
    this.tickGain = ctx.createGain();
    this.tickGain.gain.value = TICK_GAIN;
    this.tickPan = ctx.createStereoPanner ? ctx.createStereoPanner() : null;
    this.tickFilter.connect(this.tickGain);
    if (this.tickPan) this.tickGain.connect(this.tickPan).connect(this.master);
    else this.tickGain.connect(this.master);
  }

  _resume() {
    if (!this.ctx || this.stopped || this.ctx.state === "running" || this.ctx.state === "closed") return;
    if (document.visibilityState === "hidden") return;
    this.ctx.resume().catch(() => {}); // refused without a gesture: the next key press tries again
  }

  get running() {
    return !!this.ctx && !this.stopped && this.ctx.state === "running";
  }

  /** For the test hook: what the sound is doing now. */
  get state() {
    return {
      running: this.running,
      context: this.ctx?.state ?? "none",
      engineHz: this.osc ? this.osc.frequency.value : null, // the pitch sounding now (it glides)
      targetHz: this.targetHz, // the pitch it glides to: that of the speed last drawn
      ticks: this.ticks,
      lamp: this.lamp,
    };
  }

  /** From the render loop: the frame just drawn (interpolated; null while nothing is drawn) and the
   * clock it was drawn at [ms], the clock of the indicator's blink. */
  update(frame, nowMs) {
    if (!this.ctx || this.stopped) return;
    const t = this.ctx.currentTime;
    const human = frame?.human ?? null;
    // (a new target only when it changes: every call adds an event to the parameter's timeline)
    const hz = human ? engineHz(human.v) : this.targetHz;
    if (Math.abs(hz - this.targetHz) > 0.05 || this.setHz == null) {
      this.targetHz = this.setHz = hz;
      this.osc.frequency.setTargetAtTime(hz, t, SMOOTHING_S);
      this.sub.frequency.setTargetAtTime(hz / 2, t, SMOOTHING_S);
      this.filter.frequency.setTargetAtTime(300 + 5 * hz, t, SMOOTHING_S);
    }
    const gain = human ? engineGain(human.v) : 0;
    if (Math.abs(gain - (this.setGain ?? -1)) > 0.0005) {
      this.setGain = gain;
      this.engineGain.gain.setTargetAtTime(gain, t, human ? SMOOTHING_S : 0.3);
    }
    // the tick: at each change of the lamp drawn (on, off), while the other car signals
    const lamp = !!(frame?.robot && frame.robot_signal && indicatorLit(nowMs));
    if (frame && this.lamp !== null && lamp !== this.lamp) this._tick(frame, lamp);
    if (frame) this.lamp = lamp;
  }

  _tick(frame, on) {
    if (!this.running) return; // not heard, not counted
    const ctx = this.ctx;
    const src = ctx.createBufferSource();
    src.buffer = this.tickBuffer;
    src.playbackRate.value = on ? 1 : 0.8; // on and off sound a little different, as a relay's do
    if (this.tickPan && frame.robot && frame.human) {
      // x grows to the left: the other car left of the participant's is panned left (negative)
      this.tickPan.pan.setValueAtTime(clamp((frame.human.x - frame.robot.x) / 4, -1, 1) * TICK_PAN, ctx.currentTime);
    }
    src.connect(this.tickFilter);
    src.start();
    this.ticks += 1;
  }

  /** Fade out and give the AudioContext back (the drive is over, or its page has gone). */
  stop() {
    if (this.stopped) return;
    this.stopped = true;
    if (!this.ctx) return;
    for (const type of UNLOCK_EVENTS) window.removeEventListener(type, this.unlock, true);
    document.removeEventListener("visibilitychange", this.onVisibility);
    const ctx = this.ctx;
    try {
      this.master.gain.setTargetAtTime(0, ctx.currentTime, 0.05);
    } catch {
      /* closed already */
    }
    setTimeout(() => ctx.close().catch(() => {}), 300);
  }
}
