// The study's dashboard: participants and their progress, trials per condition, exclusions, the
// quota, the trials the participant's page flagged, deleting a participant's data (with the audit)
// and the experimenter's own pilot run.

import { get, post } from "../api.js";
import { ago, badge, errorBox, fill, h, keyboardScrollable, num, poll, shortId, table, th, when } from "../dom.js";
import { planning } from "./planning.js";

const REFRESH_MS = 5000;

const STATUS_KIND = {
  driving: "live",
  "connection lost (paused)": "warn",
  completed: "ok",
  "declined consent": "bad",
  "screened out": "warn",
  withdrawn: "bad",
  "data deleted": "bad",
  "link not opened": "",
};

function card(value, label, id) {
  return h("div", { class: "card", id }, h("div", { class: "value" }, String(value)), h("div", { class: "label" }, label));
}

function progress(p) {
  const frac = p.trials_total ? p.trials_ended / p.trials_total : 0;
  const bar = h("span", { class: `bar${frac >= 1 ? " done" : ""}` }, h("span", { style: { width: `${Math.round(frac * 100)}%` } }));
  return [bar, `${p.trials_ended}/${p.trials_total}`];
}

function participants(rows, onDelete) {
  return table(
    ["Participant", "Label", "External id", "Status", "Trials", th("Answered", "num"), "Last activity", "Joined", "Completion code", ""],
    rows.map((p) =>
      h(
        "tr",
        { dataset: { participant: p.public_id } },
        h("td", { class: "mono", title: p.public_id }, shortId(p.public_id), p.simulated ? [" ", badge("bot")] : null,
          p.pilot ? [" ", badge("pilot")] : null),
        h("td", {}, p.label ?? "–"),
        h("td", { class: "mono" }, p.external_id ?? "–"),
        h("td", {}, badge(p.status, STATUS_KIND[p.status] ?? "info"),
          p.live ? [" ", h("a", { href: `#/live/${p.public_id}` }, "watch")] : null),
        h("td", {}, p.step === "screened_out" ? h("span", { class: "muted" }, "none (not eligible)") : progress(p)),
        h("td", { class: "num" }, String(p.responses)),
        h("td", { title: when(p.last_seen_at, true) }, ago(p.last_seen_at)),
        h("td", {}, when(p.created_at)),
        h("td", { class: "mono" }, p.completion_code ?? "–"),
        h("td", {}, p.data_deleted ? "–" : h("button", { type: "button", class: "btn btn-small btn-danger delete-participant",
          dataset: { participant: p.public_id }, onclick: () => onDelete(p) }, "Delete data")),
      ),
    ),
    { empty: "No participant yet. Share the study-wide link or create single-use links." },
  );
}

function conditions(rows, balance) {
  const design = rows.filter((r) => r.in_design);
  const roads = [...new Set(design.map((r) => r.road_length_m))];
  const alphas = [...new Set(design.map((r) => r.alpha))].sort((a, b) => a - b);
  const cell = (road, alpha) => design.find((r) => r.road_length_m === road && r.alpha === alpha);
  const analysed = (r) => (r ? r.completed + r.collision + r.timeout : 0);
  const max = Math.max(1, ...design.map(analysed));
  const body = roads.map((road) => {
    const cells = alphas.map((a) => {
      const r = cell(road, a);
      const n = analysed(r);
      const td = h(
        "td",
        {
          class: "cell num",
          title: r ? `completed ${r.completed}, collision ${r.collision} (caused by the robot ${r.collision_robot}, by the participant ${r.collision_human}), timeout ${r.timeout}, aborted ${r.aborted}, running ${r.started - r.ended}` : "",
        },
        String(n),
        r && (r.collision || r.timeout || r.aborted)
          ? h("span", { class: "sub" }, [r.collision ? `${r.collision} coll. (${r.collision_robot} robot)` : null, r.timeout ? `${r.timeout} t/o` : null, r.aborted ? `${r.aborted} ab.` : null].filter(Boolean).join(" · "))
          : null,
      );
      td.style.background = `rgba(31, 95, 191, ${(0.05 + 0.3 * (n / max)).toFixed(3)})`;
      return td;
    });
    const total = alphas.reduce((s, a) => s + analysed(cell(road, a)), 0);
    return h("tr", {}, h("th", { scope: "row" }, `${road} m`), cells, h("td", { class: "num" }, String(total)));
  });
  const foot = h(
    "tr",
    {},
    h("th", { scope: "row" }, "all"),
    alphas.map((a) => h("td", { class: "num" }, String(roads.reduce((s, road) => s + analysed(cell(road, a)), 0)))),
    h("td", { class: "num" }, String(balance.analysed_trials)),
  );
  const others = rows.filter((r) => !r.in_design && r.started);
  const spread = balance.analysed_trials
    ? `${balance.analysed_trials} analysed trials over ${balance.conditions} conditions: ${balance.min_per_condition}–${balance.max_per_condition} per condition `
      + `(equal would be ${num(balance.expected_per_condition, 1)}); χ²(${balance.df}) = ${num(balance.chi_square, 2)} against equal counts.`
    : "No analysed trial yet.";
  return h(
    "div",
    {},
    keyboardScrollable(h("div", { class: "table-wrap" },
      h("table", { class: "data grid", id: "conditions" },
        h("thead", {}, h("tr", {}, h("th", {}, "road \\ α"), alphas.map((a) => h("th", { class: "num", scope: "col" }, String(a))), h("th", { class: "num", scope: "col" }, "total"))),
        h("tbody", {}, body),
        h("tfoot", {}, foot)))),
    h("p", { class: "small", id: "balance" }, spread),
    h("p", { class: "muted small" }, "Counts are ended trials that are not practice and not aborted (collisions and timeouts included), "
      + "of real participants unless simulated ones are shown. Hover a cell for the breakdown."),
    others.length ? h("p", { class: "small" }, `Outside the design: ${others.map((r) => `${r.road_length_m} m / α ${r.alpha}: ${r.started}`).join("; ")}`) : null,
  );
}

/** The surrogate safety measures of each condition's ended trials (server/sim/criticality.py). */
function criticality(rows) {
  const shown = rows.filter((r) => r.criticality);
  const threshold = shown.length ? shown[0].criticality.ttc_critical_s : 1.5;
  const pct = (x) => (x == null ? "–" : `${Math.round(100 * x)} %`);
  return h("div", {},
    table(
      ["Road [m]", th("α", "num"), th("Trials", "num"), th("Median min TTC [s] (trials)", "num", "over the trials in which the cars closed in one lane band"),
        th(`TTC < ${threshold} s`, "num"), th("Median PET [s]", "num", "post-encroachment time at the merge"),
        th("Median max DRAC [m/s²]", "num"), th("Median min gap [m]", "num", "bumper to bumper, in one lane band")],
      shown.map((r) => {
        const c = r.criticality;
        const level = r.adaptive_rule ? `adaptive ${r.adaptive_rule}` : String(r.alpha);
        return h("tr", { dataset: { road: String(r.road_length_m), alpha: level } },
          h("td", {}, `${r.road_length_m}`), h("td", { class: "num" }, level), h("td", { class: "num" }, String(c.trials)),
          h("td", { class: "num" }, `${num(c.min_ttc_median_s, 2)} (${c.ttc_trials})`),
          h("td", { class: "num" }, `${pct(c.ttc_critical_share)} (${c.ttc_critical})`),
          h("td", { class: "num" }, num(c.pet_median_s, 2)), h("td", { class: "num" }, num(c.max_drac_median_mps2, 2)),
          h("td", { class: "num" }, num(c.min_longitudinal_gap_median_m, 2)));
      }),
      { empty: "No ended trial with criticality measures yet." },
    ),
    h("p", { class: "muted small" }, "Ended, non-practice trials (aborted ones included) of the same participants as the counts above. "
      + "TTC: time to collision of the rear car in one lane band; PET: post-encroachment time where the lane changes cross; "
      + "DRAC: deceleration needed to avoid a crash (docs/task_model.md)."));
}

function exclusions(rows) {
  return table(
    ["What", "Participant", "Label", "Trial", "Reason"],
    rows.map((x) =>
      h(
        "tr",
        {},
        h("td", {}, x.kind),
        h("td", { class: "mono", title: x.public_id }, shortId(x.public_id)),
        h("td", {}, x.label ?? "–"),
        h("td", {}, x.trial_id != null ? h("a", { href: `#/trials/${x.trial_id}` }, `#${x.trial_id}`, ` (index ${x.trial_index})`) : "–"),
        h("td", { class: "wrap" }, x.reason),
      ),
    ),
    { empty: "No exclusion so far." },
  );
}

// The server nodes' load: a notice for each overloaded node (drives there are slow: missed or late
// ticks, or ticks waiting to be stored), and the figures of every node.
function overloadNotice(nodes) {
  const over = (nodes ?? []).filter((n) => n.overloaded);
  if (!over.length) return null;
  return h("div", { class: "notice", id: "node-overload", role: "status" },
    over.map((n) => `Server node ${n.node_id}${n.this_node ? " (this one)" : ""} is overloaded: ${n.reasons.join("; ")}. `
      + "Its drives run late; start no more drives there until it recovers.").join("\n"));
}

function nodeLoads(nodes) {
  const pct = (x) => (x == null ? "–" : `${(100 * x).toFixed(0)} %`);
  return table(
    ["Node", th("Drives", "num"), th("Recent ticks", "num"), th("Missed", "num"), th("Mean lateness ms", "num"),
      th("Max lateness ms", "num"), th("Unstored ticks (max)", "num"), "Load"],
    (nodes ?? []).map((n) =>
      h(
        "tr",
        { dataset: { node: n.node_id } },
        h("td", { class: "mono" }, n.node_id, n.this_node ? [" ", badge("this node")] : null),
        h("td", { class: "num" }, String(n.drives)),
        h("td", { class: "num" }, String(n.recent_ticks)),
        h("td", { class: "num" }, `${n.missed_ticks} (${pct(n.missed_share)})`),
        h("td", { class: "num" }, num(n.lateness_mean_ms, 0)),
        h("td", { class: "num" }, num(n.lateness_max_ms, 0)),
        h("td", { class: "num" }, String(n.store_backlog_max)),
        h("td", { class: "wrap" }, n.overloaded ? badge("overloaded", "bad") : badge("ok", "ok"),
          n.overloaded ? [" ", n.reasons.join("; ")] : null),
      ),
    ),
    { empty: "No node." },
  );
}

/** The lobby of human partners (issue 29): who waits now and for how long, the pairs driving now, and the
 * study's pairs, fallbacks, partners who left and lobby waits. */
function lobbyPanel(lobby) {
  const s = (x) => (x == null ? "–" : `${num(x, 1)} s`);
  return h("div", { id: "lobby" },
    h("div", { class: "cards" },
      card(lobby.waiting.length, "waiting now (this node)", "card-lobby-waiting"),
      card(lobby.pairs, "pairs formed", "card-lobby-pairs"),
      card(lobby.fallbacks, "fallbacks to the robot", "card-lobby-fallbacks"),
      card(lobby.partners_left, "partners who left a drive", "card-lobby-left"),
      card(`${s(lobby.wait_p50_s)} / ${s(lobby.wait_p95_s)} / ${s(lobby.wait_max_s)}`, "lobby wait p50 / p95 / max",
        "card-lobby-waits")),
    lobby.human_partners
      ? h("p", { class: "muted small" }, `Timeout ${num(lobby.timeout_s, 0)} s, then the robot drives; `
        + `a partner who leaves: ${lobby.on_partner_lost === "abort" ? "the drive is aborted" : "the robot drives their car on"}.`)
      : h("p", { class: "muted small" }, "This protocol has no human partners (lobby activity shown from stored trials)."),
    h("h3", {}, "Waiting for a partner"),
    table(["Participant", "Label", th("Trial", "num"), th("Waiting", "num"), "Page"],
      lobby.waiting.map((w) => h("tr", { dataset: { waiting: w.public_id } },
        h("td", { class: "mono", title: w.public_id }, shortId(w.public_id)),
        h("td", {}, w.label ?? "–"),
        h("td", { class: "num" }, String(w.trial_index + 1)),
        h("td", { class: "num" }, `${num(w.waiting_s, 0)} s of ${num(w.timeout_s, 0)} s`),
        h("td", {}, w.connected ? badge("connected", "ok") : badge("disconnected", "warn")))),
      { empty: "Nobody waits now." }),
    h("h3", {}, "Pairs driving now"),
    table(["First (\"human\" car)", "Second (\"robot\" car)", "State", th("Tick", "num"), "Spectate"],
      lobby.pairs_now.map((p) => h("tr", { dataset: { pair: p.trial_id } },
        h("td", { class: "mono", title: p.human_public_id }, shortId(p.human_public_id), p.human_left ? [" ", badge("left", "warn")] : null),
        h("td", { class: "mono", title: p.robot_public_id }, shortId(p.robot_public_id), p.robot_left ? [" ", badge("left", "warn")] : null),
        h("td", {}, badge(p.state, p.state === "running" ? "live" : "info")),
        h("td", { class: "num" }, p.tick == null ? "–" : String(p.tick)),
        h("td", {}, h("a", { href: `#/live/${p.human_public_id}`, "aria-label": `Watch the pair's drive of ${shortId(p.human_public_id)}` }, "Watch")))),
      { empty: "No pair drives now." }));
}

function clientFlags(rows) {
  return table(
    ["Participant", "Label", "Trial", th("fps (median)", "num"), th("fps (5th pct.)", "num"), th("out of focus s", "num"),
      th("hidden s", "num"), "Why", "Analysis"],
    rows.map((f) =>
      h(
        "tr",
        { dataset: { trial: String(f.trial_id) } },
        h("td", { class: "mono", title: f.public_id }, shortId(f.public_id)),
        h("td", {}, f.label ?? "–"),
        h("td", {}, h("a", { href: `#/trials/${f.trial_id}` }, `#${f.trial_id}`, ` (index ${f.trial_index})`)),
        h("td", { class: "num" }, num(f.fps_median, 0)),
        h("td", { class: "num" }, num(f.fps_p5, 0)),
        h("td", { class: "num" }, num(f.blur_s, 1)),
        h("td", { class: "num" }, num(f.hidden_s, 1)),
        h("td", { class: "wrap" }, f.reasons.join("; ")),
        h("td", {}, f.excluded ? badge("excluded", "bad") : badge("kept", "info")),
      ),
    ),
    { empty: "No trial flagged: every measured page drew smoothly and kept the focus." },
  );
}

function deletions(rows) {
  return table(
    ["When", "Participant", "By", "Kind", th("Trials", "num"), "Reason"],
    rows.map((d) =>
      h(
        "tr",
        {},
        h("td", {}, when(d.at, true)),
        h("td", { class: "mono", title: d.participant_public_id }, shortId(d.participant_public_id)),
        h("td", {}, d.actor),
        h("td", {}, d.kind),
        h("td", { class: "num" }, String(d.trials_deleted)),
        h("td", { class: "wrap" }, d.reason),
      ),
    ),
    { empty: "No data deleted." },
  );
}

export function render(root, [id]) {
  const simulated = h("input", { type: "checkbox", id: "include-simulated" });
  const updated = h("span", { class: "updated" });
  const body = h("div", { id: "dashboard" }, h("p", { class: "muted" }, "Loading…"));
  let first = true;
  // deleting a participant's data: a box outside the refreshed part, naming whose data and asking why
  const reason = h("input", { type: "text", id: "delete-reason", maxlength: "500", required: true });
  const deleteWho = h("span", { class: "mono", id: "delete-who" });
  const deleteError = h("p", { class: "form-error", id: "delete-error", role: "alert" });
  const deleteYes = h("button", { type: "button", class: "btn btn-danger", id: "delete-confirm" }, "Delete their data");
  const deleteNo = h("button", { type: "button", class: "btn", id: "delete-cancel" }, "Cancel");
  const deleteBox = h("div", { class: "confirm-box", id: "delete-box", hidden: true },
    h("p", {}, "Delete every answer, drive and event of participant ", deleteWho,
      "? This cannot be undone; the deletion is logged with your name and the reason."),
    h("label", { for: "delete-reason" }, "Reason"), reason, h("div", { class: "actions" }, deleteYes, deleteNo), deleteError);
  let deleting = null;
  const onDelete = (p) => {
    deleting = p.public_id;
    deleteWho.textContent = `${shortId(p.public_id)}${p.label ? ` (${p.label})` : ""}`;
    reason.value = "";
    deleteError.textContent = "";
    deleteBox.hidden = false;
    reason.focus();
  };
  deleteNo.addEventListener("click", () => { deleteBox.hidden = true; });
  deleteYes.addEventListener("click", async () => {
    if (!reason.value.trim()) {
      deleteError.textContent = "Please give the reason.";
      return;
    }
    deleteYes.disabled = true;
    try {
      await post(`/api/admin/participants/${deleting}/delete`, { reason: reason.value.trim() });
      deleteBox.hidden = true;
      await load();
    } catch (e) {
      deleteError.textContent = e.message;
    } finally {
      deleteYes.disabled = false;
    }
  });
  // the experimenter's own run: the participant's pages, stored flagged pilot
  const pilotLink = h("span", { id: "pilot-out" });
  const pilot = h("button", { type: "button", class: "btn", id: "start-pilot" }, "Take the study as a pilot");
  pilot.addEventListener("click", async () => {
    try {
      const out = await post(`/api/admin/studies/${id}/pilot`);
      fill(pilotLink, h("a", { href: out.url, target: "_blank", rel: "noopener", id: "pilot-link" }, "open your pilot run"),
        " (flagged pilot, never analysed)");
      window.open(out.url, "_blank", "noopener");
    } catch (e) {
      fill(pilotLink, e.message);
    }
  });
  const plan = planning(id);
  root.append(
    h(
      "div",
      { class: "page-head" },
      h("h1", {}, "Dashboard"),
      updated,
      h("div", { class: "actions" }, h("label", { class: "check" }, simulated, "count simulated participants' trials"),
        pilot, pilotLink),
    ),
    deleteBox,
    body,
    plan.el,
  );
  async function load() {
    try {
      const d = await get(`/api/admin/studies/${id}/dashboard?include_simulated=${simulated.checked}`);
      const audit = await get(`/api/admin/studies/${id}/deletions`);
      const q = d.quota;
      const excludedPeople = new Set(d.exclusions.filter((x) => x.kind === "participant").map((x) => x.public_id));
      fill(body, 
        overloadNotice(d.nodes),
        h(
          "div",
          { class: "cards" },
          card(d.participants.length, "participants", "card-participants"),
          card(d.study.completed, "completed", "card-completed"),
          card(q.max_completed != null ? `${q.completed} / ${q.max_completed}` : `${q.completed} / –`,
            q.full ? "quota reached: the study link admits nobody new" : "completed / quota", "card-quota"),
          card(d.participants.filter((p) => p.live).length, "driving now", "card-live"),
          card(d.balance.analysed_trials, "analysed trials", "card-trials"),
          card(d.screened_out, "screened out (not eligible)", "card-screened-out"),
          card(excludedPeople.size, "participants excluded", "card-excluded"),
          card(d.exclusions.filter((x) => x.kind === "trial").length, "trials aborted", "card-aborted"),
        ),
        d.lobby ? [h("h2", {}, "Lobby (human partners)"), lobbyPanel(d.lobby)] : null,
        h("h2", {}, "Participants"),
        participants(d.participants, onDelete),
        h("h2", {}, "Trials flagged by the participant's page"),
        h("div", { id: "client-flags" }, clientFlags(d.client_flags)),
        h("div", { class: "cols" },
          h("section", {}, h("h2", {}, "Trials per condition"), conditions(d.conditions, d.balance)),
          h("section", {}, h("h2", {}, "Exclusions"), exclusions(d.exclusions))),
        h("h2", {}, "Criticality per condition"),
        h("div", { id: "criticality" }, criticality(d.conditions)),
        h("h2", {}, "Deleted data (audit)"),
        h("div", { id: "deletions" }, deletions(audit)),
        h("h2", {}, "Server nodes"),
        h("div", { id: "node-loads" }, nodeLoads(d.nodes)),
      );
      updated.textContent = `updated ${when(new Date().toISOString(), true)}, every ${REFRESH_MS / 1000} s`;
      first = false;
      await plan.load().catch((e) => { updated.textContent += ` (planning: ${e.message})`; });
    } catch (e) {
      if (first) fill(body, errorBox(e));
      else updated.textContent = `not updated: ${e.message}`;
    }
  }
  simulated.addEventListener("change", load);
  return poll(load, REFRESH_MS);
}
