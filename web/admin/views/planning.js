// The dashboard's planning section: the power curve of the study's protocol with a shipped or a fitted
// population (`merge-study power` as a job on the server), and fitting the study's own participants to
// themselves (`merge-study calibrate --study-id`), whose population the power curve can then use.

import { get, post } from "../api.js";
import { badge, dash, fill, h, num, table, th, when } from "../dom.js";

const SVG = "http://www.w3.org/2000/svg";
const COLOURS = ["#1f5fbf", "#c85a00", "#248a24", "#9467bd", "#d62728", "#00838f", "#7f7f7f", "#8c564b"];
const DASHES = ["", "6 3", "2 3", "8 3 2 3"]; // the line's pattern too: colour is never the only cue

function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) if (v != null) el.setAttribute(k, String(v));
  for (const c of children) if (c != null) el.append(typeof c === "string" ? document.createTextNode(c) : c);
  return el;
}

/** Power against N per test, the 80 % line, as an SVG (keys: the tests shown, in order). */
export function powerChart(result, keys) {
  const W = 640, H = 300, L = 48, R = 12, T = 12, B = 40;
  const sizes = result.sizes;
  const xmin = Math.min(...sizes), xmax = Math.max(...sizes);
  const x = (n) => L + (xmax === xmin ? 0.5 : (n - xmin) / (xmax - xmin)) * (W - L - R);
  const y = (p) => T + (1 - p) * (H - T - B);
  const svg = s("svg", { viewBox: `0 0 ${W} ${H}`, width: "100%", role: "img", id: "power-chart",
    "aria-label": `Power of ${keys.length} tests at ${sizes.join(", ")} participants` });
  for (const p of [0, 0.2, 0.4, 0.6, 0.8, 1]) {
    svg.append(s("line", { x1: L, x2: W - R, y1: y(p), y2: y(p), stroke: p === 0.8 ? "#444" : "#ddd",
      "stroke-dasharray": p === 0.8 ? "4 3" : null }));
    svg.append(s("text", { x: L - 6, y: y(p) + 4, "text-anchor": "end", "font-size": 11 }, `${Math.round(p * 100)} %`));
  }
  for (const n of sizes) svg.append(s("text", { x: x(n), y: H - B + 16, "text-anchor": "middle", "font-size": 11 }, String(n)));
  svg.append(s("text", { x: (L + W - R) / 2, y: H - 6, "text-anchor": "middle", "font-size": 12 }, "participants (N)"));
  keys.forEach((key, i) => {
    const per = result.tests[key];
    const pts = sizes.map((n) => [x(n), y(per[String(n)].power)]);
    const colour = COLOURS[i % COLOURS.length];
    svg.append(s("polyline", { points: pts.map((p) => p.join(",")).join(" "), fill: "none", stroke: colour,
      "stroke-width": 2, "stroke-dasharray": DASHES[i % DASHES.length] || null,
      "data-test": key }, s("title", {}, key)));
    for (const [px, py] of pts) svg.append(s("circle", { cx: px, cy: py, r: 3, fill: colour }));
  });
  return svg;
}

function powerTable(result, keys) {
  const colour = (i) => h("span", { class: "swatch", title: `line ${i + 1}` }, String(i + 1));
  return table(
    ["", "Test", ...result.sizes.map((n) => th(`N = ${n}`, "num")), th("Smallest N ≥ 80 %", "num")],
    keys.map((key, i) => {
      const per = result.tests[key];
      const row = h("tr", { dataset: { test: key } }, h("td", {}, colour(i)), h("td", { class: "mono" }, key),
        result.sizes.map((n) => {
          const c = per[String(n)];
          return h("td", { class: "num", title: `95 % interval ${num(c.ci_low)}–${num(c.ci_high)}` }, `${Math.round(c.power * 100)} %`);
        }),
        h("td", { class: "num" }, result.smallest_n[key] ?? "none tried"));
      const sw = row.querySelector(".swatch");
      sw.style.color = COLOURS[i % COLOURS.length];
      return row;
    }),
  );
}

function fitTable(rows) {
  return table(
    ["Participant", th("alpha_H", "num"), th("range", "num"), th("delay (s)", "num"), th("noise", "num"),
      th("actions explained", "num"), th("actions", "num")],
    rows.map((r) => h("tr", {}, h("td", { class: "mono", title: r.participant }, r.participant.slice(0, 8)),
      h("td", { class: "num" }, num(r.selfishness)), h("td", { class: "num" }, `${num(r.selfishness_low)}–${num(r.selfishness_high)}`),
      h("td", { class: "num" }, num(r.delay_s, 1)), h("td", { class: "num" }, num(r.noise, 3)),
      h("td", { class: "num" }, `${Math.round(r.matched * 100)} %`), h("td", { class: "num" }, String(r.actions)))),
    { empty: "No participant fitted." },
  );
}

function state(job) {
  if (job.state === "none") return h("span", { class: "muted" }, "not run yet");
  const kinds = { running: "live", done: "ok", failed: "bad" };
  const t = job.ended_at ?? job.started_at;
  return [badge(job.state, kinds[job.state]), " ", h("span", { class: "muted" },
    job.state === "running" ? `since ${when(new Date(job.started_at * 1000).toISOString(), true)}`
      : `at ${when(new Date(t * 1000).toISOString(), true)}`),
    job.message ? [" ", h("span", { class: "form-error", role: "alert" }, job.message)] : null];
}

// the tests the chart shows: the paper's (the merge-time ANOVAs, the fair-alpha t-test) first
const PREFERRED = [/anova/i, /ttest|t_test/i];
function shown(result) {
  const keys = Object.keys(result.tests);
  const rank = (k) => { const i = PREFERRED.findIndex((re) => re.test(k)); return i < 0 ? PREFERRED.length : i; };
  return keys.sort((a, b) => rank(a) - rank(b) || a.localeCompare(b)).slice(0, 8);
}

/** The section and its refresh; `id` the study's. */
export function planning(id) {
  const pop = h("select", { id: "power-population" });
  const sizes = h("input", { type: "text", id: "power-sizes", value: "10,21,40", size: 12 });
  const reps = h("input", { type: "number", id: "power-replicates", value: "100", min: "10", max: "1000", step: "10" });
  const runPower = h("button", { type: "button", class: "btn", id: "power-run" }, "Compute the power curve");
  const powerState = h("span", { id: "power-state", role: "status", "aria-live": "polite" });
  const powerOut = h("div", { id: "power-out" });
  const simulated = h("input", { type: "checkbox", id: "fit-include-simulated" });
  const runFit = h("button", { type: "button", class: "btn", id: "fit-run" }, "Fit the participants");
  const fitState = h("span", { id: "fit-state", role: "status", "aria-live": "polite" });
  const fitOut = h("div", { id: "fit-out" });
  const formError = h("p", { class: "form-error", id: "planning-error", role: "alert" });
  let shipped = [];
  let lastPower = null;
  let lastFit = null;

  async function options(hasFit) {
    if (!shipped.length) shipped = await get("/api/admin/populations");
    const chosen = pop.value;
    const opts = shipped.map((p) => h("option", { value: p.id, title: p.description },
      `${p.name}${p.fitted ? " (fitted to the paper)" : " (not fitted)"}`));
    if (hasFit) opts.push(h("option", { value: "fitted" }, "this study's participants (fitted)"));
    fill(pop, opts);
    if ([...pop.options].some((o) => o.value === chosen)) pop.value = chosen;
  }

  runPower.addEventListener("click", async () => {
    formError.textContent = "";
    const list = sizes.value.split(",").map((x) => Number(x.trim())).filter((x) => x);
    try {
      await post(`/api/admin/studies/${id}/power`, { population: pop.value, sizes: list, replicates: Number(reps.value) });
      await load();
    } catch (e) {
      formError.textContent = e.message;
    }
  });
  runFit.addEventListener("click", async () => {
    formError.textContent = "";
    try {
      await post(`/api/admin/studies/${id}/fit`, { include_simulated: simulated.checked });
      await load();
    } catch (e) {
      formError.textContent = e.message;
    }
  });

  const el = h("section", { id: "planning" },
    h("h2", {}, "Planning: power and the participants' fit"),
    h("p", { class: "muted" }, "Simulated studies of this protocol, run on the server at the lowest priority (drives go first). ",
      "The power of a test is the share of simulated studies in which it gave p < .05; the simulated humans are not people ",
      "unless their population was fitted to people (docs/fidelity.md)."),
    h("div", { class: "actions" },
      h("label", { for: "power-population" }, "Population "), pop,
      h("label", { for: "power-sizes" }, " Sizes "), sizes,
      h("label", { for: "power-replicates" }, " Studies per size "), reps, runPower),
    h("p", {}, "Power: ", powerState),
    powerOut,
    h("div", { class: "actions" },
      h("label", { class: "check" }, simulated, "include simulated participants"), runFit),
    h("p", {}, "Fit: ", fitState),
    fitOut,
    formError);

  async function load() {
    const [pw, ft] = await Promise.all([get(`/api/admin/studies/${id}/power`), get(`/api/admin/studies/${id}/fit`)]);
    await options(ft.state === "done");
    fill(powerState, state(pw));
    fill(fitState, state(ft));
    runPower.disabled = pw.state === "running";
    runFit.disabled = ft.state === "running";
    const pkey = JSON.stringify([pw.state, pw.ended_at]);
    if (pkey !== lastPower) {
      lastPower = pkey;
      if (pw.state === "done" && pw.result) {
        const keys = shown(pw.result);
        fill(powerOut, h("p", { class: "muted" }, `${pw.result.replicates} studies per size, from ${pw.result.pool_participants} `,
          `simulated participants (population ${pw.params.population}).`), powerChart(pw.result, keys), powerTable(pw.result, keys));
      } else fill(powerOut);
    }
    const fkey = JSON.stringify([ft.state, ft.ended_at]);
    if (fkey !== lastFit) {
      lastFit = fkey;
      if (ft.state === "done" && ft.result) {
        const p = ft.result.population;
        fill(fitOut, fitTable(ft.result.participants),
          h("p", {}, "Fitted population: alpha_H ", h("span", { class: "mono" }, JSON.stringify(p.selfishness ?? dash)),
            ", delay ", h("span", { class: "mono" }, JSON.stringify(p.delay_s ?? dash)), ". ",
            h("a", { href: `/api/admin/studies/${id}/fit/population.toml`, id: "fit-download" }, "Download the population file")));
      } else fill(fitOut);
    }
  }
  return { el, load };
}
