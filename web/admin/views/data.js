// Downloads: the export (zip of the tidy tables and the codebook), the analysis report and the study archive.

import { download } from "../api.js";
import { errorBox, fill, h } from "../dom.js";

export function render(root, [id]) {
  const message = h("div", { id: "data-message" });
  const simulated = h("input", { type: "checkbox", id: "report-simulated" });

  function button(label, idAttr, path, fallback, busyText) {
    const btn = h("button", { type: "button", class: "btn btn-primary", id: idAttr }, label);
    btn.addEventListener("click", async () => {
      btn.disabled = true;
      const old = btn.textContent;
      btn.textContent = busyText;
      fill(message);
      try {
        const got = await download(typeof path === "function" ? path() : path, fallback);
        fill(message, h("div", { class: "notice ok" }, `Downloaded ${got.name} (${(got.size / 1024).toFixed(0)} KiB).`));
      } catch (e) {
        fill(message, errorBox(e));
      } finally {
        btn.disabled = false;
        btn.textContent = old;
      }
    });
    return btn;
  }

  const reportQuery = (format) => `/api/admin/studies/${id}/report?format=${format}${simulated.checked ? "&include_simulated=true" : ""}`;
  root.append(
    h("div", { class: "page-head" }, h("h1", {}, "Data")),
    message,
    h(
      "div",
      { class: "cols" },
      h(
        "section",
        { class: "panel" },
        h("h2", {}, "Export"),
        h("p", {}, "The study's data as tidy CSV tables (studies, participants, trials, responses, ticks, events), "
          + "the protocol as stored, and codebook.md describing every column. This is what the analysis reads."),
        h("div", { class: "controls" },
          button("Download export (zip)", "download-export", `/api/admin/studies/${id}/export.zip`, `study${id}-export.zip`, "Exporting…")),
        h("p", { class: "muted small" }, "Read in one snapshot, so the tables agree with each other even while participants drive."),
      ),
      h(
        "section",
        { class: "panel" },
        h("h2", {}, "Analysis report"),
        h("p", {}, "The paper's measures, statistics and figures from this study's data (merge-study report), "
          + "after the protocol's exclusions. Making it takes a few seconds."),
        h("div", { class: "controls" },
          button("Download report (HTML)", "download-report", () => reportQuery("html"), `study${id}-report.html`, "Analysing…"),
          button("Report folder (zip)", "download-report-zip", () => reportQuery("zip"), `study${id}-report.zip`, "Analysing…")),
        h("label", { class: "check" }, simulated, "analyse simulated participants too"),
      ),
      h(
        "section",
        { class: "panel" },
        h("h2", {}, "Study archive"),
        h("p", {}, "One zip for reviewers and repositories, readable without this tool: the export and codebook, "
          + "datapackage.json (Frictionless) and dataset_description.json (Psych-DS), the protocol files with "
          + "their hash, the code version and every package version, and the report (merge-study archive)."),
        h("div", { class: "controls" },
          button("Download archive (zip)", "download-archive",
            () => `/api/admin/studies/${id}/archive.zip${simulated.checked ? "?include_simulated=true" : ""}`,
            `study${id}-archive.zip`, "Archiving…")),
        h("p", { class: "muted small" }, "The report in it follows the checkbox above."),
      ),
    ),
  );
}
