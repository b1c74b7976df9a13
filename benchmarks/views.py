"""Frames per second of each driving view in headless Chromium on this machine.

    python3 benchmarks/views.py [--seconds 10] [--width 1280 --height 720]
                                [--views top-down,first-person,first-person:windscreen]

Serves the repository's web/ folder on a loopback port (the same ES modules the participant page loads),
opens a page in Debian's headless Chromium (software WebGL: SwiftShader, as the browser tests), and for
each view draws a drive as the page does: frames of two cars pushed into the FrameBuffer at 5 Hz (the
protocol's tick), every animation frame interpolated and drawn by RoadView (top-down) or FirstPersonView
(first-person: windscreen, side windows, three mirrors, speedometer, as the protocol's [view.first_person]
defaults; `first-person:windscreen` the same without side windows). The time between animation frames over the run
gives the median frames per second and the 5th percentile (the slow frames). Prints one JSON line per
view. Nothing here is asserted: docs/benchmarks.md records the figures with the machine and the load.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
import statistics
import threading
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]

PAGE = """<!doctype html><html><head><meta charset="utf-8"><style>
html,body{margin:0;height:100%;background:#000}canvas{display:block;width:100vw;height:100vh}</style></head>
<body><canvas id="road"></canvas><script type="module">
import { FrameBuffer } from "/web/common/road.js";
import { SwitchableView } from "/web/common/viewswitch.js";
const config = { road: { length_m: 200, lanes: 2, lane_width_m: 4 }, car: { length_m: 5, width_m: 1.8 },
                 human: { colour: "#f2f2f2", goal_lane: 1 }, robot: { colour: "#1f77b4", goal_lane: 0 } };
window.runBench = async (name, seconds) => {
  const [kind, variant] = name.split(":");
  const view = new SwitchableView(document.getElementById("road"),
    { ...config, view_options: { side_windows: variant !== "windscreen" } });
  await view.setKind(kind);
  const buffer = new FrameBuffer(0.2);
  let tick = 0;
  const push = () => {  // a drive: the human changes lane, the robot signals and passes
    const t = tick * 0.2;
    buffer.push({ type: "frame", tick, t,
      human: { y: 15 * t % 190, x: 2 + Math.min(4, Math.max(0, (t % 12) - 4)), v: 15, lane: (t % 12) > 6 ? 1 : 0 },
      robot: { y: (17 * t + 5) % 190, x: 6, v: 17, lane: 1 }, robot_signal: "right",
      distance_to_end_m: 200 - (15 * t % 190) }, performance.now());
    tick += 1;
  };
  push();
  const timer = setInterval(push, 200);
  const intervals = [];
  let last = null;
  const end = performance.now() + seconds * 1000;
  await new Promise((resolve) => {
    const frame = (now) => {
      const { frameA, frameB, alpha } = buffer.sample(now);
      view.draw(frameA, frameB, alpha, { nowMs: now });
      if (last != null) intervals.push(now - last);
      last = now;
      if (now < end) requestAnimationFrame(frame); else resolve();
    };
    requestAnimationFrame(frame);
  });
  clearInterval(timer);
  const gl = document.createElement("canvas").getContext("webgl2");
  const info = gl && gl.getExtension("WEBGL_debug_renderer_info");
  view.dispose();
  return { intervals, renderer: info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : null };
};
window.benchReady = true;
</script></body></html>"""


class _Handler(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:  # quiet
        pass

    def do_GET(self) -> None:
        if self.path.split("?")[0] == "/bench.html":
            body = PAGE.encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        super().do_GET()


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    k = (len(s) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--views", default="top-down,first-person,first-person:windscreen")
    args = ap.parse_args()
    chromium = os.environ.get("MERGE_STUDY_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("error: chromium is not installed (scripts/test installs Debian's chromium)")
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Handler, directory=str(REPO)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    from playwright.sync_api import sync_playwright

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            for kind in args.views.split(","):
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(f"http://127.0.0.1:{server.server_port}/bench.html")
                page.wait_for_function("window.benchReady === true")
                out = page.evaluate("([k, s]) => window.runBench(k, s)", [kind, args.seconds])
                iv = [x for x in out["intervals"] if x > 0]
                fps = [1000.0 / x for x in iv]
                print(json.dumps({
                    "view": kind, "frames": len(iv), "seconds": args.seconds,
                    "fps_median": round(statistics.median(fps), 1),
                    "fps_p5": round(_percentile(fps, 0.05), 1),
                    "frame_ms_median": round(statistics.median(iv), 2), "frame_ms_p95": round(_percentile(iv, 0.95), 2),
                    "viewport": f"{args.width}x{args.height}", "renderer": out["renderer"],
                    "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
                }))
                page.close()
            browser.close()
    finally:
        server.shutdown()


if __name__ == "__main__":
    main()
