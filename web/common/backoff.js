// Reconnect and retry delays with jitter: after a node or network restart every page would otherwise
// come back on the same fixed delays, in lockstep, and hit the servers all at once. A delay d becomes
// a uniform draw from [d/2, 3d/2): the same mean back-off, spread out.

export function jitter(ms) {
  return ms * (0.5 + Math.random());
}
