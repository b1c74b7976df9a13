// Sessions running now on this server: who drives which trial, and how late the 5 Hz ticks run.

import { get } from "../api.js";
import { badge, errorBox, fill, h, num, poll, shortId, table, th, when } from "../dom.js";

const REFRESH_MS = 2000;
const STATE_KIND = { running: "live", countdown: "info", paused: "warn", ended: "" };

/** "last / mean / max" of the ticks' lateness, the max flagged when it is high. */
export function latenessText(l) {
  if (!l.samples) return h("span", {}, "–");
  const kind = l.max_ms > 100 ? "bad" : l.max_ms > 40 ? "warn" : "";
  return h(
    "span",
    { title: `over the last ${l.samples} ticks` },
    `${num(l.last_ms, 1)} / ${num(l.mean_ms, 1)} / `,
    kind ? badge(num(l.max_ms, 1), kind) : num(l.max_ms, 1),
  );
}

/** Who drives the other car (issue 29): the robot, or another participant (their id). */
function partnerText(r) {
  if (r.partner === "human") return ["human ", h("span", { class: "mono", title: r.partner_public_id }, shortId(r.partner_public_id))];
  return "robot";
}

function latenessCell(l) {
  return h("td", { class: "num" }, latenessText(l));
}

export function render(root) {
  const updated = h("span", { class: "updated" });
  const body = h("div", { id: "live" }, h("p", { class: "muted" }, "Loading…"));
  root.append(h("div", { class: "page-head" }, h("h1", {}, "Live sessions"), updated), body);
  let first = true;
  async function load() {
    try {
      const rows = await get("/api/admin/live");
      fill(body, 
        table(
          ["Participant", "Label", "Study", "Trial", "Condition", "Partner", "State", th("t [s]", "num"), "Page", th("Lateness last / mean / max [ms]", "num"), th("Watching", "num"), ""],
          rows.map((r) =>
            h(
              "tr",
              { class: "clickable", onclick: () => (location.hash = `#/live/${r.public_id}`) },
              h("td", { class: "mono", title: r.public_id }, shortId(r.public_id)),
              h("td", {}, r.label ?? "–"),
              h("td", {}, r.study_id != null ? h("a", { href: `#/studies/${r.study_id}/dashboard`, onclick: (e) => e.stopPropagation() }, `#${r.study_id}`) : "–"),
              h("td", {}, `${r.trial_index + 1} of ${r.trials_total}`, r.practice ? [" ", badge("practice")] : null),
              h("td", {}, `${r.road_length_m} m, α ${r.alpha}`),
              h("td", { dataset: { partner: r.partner ?? "robot" } }, partnerText(r)),
              h("td", {}, badge(r.state, STATE_KIND[r.state] ?? "")),
              h("td", { class: "num" }, num(r.t_s, 1)),
              h("td", {}, r.connected ? "connected" : badge("disconnected", "warn")),
              latenessCell(r.lateness),
              h("td", { class: "num" }, String(r.spectators)),
              h("td", {}, h("a", { class: "btn btn-small", href: `#/live/${r.public_id}` }, "Watch")),
            ),
          ),
          { empty: "Nobody is driving right now." },
        ),
        h("p", { class: "muted small" }, "Lateness: how late the session worker ran each 0.2 s tick (the last 50). "
          + "Above 40 ms is flagged; above 100 ms the drive visibly stutters."),
      );
      updated.textContent = `updated ${when(new Date().toISOString(), true)}`;
      first = false;
    } catch (e) {
      if (first) fill(body, errorBox(e));
      else updated.textContent = `not updated: ${e.message}`;
    }
  }
  return poll(load, REFRESH_MS);
}
