// First-person view of the two-lane merge road: from the driver's seat of a car, drawn with WebGL
// through three.js (web/vendor/three/, vendored, no build step). Shared by the participant page (the
// drive) and the admin page (spectate and replay), like web/common/road.js, whose interpolation
// (interpolateFrame), indicator blink (indicatorLit) and colours it reuses, so both views draw the
// same frames at the same 60 fps.
//
// World coordinates are the task model's (docs/task_model.md): y metres along the road from the start
// line, x metres across it from its right edge, growing to the LEFT. three.js gets (X, Y, Z) =
// (-x, height, -y): the camera looks down -Z (along the road), +X is to its right, +Y up.
//
// One canvas holds four pictures, drawn with scissored viewports: the windscreen (the whole canvas),
// a rear-view mirror at the top centre and a side mirror at each side (their pictures mirrored, as a
// mirror shows them), and a speedometer dial at the bottom centre (an orthographic overlay).
//
// `project(x, y, height, where)` says where a world point lands on the canvas (CSS pixels from its top
// left) in "main", "rear", "left" or "right", or null when it is outside that picture: the tests use it
// to find the other car on screen, and nothing in it depends on the picture it is asked about.

import * as THREE from "/web/vendor/three/three.module.min.js";
import { INDICATOR_COLOUR, clamp, indicatorLit, interpolateFrame } from "/web/common/road.js";

const EYE_HEIGHT_M = 1.2; // the driver's eye above the road [m]
const EYE_LEFT_M = 0.35; // the driver sits left of the car's centre line (right-hand traffic) [m]
const EYE_BACK_M = 0.3; // and a little behind its centre [m]
const FOV_DEG = 55; // vertical field of view of the windscreen [deg]
const MIRROR_FOV_DEG = 28; // vertical field of view of each mirror [deg]
const HEADING_SMOOTHING_S = 0.12; // as web/common/road.js
const MAX_TILT_RAD = 0.35;
const DASH_M = 3; // lane divider: as web/common/road.js
const GAP_M = 6;
const BOARD_STEP_SHORT_M = 25; // distance boards every 25 m on short roads, 50 m on long ones (as road.js)
const CAR_HEIGHT_M = 1.45;

/** Where the mirrors sit on the canvas, as fractions of its width and height (x, y of the top left, w, h). */
export const MIRRORS = {
  rear: { x: 0.36, y: 0.03, w: 0.28, h: 0.16 },
  left: { x: 0.015, y: 0.5, w: 0.19, h: 0.17 },
  right: { x: 0.795, y: 0.5, w: 0.19, h: 0.17 },
};
const SPEEDO = { w: 0.16, maxPx: 150 }; // dial width as a fraction of the canvas width, capped

const COLOURS = {
  sky: 0xa9cbe8,
  grass: 0x5d8a4e,
  shoulder: 0xa9a38f,
  asphalt: 0x464b52,
  marking: 0xf4f4f0,
  barrierRed: "#c62828",
  barrierWhite: "#f4f4f0",
  chequerDark: "#1b1b1b",
  glass: 0x1b2430,
  tyre: 0x151515,
  indicatorOff: 0x5a4a1a,
  mirrorFrame: 0x111111,
  board: "#1f5f2f",
};

/** Whether WebGL here is drawn by the CPU (no graphics card, or it is blocked). */
function softwareRenderer() {
  try {
    const gl = document.createElement("canvas").getContext("webgl2");
    const info = gl?.getExtension("WEBGL_debug_renderer_info");
    const name = info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : "";
    gl?.getExtension("WEBGL_lose_context")?.loseContext();
    return /swiftshader|llvmpipe|softpipe|software/i.test(name);
  } catch {
    return false;
  }
}

function toThree(x, y, height = 0) {
  return new THREE.Vector3(-x, height, -y);
}

function plane(w, l, colour, { x = 0, y = 0, h = 0 } = {}) {
  // a flat rectangle on the road: w across, l along, centred at (x, y), h above the ground
  const m = new THREE.Mesh(new THREE.PlaneGeometry(w, l), new THREE.MeshBasicMaterial({ color: colour, side: THREE.DoubleSide }));
  m.rotation.x = -Math.PI / 2;
  m.position.copy(toThree(x, y, h));
  return m;
}

function canvasTexture(width, height, paint) {
  const c = document.createElement("canvas");
  c.width = width;
  c.height = height;
  paint(c.getContext("2d"), width, height);
  const t = new THREE.CanvasTexture(c);
  t.colorSpace = THREE.SRGBColorSpace;
  return t;
}

/** A car: body in its colour, cabin with glass, wheels, and four indicator lamps. Its origin is the
 * centre of its footprint on the road, its nose towards -Z. */
function makeCar(lengthM, widthM, colour) {
  const g = new THREE.Group();
  // unlit, so the car shows exactly its colour (the participant tells the cars apart by it); the cabin a
  // shade darker so the shape reads
  const bodyMat = new THREE.MeshBasicMaterial({ color: new THREE.Color(colour) });
  const body = new THREE.Mesh(new THREE.BoxGeometry(widthM, 0.75, lengthM), bodyMat);
  body.position.y = 0.3 + 0.375;
  g.add(body);
  const cabinMat = new THREE.MeshBasicMaterial({ color: new THREE.Color(colour).multiplyScalar(0.8) });
  const cabin = new THREE.Mesh(new THREE.BoxGeometry(widthM * 0.86, 0.55, lengthM * 0.5), cabinMat);
  cabin.position.set(0, 1.05 + 0.175, lengthM * 0.05);
  g.add(cabin);
  const glassMat = new THREE.MeshBasicMaterial({ color: COLOURS.glass, side: THREE.DoubleSide });
  for (const z of [-1, 1]) {
    // windscreen and rear window: dark panes just outside the cabin's front and back
    const pane = new THREE.Mesh(new THREE.PlaneGeometry(widthM * 0.78, 0.42), glassMat);
    pane.position.set(0, 1.25, lengthM * 0.05 + z * (lengthM * 0.25 + 0.01));
    g.add(pane);
  }
  const tyreMat = new THREE.MeshBasicMaterial({ color: COLOURS.tyre });
  for (const sx of [-1, 1]) {
    for (const sz of [-1, 1]) {
      const w = new THREE.Mesh(new THREE.BoxGeometry(0.25, 0.6, 0.7), tyreMat);
      w.position.set(sx * (widthM / 2 - 0.1), 0.3, sz * lengthM * 0.32);
      g.add(w);
    }
  }
  // indicator lamps at the front and rear corners; "left" / "right" as the car's own sides
  const lamps = { left: [], right: [] };
  for (const side of ["left", "right"]) {
    const sx = side === "left" ? -1 : 1; // the car's left is -X when its nose points to -Z
    for (const sz of [-1, 1]) {
      const lamp = new THREE.Mesh(
        new THREE.BoxGeometry(0.34, 0.22, 0.06),
        new THREE.MeshBasicMaterial({ color: COLOURS.indicatorOff }),
      );
      lamp.position.set(sx * (widthM / 2 - 0.2), 0.85, sz * (lengthM / 2 + 0.035));
      g.add(lamp);
      lamps[side].push(lamp);
    }
  }
  g.userData = { lamps, bodyMat };
  return g;
}

function boardTexture(text) {
  return canvasTexture(256, 128, (ctx, w, h) => {
    ctx.fillStyle = COLOURS.board;
    ctx.fillRect(0, 0, w, h);
    ctx.strokeStyle = "#ffffff";
    ctx.lineWidth = 8;
    ctx.strokeRect(6, 6, w - 12, h - 12);
    ctx.fillStyle = "#ffffff";
    ctx.font = "bold 64px system-ui, Arial, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(text, w / 2, h / 2 + 4);
  });
}

/**
 * Draws the road and the cars from a driver's seat on a WebGL canvas.
 *
 * config: the `hello` message (or any object with its `road`, `car`, `human`, `robot` fields), as
 * for RoadView. draw(frameA, frameB, alpha, opts) draws the state interpolated between two frames;
 * opts: nowMs (indicator blink), follow ("human", default, or "robot": whose seat the camera is in;
 * once that car has left the road, the camera stays where it left). Returns the interpolated frame.
 */
export class FirstPersonView {
  constructor(canvas, config) {
    this.canvas = canvas;
    // Antialiasing (MSAA) halves the frame rate of a software rasteriser (SwiftShader, llvmpipe:
    // docs/benchmarks.md), so it is on only with a graphics card.
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: !softwareRenderer(), preserveDrawingBuffer: false });
    this.renderer.autoClear = false;
    this.renderer.setScissorTest(true);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(COLOURS.sky);
    this.scene.add(new THREE.AmbientLight(0xffffff, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.2);
    sun.position.set(-30, 80, 40);
    this.scene.add(sun);
    this.main = new THREE.PerspectiveCamera(FOV_DEG, 16 / 9, 0.1, 2000);
    this.mirrors = {};
    for (const name of Object.keys(MIRRORS)) this.mirrors[name] = new THREE.PerspectiveCamera(MIRROR_FOV_DEG, 2, 0.5, 800);
    this.hudScene = new THREE.Scene();
    this.hudCamera = new THREE.OrthographicCamera(0, 1, 1, 0, -1, 1);
    this._buildSpeedometer();
    this.headings = { human: 0, robot: 0 };
    this.lastDrawMs = null;
    this.seat = null; // the last position the camera was in (held once its car has left)
    this.metrics = null;
    this.setConfig(config);
  }

  setConfig(config) {
    const road = config?.road ?? {};
    const car = config?.car ?? {};
    this.road = { lengthM: road.length_m ?? 200, lanes: road.lanes ?? 2, laneWidthM: road.lane_width_m ?? 4 };
    this.road.widthM = this.road.lanes * this.road.laneWidthM;
    this.car = { lengthM: car.length_m ?? 5, widthM: car.width_m ?? 1.8 };
    this.humanColour = config?.human?.colour ?? "#f2f2f2";
    this.robotColour = config?.robot?.colour ?? "#1f77b4";
    this.headings = { human: 0, robot: 0 };
    this.seat = null;
    this._buildWorld();
  }

  _buildWorld() {
    if (this.world) {
      this.scene.remove(this.world);
      disposeTree(this.world);
    }
    const w = new THREE.Group();
    const { lengthM, widthM, lanes, laneWidthM } = this.road;
    const behind = 80; // road drawn behind the start line (visible in the mirrors) [m]
    const span = lengthM + behind;
    const mid = (lengthM - behind) / 2;
    // grass, shoulders and asphalt side by side, never one over another: a software rasteriser's depth
    // test let the grass beneath show through the road in the mirrors
    const far = 1000;
    const sideW = far - 1;
    w.add(plane(sideW, span + 2 * far, COLOURS.grass, { x: widthM + 1 + sideW / 2, y: mid, h: 0 }));
    w.add(plane(sideW, span + 2 * far, COLOURS.grass, { x: -1 - sideW / 2, y: mid, h: 0 }));
    w.add(plane(widthM + 2, far, COLOURS.grass, { x: widthM / 2, y: lengthM + far / 2, h: 0 }));
    w.add(plane(widthM + 2, far, COLOURS.grass, { x: widthM / 2, y: -behind - far / 2, h: 0 }));
    for (const x of [-0.5, widthM + 0.5]) w.add(plane(1, span, COLOURS.shoulder, { x, y: mid, h: 0 }));
    w.add(plane(widthM, span, COLOURS.asphalt, { x: widthM / 2, y: mid, h: 0 }));
    // edge lines (solid) and lane dividers (dashed), as on the top-down view
    for (const x of [0.25 + 0.075, widthM - 0.25 - 0.075]) w.add(plane(0.15, span, COLOURS.marking, { x, y: mid, h: 0.01 }));
    // the dashes: one instanced mesh (one draw call per picture, not one per dash)
    const dashes = [];
    for (let lane = 1; lane < lanes; lane++) {
      for (let y = -Math.floor(behind / (DASH_M + GAP_M)) * (DASH_M + GAP_M); y < lengthM; y += DASH_M + GAP_M) {
        const y1 = Math.min(y + DASH_M, lengthM);
        dashes.push({ x: lane * laneWidthM, y: (y + y1) / 2, l: y1 - y });
      }
    }
    if (dashes.length) {
      const geom = new THREE.PlaneGeometry(0.15, 1);
      geom.rotateX(-Math.PI / 2);
      const inst = new THREE.InstancedMesh(geom, new THREE.MeshBasicMaterial({ color: COLOURS.marking }), dashes.length);
      const m = new THREE.Matrix4();
      dashes.forEach((d, i) => {
        const p = toThree(d.x, d.y, 0.01);
        m.makeScale(1, 1, d.l).setPosition(p);
        inst.setMatrixAt(i, m);
      });
      w.add(inst);
    }
    w.add(plane(widthM, 0.5, COLOURS.marking, { x: widthM / 2, y: 0, h: 0.012 })); // start line
    // the end: a chequered band on the road and a red and white barrier across road and shoulders
    const chequer = canvasTexture(256, 32, (ctx, cw, ch) => {
      const cols = 16;
      for (let r = 0; r < 2; r++) {
        for (let c = 0; c < cols; c++) {
          ctx.fillStyle = (r + c) % 2 === 0 ? COLOURS.chequerDark : COLOURS.barrierWhite;
          ctx.fillRect((c * cw) / cols, (r * ch) / 2, cw / cols + 1, ch / 2 + 1);
        }
      }
    });
    const band = new THREE.Mesh(new THREE.PlaneGeometry(widthM, 1.6), new THREE.MeshBasicMaterial({ map: chequer, side: THREE.DoubleSide }));
    band.rotation.x = -Math.PI / 2;
    band.position.copy(toThree(widthM / 2, lengthM - 0.8, 0.013));
    w.add(band);
    const stripes = canvasTexture(512, 64, (ctx, cw, ch) => {
      const n = 12;
      for (let i = 0; i < n; i++) {
        ctx.fillStyle = i % 2 === 0 ? COLOURS.barrierRed : COLOURS.barrierWhite;
        ctx.fillRect((i * cw) / n, 0, cw / n + 1, ch);
      }
    });
    const barrier = new THREE.Mesh(
      new THREE.BoxGeometry(widthM + 2, 0.8, 0.3),
      new THREE.MeshBasicMaterial({ map: stripes, side: THREE.DoubleSide }),
    );
    barrier.position.copy(toThree(widthM / 2, lengthM + 1.2, 0.6));
    w.add(barrier);
    for (const x of [-1, widthM + 1]) {
      const post = new THREE.Mesh(new THREE.BoxGeometry(0.2, 1.0, 0.2), new THREE.MeshBasicMaterial({ color: 0x333333 }));
      post.position.copy(toThree(x, lengthM + 1.2, 0.5));
      w.add(post);
    }
    // distance boards on the left of the road: the distance left to the end at that point
    const step = lengthM > 120 ? 2 * BOARD_STEP_SHORT_M : BOARD_STEP_SHORT_M;
    for (let d = step; d < lengthM; d += step) {
      const board = new THREE.Mesh(
        new THREE.PlaneGeometry(2.0, 1.0),
        new THREE.MeshBasicMaterial({ map: boardTexture(`${d} m`), side: THREE.DoubleSide }),
      );
      board.position.copy(toThree(widthM + 2.2, lengthM - d, 2.2));
      w.add(board);
      const post = new THREE.Mesh(new THREE.BoxGeometry(0.1, 1.7, 0.1), new THREE.MeshBasicMaterial({ color: 0x666666 }));
      post.position.copy(toThree(widthM + 2.2, lengthM - d, 0.85));
      w.add(post);
    }
    this.world = w;
    this.scene.add(w);
    if (this.cars) {
      for (const c of Object.values(this.cars)) {
        this.scene.remove(c);
        disposeTree(c);
      }
    }
    this.cars = {
      human: makeCar(this.car.lengthM, this.car.widthM, this.humanColour),
      robot: makeCar(this.car.lengthM, this.car.widthM, this.robotColour),
    };
    for (const c of Object.values(this.cars)) this.scene.add(c);
    // the mirrors' pictures are flipped in their projection, which three.js' face culling does not
    // know about: every face is drawn from both sides
    this.scene.traverse((o) => {
      if (o.material) o.material.side = THREE.DoubleSide;
    });
  }

  _buildSpeedometer() {
    this.speedoCanvas = document.createElement("canvas");
    this.speedoCanvas.width = 256;
    this.speedoCanvas.height = 256;
    this.speedoTexture = new THREE.CanvasTexture(this.speedoCanvas);
    this.speedoTexture.colorSpace = THREE.SRGBColorSpace;
    this.speedo = new THREE.Mesh(
      new THREE.PlaneGeometry(1, 1),
      new THREE.MeshBasicMaterial({ map: this.speedoTexture, transparent: true, depthTest: false }),
    );
    this.hudScene.add(this.speedo);
    this.speedoKmh = null;
    this._paintSpeedometer(0);
  }

  _paintSpeedometer(kmh) {
    // a dial 0-120 km/h (the model's top speed is 108 km/h) and the number: repainted when it changes
    const ctx = this.speedoCanvas.getContext("2d");
    const s = 256;
    const c = s / 2;
    ctx.clearRect(0, 0, s, s);
    ctx.fillStyle = "rgba(15, 18, 22, 0.88)";
    ctx.beginPath();
    ctx.arc(c, c, c - 4, 0, Math.PI * 2);
    ctx.fill();
    ctx.strokeStyle = "#d0d4d8";
    ctx.lineWidth = 4;
    ctx.stroke();
    const a0 = Math.PI * 0.75;
    const a1 = Math.PI * 2.25;
    const angle = (v) => a0 + (a1 - a0) * clamp(v / 120, 0, 1);
    ctx.fillStyle = "#ffffff";
    ctx.font = "bold 20px system-ui, Arial, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    for (let v = 0; v <= 120; v += 20) {
      const a = angle(v);
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 3;
      ctx.beginPath();
      ctx.moveTo(c + Math.cos(a) * (c - 14), c + Math.sin(a) * (c - 14));
      ctx.lineTo(c + Math.cos(a) * (c - 30), c + Math.sin(a) * (c - 30));
      ctx.stroke();
      ctx.fillText(String(v), c + Math.cos(a) * (c - 48), c + Math.sin(a) * (c - 48));
    }
    const a = angle(kmh);
    ctx.strokeStyle = "#ff6b3d";
    ctx.lineWidth = 6;
    ctx.beginPath();
    ctx.moveTo(c, c);
    ctx.lineTo(c + Math.cos(a) * (c - 22), c + Math.sin(a) * (c - 22));
    ctx.stroke();
    ctx.fillStyle = "#ffffff";
    ctx.font = "bold 44px system-ui, Arial, sans-serif";
    ctx.fillText(String(kmh), c, c + 58);
    ctx.font = "18px system-ui, Arial, sans-serif";
    ctx.fillText("km/h", c, c + 90);
    this.speedoTexture.needsUpdate = true;
  }

  resize() {
    // called every frame: the renderer is touched only when the canvas or the pixel ratio changed
    // (setPixelRatio resizes the drawing buffer each time it is called)
    const dpr = Math.max(1, window.devicePixelRatio || 1);
    const cssW = Math.max(1, this.canvas.clientWidth);
    const cssH = Math.max(1, this.canvas.clientHeight);
    const last = this._size;
    if (!last || last.dpr !== dpr || last.w !== cssW || last.h !== cssH) {
      this.renderer.setPixelRatio(dpr);
      this.renderer.setSize(cssW, cssH, false);
      this._size = { dpr, w: cssW, h: cssH };
    }
    return { w: cssW, h: cssH };
  }

  _smoothHeadings(frame, nowMs) {
    const dtS = this.lastDrawMs == null ? Infinity : (nowMs - this.lastDrawMs) / 1000;
    this.lastDrawMs = nowMs;
    for (const name of ["human", "robot"]) {
      const target = clamp(frame?.[name]?.heading ?? 0, -MAX_TILT_RAD, MAX_TILT_RAD);
      if (!(dtS > 0) || dtS > 0.5) this.headings[name] = target;
      else this.headings[name] += (target - this.headings[name]) * (1 - Math.exp(-dtS / HEADING_SMOOTHING_S));
    }
  }

  /** Viewport rectangles in CSS pixels from the top left: { main, rear, left, right }. */
  _rects(w, h) {
    const out = { main: { x: 0, y: 0, w, h } };
    for (const [name, m] of Object.entries(MIRRORS)) out[name] = { x: m.x * w, y: m.y * h, w: m.w * w, h: m.h * h };
    return out;
  }

  _placeCameras(frame, follow) {
    const name = follow === "robot" ? "robot" : "human";
    const car = frame?.[name];
    if (car) this.seat = { x: car.x, y: car.y, heading: this.headings[name], name };
    const seat = this.seat ?? { x: this.road.laneWidthM / 2, y: 0, heading: 0, name };
    // positive heading turns the nose to the left (growing x), i.e. a yaw to the left
    const yaw = seat.heading;
    const eyeX = seat.x + EYE_LEFT_M;
    const eyeY = seat.y - EYE_BACK_M;
    const eye = toThree(eyeX, eyeY, EYE_HEIGHT_M);
    this.main.position.copy(eye);
    this.main.rotation.set(-0.04, yaw, 0, "YXZ");
    // rear-view mirror: above the dashboard, looking back; side mirrors: at the doors, looking back
    this.mirrors.rear.position.copy(toThree(seat.x, eyeY + 0.4, EYE_HEIGHT_M + 0.15));
    this.mirrors.rear.rotation.set(-0.03, yaw + Math.PI, 0, "YXZ");
    const doorY = eyeY + 0.5;
    this.mirrors.left.position.copy(toThree(seat.x + this.car.widthM / 2 + 0.15, doorY, 1.05));
    this.mirrors.left.rotation.set(-0.03, yaw + Math.PI - 0.12, 0, "YXZ");
    this.mirrors.right.position.copy(toThree(seat.x - this.car.widthM / 2 - 0.15, doorY, 1.05));
    this.mirrors.right.rotation.set(-0.03, yaw + Math.PI + 0.12, 0, "YXZ");
    return seat;
  }

  /**
   * Put the cars, their lamps and the cameras where the state interpolated between two frames has them,
   * without drawing: { frame, seat } (seat: { x, y, heading, name } of the car whose seat the camera is
   * in). draw() calls it; a view that draws the scene itself (web/common/vr.js) calls it too.
   */
  prepare(frameA, frameB, alpha, opts = {}) {
    const nowMs = opts.nowMs ?? performance.now();
    const frame = interpolateFrame(frameA, frameB, alpha);
    this._smoothHeadings(frame, nowMs);
    const seat = this._placeCameras(frame, opts.follow);
    const lit = indicatorLit(nowMs);
    for (const name of ["human", "robot"]) {
      const mesh = this.cars[name];
      const car = frame?.[name];
      mesh.visible = !!car && name !== seat.name; // the driver does not see their own car from outside
      if (car) {
        mesh.position.copy(toThree(car.x, car.y, 0));
        mesh.rotation.set(0, this.headings[name], 0);
      }
      const signal = name === "robot" ? frame?.robot_signal ?? null : null;
      for (const side of ["left", "right"]) {
        const on = signal === side && lit;
        for (const lamp of mesh.userData.lamps[side]) lamp.material.color.set(on ? INDICATOR_COLOUR : COLOURS.indicatorOff);
      }
    }
    return { frame, seat };
  }

  draw(frameA, frameB, alpha, opts = {}) {
    const { w, h } = this.resize();
    const { frame, seat } = this.prepare(frameA, frameB, alpha, opts);
    const rects = this._rects(w, h);
    this.rects = rects;
    const r = this.renderer;
    const vp = (rect) => {
      // three.js viewports count from the bottom left
      const y = h - rect.y - rect.h;
      r.setViewport(rect.x, y, rect.w, rect.h);
      r.setScissor(rect.x, y, rect.w, rect.h);
    };
    vp(rects.main);
    r.setClearColor(COLOURS.sky);
    r.clear();
    this.main.aspect = w / h;
    this.main.updateProjectionMatrix();
    r.render(this.scene, this.main);
    const mirrorFlip = new THREE.Matrix4().makeScale(-1, 1, 1);
    for (const name of Object.keys(MIRRORS)) {
      const rect = rects[name];
      const cam = this.mirrors[name];
      // a dark frame, then the mirrored picture inside it
      vp(rect);
      r.setClearColor(COLOURS.mirrorFrame);
      r.clear();
      const inner = { x: rect.x + 3, y: rect.y + 3, w: rect.w - 6, h: rect.h - 6 };
      vp(inner);
      cam.aspect = inner.w / inner.h;
      cam.updateProjectionMatrix();
      cam.projectionMatrix.premultiply(mirrorFlip);
      cam.projectionMatrixInverse.copy(cam.projectionMatrix).invert();
      r.render(this.scene, cam);
      rects[name] = inner;
    }
    // the speedometer
    const kmh = Math.round((frame?.[seat.name]?.v ?? 0) * 3.6);
    if (kmh !== this.speedoKmh) {
      this.speedoKmh = kmh;
      this._paintSpeedometer(kmh);
    }
    const size = Math.min(SPEEDO.maxPx, SPEEDO.w * w);
    vp({ x: 0, y: 0, w, h });
    this.hudCamera.left = 0;
    this.hudCamera.right = w;
    this.hudCamera.top = h;
    this.hudCamera.bottom = 0;
    this.hudCamera.updateProjectionMatrix();
    this.speedo.scale.set(size, size, 1);
    this.speedo.position.set(w / 2, size / 2 + 8, 0);
    r.render(this.hudScene, this.hudCamera);
    this.metrics = { view: "first-person", width: w, height: h, seat: seat.name, speedKmh: kmh };
    this.canvas.dataset.view = "first-person";
    return frame;
  }

  /**
   * Where the world point (x, y, height) [m] lands on the canvas in CSS pixels from its top left, in
   * the picture `where` ("main", "rear", "left" or "right") as last drawn; null when it is behind that
   * camera or outside that picture.
   */
  project(x, y, height = 0, where = "main") {
    const cam = where === "main" ? this.main : this.mirrors[where];
    const rect = this.rects?.[where];
    if (!cam || !rect) return null;
    const p = toThree(x, y, height);
    const inCam = p.clone().applyMatrix4(cam.matrixWorldInverse);
    if (inCam.z >= 0) return null; // behind the camera
    const ndc = p.project(cam);
    if (Math.abs(ndc.x) > 1 || Math.abs(ndc.y) > 1) return null;
    return { x: rect.x + ((ndc.x + 1) / 2) * rect.w, y: rect.y + ((1 - ndc.y) / 2) * rect.h };
  }

  /** The world position of a car's indicator lamp ("left"/"right", "front"/"rear") as last drawn. */
  lampPosition(name, side, end) {
    const lamp = this.cars[name]?.userData.lamps[side]?.[end === "front" ? 0 : 1];
    if (!lamp) return null;
    const v = lamp.getWorldPosition(new THREE.Vector3());
    return { x: -v.x, y: -v.z, height: v.y };
  }

  dispose() {
    // give the WebGL context back at once: a study makes one per drive, and browsers keep only a few
    for (const obj of [this.world, ...Object.values(this.cars ?? {}), this.speedo]) if (obj) disposeTree(obj);
    this.renderer.dispose();
    this.renderer.forceContextLoss();
  }
}

/** Give back the GPU buffers and textures of an object and everything below it. */
function disposeTree(root) {
  root.traverse((o) => {
    o.geometry?.dispose();
    o.material?.map?.dispose();
    o.material?.dispose();
  });
}
