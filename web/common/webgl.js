// Whether this browser can draw WebGL: the first-person view (web/common/firstperson.js) needs it.
// Its own small module so a page can ask before it loads three.js.

let known = null;

/** True when a WebGL (2 or 1) context can be made; asked once per page. */
export function webglAvailable() {
  if (known != null) return known;
  try {
    const c = document.createElement("canvas");
    const gl = c.getContext("webgl2") || c.getContext("webgl");
    known = !!gl;
    gl?.getExtension("WEBGL_lose_context")?.loseContext(); // give the probe's context back at once
  } catch {
    known = false;
  }
  return known;
}
