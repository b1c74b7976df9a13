// The study's trials: a filterable table; a row opens the trial's replay.

import { get } from "../api.js";
import { badge, errorBox, fill, h, num, outcomeBadge, shortId, table, th, when, yesNo } from "../dom.js";

const PAGE = 200;

// An adaptive condition level: its value in the α filter, e.g. "adaptive:complement" or
// "adaptive:fixed:0.5" (sent as adaptive_rule and, for the fixed rule, alpha), and its name, as
// study_protocol's Adaptive.label gives it ("adaptive-complement", "adaptive-fixed-0.5").
function adaptiveLevel(rule, alpha) {
  const own = rule === "fixed" && alpha != null && alpha !== "" ? String(alpha) : null;
  return { value: ["adaptive", rule, own].filter(Boolean).join(":"), label: ["adaptive", rule, own].filter(Boolean).join("-") };
}

function select(id, label, options, value) {
  return h(
    "label",
    { class: "field" },
    h("span", {}, label),
    h("select", { id, name: id }, options.map(([v, text]) => h("option", { value: v, selected: v === value }, text))),
  );
}

export async function render(root, [id], ctx) {
  const st = await get(`/api/admin/studies/${id}`);
  const params = ctx.params;
  const c = st.protocol.conditions;
  const form = h(
    "form",
    { class: "panel filters", id: "trial-filters" },
    h("label", { class: "field" }, h("span", {}, "Participant (id, label or external id)"),
      h("input", { name: "participant", id: "participant", value: params.get("participant") ?? "", size: 22 })),
    select("outcome", "Outcome", [["", "any"], ["completed", "completed"], ["collision", "collision"], ["timeout", "timeout"], ["aborted", "aborted"], ["running", "running"]], params.get("outcome") ?? ""),
    select("practice", "Practice", [["all", "included"], ["exclude", "excluded"], ["only", "only practice"]], params.get("practice") ?? "all"),
    select("road_length_m", "Road", [["", "any"], ...c.road_lengths_m.map((r) => [String(r), `${r} m`])], params.get("road_length_m") ?? ""),
    select("alpha", "α", [["", "any"], ...c.alphas.map((a) => [String(a), String(a)]),
      ...(c.adaptive ?? []).map((ad) => adaptiveLevel(ad.rule, ad.alpha)).map((l) => [l.value, l.label])],
    params.get("adaptive_rule") ? adaptiveLevel(params.get("adaptive_rule"), params.get("alpha")).value : params.get("alpha") ?? ""),
    select("answered", "Answered", [["", "any"], ["true", "yes"], ["false", "no"]], params.get("answered") ?? ""),
    select("simulated", "Participants", [["", "all"], ["false", "people"], ["true", "bots"]], params.get("simulated") ?? ""),
    h("button", { type: "submit", class: "btn btn-primary" }, "Filter"),
    h("button", { type: "reset", class: "btn" }, "Clear"),
  );
  const result = h("div", { id: "trials" });
  const q = st.protocol.questionnaire;
  root.append(h("div", { class: "page-head" }, h("h1", {}, "Trials")), form, result);
  let offset = Number(params.get("offset") ?? 0) || 0;

  function query() {
    const out = new URLSearchParams();
    for (const el of form.elements) {
      if (el.name && el.value && !(el.name === "practice" && el.value === "all")) out.set(el.name, el.value.trim());
    }
    const alpha = out.get("alpha") ?? "";
    if (alpha.startsWith("adaptive:")) {
      // an adaptive level: its rule (and the fixed rule's alpha), not a fixed alpha
      const [, rule, value] = alpha.split(":");
      out.delete("alpha");
      out.set("adaptive_rule", rule);
      if (value) out.set("alpha", value);
    }
    return out;
  }

  async function load() {
    const qs = query();
    const shown = new URLSearchParams(qs);
    if (offset) shown.set("offset", String(offset));
    history.replaceState(null, "", `#/studies/${id}/trials${shown.toString() ? "?" + shown : ""}`);
    qs.set("limit", String(PAGE));
    qs.set("offset", String(offset));
    let data;
    try {
      data = await get(`/api/admin/studies/${id}/trials?${qs}`);
    } catch (e) {
      fill(result, errorBox(e));
      return;
    }
    const rows = data.rows.map((t) =>
      h(
        "tr",
        { class: "clickable", dataset: { trial: String(t.trial_id) }, onclick: () => (location.hash = `#/trials/${t.trial_id}`) },
        h("td", { class: "num" }, String(t.trial_id)),
        h("td", { class: "mono", title: t.public_id }, shortId(t.public_id), t.simulated ? [" ", badge("bot")] : null),
        h("td", {}, t.label ?? "–"),
        h("td", { class: "num" }, String(t.index), t.practice ? [" ", badge("practice")] : null),
        h("td", { class: "num" }, `${t.road_length_m}`),
        h("td", { class: "num" }, t.adaptive_rule ? h("span", { title: `adaptive; α ${t.alpha} at the start` },
          adaptiveLevel(t.adaptive_rule, t.alpha).label) : `${t.alpha}`),
        h("td", { dataset: { partner: t.partner ?? "robot" }, title: t.partner_public_id ? `with ${t.partner_public_id}` : null },
          t.partner === "human" ? badge("human", "info") : t.partner === "fallback" ? badge("fallback", "warn") : "robot"),
        h("td", { dataset: { cause: t.collision_cause ?? "" } }, outcomeBadge(t.outcome),
          t.collision_cause ? [" ", h("span", { class: "sub", title: "who caused the collision" }, `by ${t.collision_cause}`)] : null),
        h("td", {}, `${yesNo(t.human_success)} / ${yesNo(t.robot_success)}`),
        h("td", { class: "num" }, `${num(t.human_merge_time_s, 1)} / ${num(t.robot_merge_time_s, 1)}`),
        h("td", { class: "num" }, `${num(t.human_reward, 1)} / ${num(t.robot_reward, 1)}`),
        h("td", { class: "num" }, num(t.duration_s, 1)),
        h("td", { class: "num", dataset: { ttc: t.min_ttc_s ?? "" },
          title: t.min_lateral_gap_m == null ? "criticality not computed" : `PET ${num(t.pet_s, 2)} s · max DRAC ${num(t.max_drac_mps2, 2)} m/s²` },
          t.min_ttc_s == null ? "–" : num(t.min_ttc_s, 2)),
        q.map((question, i) => {
          const a = t.answers[i];
          return h("td", { title: question.text }, a ? a.label : "–");
        }),
        h("td", {}, when(t.started_at)),
      ),
    );
    const pager = h(
      "div",
      { class: "controls" },
      h("span", { class: "muted", id: "trials-count" }, data.total ? `${offset + 1}–${offset + data.rows.length} of ${data.total} trials` : "0 trials"),
      h("button", { type: "button", class: "btn btn-small", disabled: offset === 0, onclick: () => { offset = Math.max(0, offset - PAGE); load(); } }, "Previous"),
      h("button", { type: "button", class: "btn btn-small", disabled: offset + data.rows.length >= data.total, onclick: () => { offset += PAGE; load(); } }, "Next"),
    );
    fill(result, 
      pager,
      table(
        [th("ID", "num"), "Participant", "Label", th("Trial", "num"), th("Road [m]", "num"), th("α", "num"), th("Partner", "", "who drove the other car: the robot, another participant (human), or the robot after the lobby's timeout (fallback)"), "Outcome",
          "Success human / robot", th("Merge time [s] h / r", "num"), th("Reward h / r", "num"), th("Duration [s]", "num"),
          th("Min TTC [s]", "num", "minimum time to collision (– : the cars never closed in one lane band)"),
          ...q.map((question, i) => th(`Q${i + 1}`, "", question.text)), "Started"],
        rows,
        { empty: "No trial matches." },
      ),
    );
  }

  form.addEventListener("submit", (e) => {
    e.preventDefault();
    offset = 0;
    load();
  });
  form.addEventListener("change", () => {
    offset = 0;
    load();
  });
  form.addEventListener("reset", () => setTimeout(() => { offset = 0; load(); }, 0));
  await load();
}
