// The non-driving steps of the participant flow (docs/protocol.md, "Participant flow").
// Each view function returns { el, focusTarget, destroy? }. `ctx` gives:
//   ctx.submit(action, body) -> Promise: posts, then the app renders the returned state; it
//                               rejects with an ApiError only for 422/413 (shown inline).
//   ctx.store                   small persistent notes (drafts survive a refresh)
//   ctx.driveLabel              "the practice drive" / "drive 3" for the current trial

import { RoadView, indicatorLit, layoutFor, LANDSCAPE_VIEW, PORTRAIT_VIEW } from "/web/common/road.js";
import { webglAvailable } from "/web/common/webgl.js";
import { focusElement, h } from "./dom.js";
import { gamepadSection } from "./gamepadview.js"; // the mapping page of a wheel, pedals or gamepad
import { formatNumber, N_, t } from "./i18n.js";

/** The server's HTML in a prose block; returns [block, its first heading]. */
function serverText(html, fallbackHeading) {
  const block = h("div", { class: "prose", html: html ?? "" });
  let heading = block.querySelector("h1, h2");
  if (!heading) {
    heading = h("h1", {}, t(fallbackHeading));
    block.prepend(heading);
  }
  heading.setAttribute("tabindex", "-1");
  return [block, heading];
}

function page(...children) {
  return h("section", { class: "page" }, h("div", { class: "card" }, ...children));
}

function namedPage(name, ...children) {
  const el = page(...children);
  el.classList.add(name);
  return el;
}

function setBusy(button, busy, busyText) {
  if (busy) {
    button.dataset.label = button.dataset.label ?? button.textContent;
    button.textContent = busyText;
    button.disabled = true;
    button.setAttribute("aria-busy", "true");
  } else {
    if (button.dataset.label) button.textContent = button.dataset.label;
    button.disabled = false;
    button.removeAttribute("aria-busy");
  }
}

/** What the page says when the server refused an answer: its own words (the catalogue's), by the
 * refusal's status, never the server's English message (which is for developers). */
function errorText(err) {
  if (err?.status === 413) return t("This was too long to send. Please shorten your answer and try again.");
  return t("This was not accepted. Please check your answers and try again.");
}

// --- consent ---

export function consentView(state, ctx) {
  const [text, heading] = serverText(state.text_html, "Consent");
  // told before consenting: the drives are steered with the arrow keys or a gamepad (a touch screen alone cannot)
  const keyboardNotice = ctx.touchOnly
    ? h(
        "p",
        { class: "notice notice-warn", id: "keyboard-notice", role: "note" },
        t("This study needs a keyboard or a gamepad: you drive with the arrow keys or a steering wheel. This device "
          + "seems to have only a touch screen. Please open the link on a computer with a keyboard, or connect a "
          + "gamepad."),
      )
    : null;
  const error = h("p", { class: "form-error", id: "consent-error", role: "alert" });
  const agree = h("button", { type: "button", class: "button primary", id: "consent-agree" }, t("I agree"));
  const decline = h("button", { type: "button", class: "button secondary", id: "consent-decline" }, t("I do not agree"));
  const confirmYes = h(
    "button",
    { type: "button", class: "button danger", id: "consent-decline-confirm" },
    t("Yes, I do not want to take part"),
  );
  const confirmNo = h("button", { type: "button", class: "button secondary", id: "consent-decline-cancel" }, t("Go back"));
  const confirmText = h(
    "p",
    { class: "confirm-text", id: "consent-decline-text", tabindex: "-1" },
    t("Are you sure? If you do not agree, the study ends here and you cannot take part later with this link."),
  );
  const confirm = h("div", { class: "confirm", id: "consent-decline-box", hidden: true }, confirmText, h("div", { class: "actions" }, confirmYes, confirmNo));
  const actions = h("div", { class: "actions", id: "consent-actions" }, agree, decline);

  async function send(answer, button) {
    error.textContent = "";
    for (const b of [agree, decline, confirmYes, confirmNo]) b.disabled = true;
    setBusy(button, true, t("Please wait…"));
    try {
      await ctx.submit("consent", { agree: answer });
    } catch (err) {
      error.textContent = errorText(err);
      for (const b of [agree, decline, confirmYes, confirmNo]) b.disabled = false;
      setBusy(button, false);
    }
  }

  agree.addEventListener("click", () => send(true, agree));
  decline.addEventListener("click", () => {
    actions.hidden = true;
    confirm.hidden = false;
    focusElement(confirmText);
    confirm.scrollIntoView({ block: "nearest" });
  });
  confirmNo.addEventListener("click", () => {
    confirm.hidden = true;
    actions.hidden = false;
    focusElement(decline);
  });
  confirmYes.addEventListener("click", () => send(false, confirmYes));

  return { el: page(keyboardNotice, text, actions, confirm, error), focusTarget: heading };
}

// --- withdrawal ---

/** The confirm page of the "Withdraw from the study" link; `ctx.cancel()` goes back to the step. */
export function withdrawView(state, ctx) {
  const heading = h("h1", { tabindex: "-1" }, t("Withdraw from the study"));
  const what =
    state.on_withdraw === "flag"
      ? t("What you have done so far is kept in the study's records, marked as withdrawn, and is never analysed or "
        + "shared.")
      : t("Everything you have answered and driven so far is deleted.");
  const error = h("p", { class: "form-error", id: "withdraw-error", role: "alert" });
  const yes = h("button", { type: "button", class: "button danger", id: "withdraw-confirm" }, t("Yes, withdraw"));
  const no = h("button", { type: "button", class: "button secondary", id: "withdraw-cancel" }, t("No, go back"));
  yes.addEventListener("click", async () => {
    error.textContent = "";
    no.disabled = true;
    setBusy(yes, true, t("Please wait…"));
    try {
      await ctx.submit("withdraw", { confirm: true });
    } catch (err) {
      error.textContent = errorText(err);
      no.disabled = false;
      setBusy(yes, false);
    }
  });
  no.addEventListener("click", () => ctx.cancel());
  const el = namedPage(
    "withdraw-page",
    heading,
    h("p", { class: "lead", id: "withdraw-text" }, t("You can stop taking part at any time, without giving a reason."), " ", what),
    h("p", {}, t("If a drive is running, it stops now. You cannot take part again with this link.")),
    h("div", { class: "actions" }, yes, no),
    error,
  );
  return { el, focusTarget: heading };
}

// --- demographics ---

export function demographicsView(state, ctx) {
  const spec = state.demographics ?? {};
  const genders = spec.genders ?? [];
  const ageMin = Number.isFinite(spec.age_min) ? spec.age_min : 18;
  const ageMax = Number.isFinite(spec.age_max) ? spec.age_max : 100;
  const draft = ctx.store.get("demographics") ?? {};

  const heading = h("h1", { tabindex: "-1" }, t("About you"));
  const intro = h("p", { class: "lead" }, t("Three short questions before the drives."));

  const fieldError = (id) => h("p", { class: "field-error", id, hidden: true });

  const genderError = fieldError("gender-error");
  const gender = h(
    "select",
    { id: "gender", name: "gender", "aria-describedby": "gender-error" },
    h("option", { value: "" }, t("Please choose…")),
    genders.map((g) => h("option", { value: g.value }, g.label)),
  );
  if (draft.gender && genders.some((g) => g.value === draft.gender)) gender.value = draft.gender;
  const genderField = h("div", { class: "field" }, h("label", { for: "gender" }, t("Gender")), gender, genderError);

  const ageError = fieldError("age-error");
  const age = h("input", {
    id: "age",
    name: "age",
    type: "number",
    inputmode: "numeric",
    min: ageMin,
    max: ageMax,
    step: 1,
    autocomplete: "off",
    "aria-describedby": "age-hint age-error",
  });
  if (draft.age != null) age.value = draft.age;
  const ageField = h(
    "div",
    { class: "field" },
    h("label", { for: "age" }, t("Age")),
    h("p", { class: "field-hint", id: "age-hint" }, t("In years ({min} to {max}).", { min: ageMin, max: ageMax })),
    age,
    ageError,
  );

  const licenceError = fieldError("licence-error");
  const radio = (id, value, label) =>
    h(
      "label",
      { class: "choice", for: id },
      h("input", { type: "radio", id, name: "driving_licence", value, checked: draft.licence === value }),
      h("span", {}, label),
    );
  const licenceField = h(
    "fieldset",
    { class: "field", id: "licence", "aria-describedby": "licence-error" },
    h("legend", {}, t("Do you hold a driving licence?")),
    h("div", { class: "choices" }, radio("licence-yes", "yes", t("Yes")), radio("licence-no", "no", t("No"))),
    licenceError,
  );

  const formError = h("p", { class: "form-error", id: "demographics-error", role: "alert" });
  const submit = h("button", { type: "submit", class: "button primary", id: "demographics-submit" }, t("Continue"));
  const form = h(
    "form",
    { id: "demographics-form", novalidate: true },
    genderField,
    ageField,
    licenceField,
    h("div", { class: "actions" }, submit),
    formError,
  );

  const licenceValue = () => form.querySelector('input[name="driving_licence"]:checked')?.value ?? null;
  const saveDraft = () => ctx.store.set("demographics", { gender: gender.value, age: age.value, licence: licenceValue() });

  function show(errorEl, control, message) {
    errorEl.textContent = message ?? "";
    errorEl.hidden = !message;
    if (message) control.setAttribute("aria-invalid", "true");
    else control.removeAttribute("aria-invalid");
  }

  function validate() {
    const problems = [];
    const g = gender.value;
    show(genderError, gender, g ? null : t("Please choose an answer."));
    if (!g) problems.push(gender);

    const raw = age.value.trim();
    let ageMessage = null;
    if (raw === "") ageMessage = t("Please enter your age in years.");
    else if (!/^\d+$/.test(raw)) ageMessage = t("Please enter your age as a whole number, for example 34.");
    else if (Number(raw) < ageMin || Number(raw) > ageMax) ageMessage = t("Please enter an age from {min} to {max}.", { min: ageMin, max: ageMax });
    show(ageError, age, ageMessage);
    if (ageMessage) problems.push(age);

    const l = licenceValue();
    show(licenceError, licenceField, l ? null : t("Please choose Yes or No."));
    if (!l) problems.push(form.querySelector("#licence-yes"));
    return problems;
  }

  let tried = false;
  form.addEventListener("input", () => {
    saveDraft();
    if (tried) validate();
  });
  form.addEventListener("change", () => {
    saveDraft();
    if (tried) validate();
  });

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    tried = true;
    formError.textContent = "";
    const problems = validate();
    if (problems.length) {
      focusElement(problems[0]);
      return;
    }
    setBusy(submit, true, t("Saving…"));
    try {
      await ctx.submit("demographics", {
        gender: gender.value,
        age: Number(age.value.trim()),
        driving_licence: licenceValue() === "yes",
      });
      ctx.store.remove("demographics");
    } catch (err) {
      formError.textContent = errorText(err);
      setBusy(submit, false);
    }
  });

  return { el: page(heading, intro, form), focusTarget: heading };
}

// --- instructions ---

/**
 * The instructions' picture: the start of a drive drawn by the driving view's renderer, in the layout
 * the drive will have in this window (road left to right on a landscape window) and at the drive's
 * scale, the other car's indicator blinking. Returns { el, destroy }.
 */
function previewFigure(preview, { named = false } = {}) {
  const canvas = h("canvas", {
    id: "preview-road",
    role: "img",
    "data-view": "top-down",
    "aria-label": t("Picture: your white car and the other car side by side at the start; the other car's indicator blinks"),
  });
  const layout = layoutFor(window.innerWidth, window.innerHeight);
  const el = h(
    "figure",
    { class: `preview preview-${layout}`, id: "preview" },
    canvas,
    h(
      "figcaption",
      {},
      named ? t("What you will see: the road from above.") + " " : null,
      t("The start of a drive: your white car and the other car side by side. The other car's indicator "
        + "blinks on the side of the lane it wants to reach."),
    ),
  );
  const view = new RoadView(canvas, preview);
  let raf = null;
  const draw = (now) => {
    // the same metres per pixel as the drive in this window (its road view fills the window)
    const preset = layout === "landscape" ? LANDSCAPE_VIEW : PORTRAIT_VIEW;
    const spanM = preset.behindM + preset.aheadM;
    const windowLong = layout === "landscape" ? window.innerWidth : window.innerHeight;
    const pictureLong = layout === "landscape" ? canvas.clientWidth : canvas.clientHeight;
    const viewLengthM = Math.min(spanM, Math.max(20, (spanM * pictureLong) / Math.max(1, windowLong)));
    view.draw(preview.frame, preview.frame, 1, {
      nowMs: now,
      layout,
      viewLengthM,
      anchor: 0.5,
      markers: false,
    });
    raf = requestAnimationFrame(draw);
  };
  raf = requestAnimationFrame(draw);
  return { el, destroy: () => cancelAnimationFrame(raf) };
}

const NO_WEBGL_NOTE = N_("(This browser cannot show the view from the driver's seat here, so the picture shows the "
  + "road from above.)");

/**
 * The same start drawn from the driver's seat by the first-person renderer (web/common/firstperson.js,
 * WebGL), for a study driven in the first-person view (or "vr", drawn as first-person on a screen): both
 * cars side by side, the other car's indicator blinking. It draws again only when the blink or the
 * picture's size changes, and gives its WebGL context back when the page moves on. Should the renderer
 * fail to start, `onFail()` gives what takes the figure's place. Returns { el, destroy }.
 */
function firstPersonFigure(preview, onFail) {
  const canvas = h("canvas", {
    id: "preview-driver",
    role: "img",
    "data-view": "first-person",
    "aria-label": t("Picture: the view from the driver's seat of your car at the start: the road ahead, three mirrors "
      + "and the speedometer; the other car is beside you, its indicator blinking"),
  });
  const el = h(
    "figure",
    { class: "preview preview-first-person", id: "preview-first-person" },
    canvas,
    h(
      "figcaption",
      {},
      t("What you will see: the view from the driver's seat of your car, with the road ahead through the "
        + "windscreen, three mirrors and the speedometer. At the start the other car is beside you; its indicator "
        + "blinks on the side of the lane it wants to reach."),
    ),
  );
  let view = null;
  let raf = null;
  let gone = false;
  let instead = null;
  let drawn = null; // what the last picture showed: the blink and the size
  const fail = (err) => {
    console.warn("the first-person picture could not be drawn", err);
    cancelAnimationFrame(raf);
    view?.dispose();
    view = null;
    if (gone || instead) return;
    instead = onFail();
    el.replaceWith(instead.el);
  };
  const draw = (now) => {
    raf = requestAnimationFrame(draw);
    const key = `${indicatorLit(now)} ${canvas.clientWidth}x${canvas.clientHeight}`;
    if (key === drawn) return;
    drawn = key;
    try {
      view.draw(preview.frame, preview.frame, 1, { nowMs: now });
      canvas.dataset.drawn = String(Number(canvas.dataset.drawn ?? 0) + 1); // pictures drawn (for tests)
    } catch (err) {
      fail(err);
    }
  };
  import("/web/common/firstperson.js")
    .then(({ FirstPersonView }) => {
      if (gone) return;
      view = new FirstPersonView(canvas, preview);
      raf = requestAnimationFrame(draw);
    })
    .catch(fail);
  const destroy = () => {
    gone = true;
    cancelAnimationFrame(raf);
    view?.dispose(); // the WebGL context, given back at once
    view = null;
    instead?.destroy?.();
  };
  return { el, destroy };
}

/** The pictures of the views this participant drives in (state.views): top-down, first-person or both
 * (a participant who drives both views sees both, each captioned). Returns { el, destroy }. */
function previewFigures(state) {
  const kinds = [];
  for (const v of state.views?.length ? state.views : ["top-down"]) {
    const kind = v === "top-down" ? "top-down" : "first-person"; // "vr" is drawn as first-person on a screen
    if (!kinds.includes(kind)) kinds.push(kind);
  }
  const noteEl = () => h("p", { class: "preview-note", id: "preview-note" }, t(NO_WEBGL_NOTE));
  const fromAbove = () => {
    // instead of the first-person picture: the one from above, with a note
    const fig = previewFigure(state.preview);
    fig.el.append(noteEl());
    return fig;
  };
  // without WebGL: the picture from above, once, even if the study has both views
  if (kinds.includes("first-person") && !webglAvailable()) return fromAbove();
  if (kinds.length === 1) {
    return kinds[0] === "top-down" ? previewFigure(state.preview) : firstPersonFigure(state.preview, fromAbove);
  }
  const figures = kinds.map((kind) =>
    kind === "top-down" ? previewFigure(state.preview, { named: true })
      : firstPersonFigure(state.preview, () => ({ el: noteEl() })));
  return {
    el: h(
      "div",
      { class: "previews", id: "previews" },
      h("p", { class: "previews-lead" }, t("Your drives are shown in two ways; you will drive in each of them:")),
      figures.map((f) => f.el),
    ),
    destroy: () => figures.forEach((f) => f.destroy()),
  };
}

export function instructionsView(state, ctx) {
  const [text, heading] = serverText(state.text_html, N_("How to drive"));
  const figure = state.preview ? previewFigures(state) : null;
  const error = h("p", { class: "form-error", id: "instructions-error", role: "alert" });
  const start = h("button", { type: "button", class: "button primary", id: "instructions-start" }, t("Start the practice drive"));
  start.addEventListener("click", async () => {
    error.textContent = "";
    setBusy(start, true, t("Starting…"));
    try {
      await ctx.submit("instructions", {});
    } catch (err) {
      error.textContent = errorText(err);
      setBusy(start, false);
    }
  });
  // the picture goes right after the paragraph that explains the indicator, else after the text
  // (the word as the texts of the participant's language write it: the catalogue's "indicator")
  const word = t("indicator").toLowerCase();
  const about = [...text.querySelectorAll("p")].find((el) => el.textContent.toLowerCase().includes(word));
  if (figure && about) about.after(figure.el);
  // before the practice drive: a wheel, pedals or a gamepad can be connected and tried (keyboard only: a note)
  const pads = gamepadSection(ctx);
  return {
    el: page(text, figure && !about ? figure.el : null, pads.el, h("div", { class: "actions" }, start), error),
    focusTarget: heading,
    destroy: () => {
      figure?.destroy();
      pads.destroy();
    },
  };
}

// --- questions ---

export function questionsView(state, ctx) {
  const trialIndex = state.trial_index;
  const questions = state.questions ?? [];
  const draftKey = `answers:${trialIndex}`;
  const draft = ctx.store.get(draftKey) ?? {};
  // Response time runs from when the questions were first shown, across refreshes.
  const shownAt = Number.isFinite(draft.shownAt) ? draft.shownAt : Date.now();
  const chosen = { ...(draft.chosen ?? {}) };
  const save = (extra = {}) => ctx.store.set(draftKey, { ...ctx.store.get(draftKey), shownAt, chosen, ...extra });
  save();

  const heading = h("h1", { tabindex: "-1" }, ctx.driveLabel);
  const intro = h("p", { class: "lead" }, t("Please answer both questions about the drive you just did."));

  const submit = h("button", { type: "submit", class: "button primary", id: "answers-submit", disabled: true }, t("Continue"));
  const error = h("p", { class: "form-error", id: "answers-error", role: "alert" });
  const hint = h("span", { class: "actions-hint", id: "answers-hint" }, t("Please answer both questions to continue."));

  const fieldsets = questions.map((q) => {
    const helpId = `${q.id}-help`;
    const options = q.options.map((o) => {
      const inputId = `${q.id}-${o.value}`;
      const input = h("input", {
        type: "radio",
        id: inputId,
        name: q.id,
        value: String(o.value),
        checked: chosen[q.id] === o.value,
      });
      input.addEventListener("change", () => {
        if (!input.checked) return;
        chosen[q.id] = o.value;
        save();
        update();
      });
      return h(
        "label",
        { class: "answer", for: inputId, dataset: { q: q.id, value: String(o.value) } },
        input,
        h("span", { class: "answer-face" }, o.label),
      );
    });
    return h(
      "fieldset",
      { class: "question", id: `question-${q.id}`, "aria-describedby": q.help ? helpId : null },
      h("legend", {}, q.text),
      q.help ? h("p", { class: "help", id: helpId }, q.help) : null,
      h("div", { class: "answers" }, options),
    );
  });

  const complete = () => questions.every((q) => chosen[q.id] != null);
  const update = () => {
    submit.disabled = !complete() || submit.getAttribute("aria-busy") === "true";
    hint.hidden = complete();
  };

  const form = h("form", { id: "answers-form", novalidate: true }, fieldsets, h("div", { class: "actions" }, submit, hint), error);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    if (!complete() || submit.getAttribute("aria-busy") === "true") return;
    error.textContent = "";
    // Re-use the body of an earlier attempt with the same answers (a retry after a refresh), so
    // the server sees the same answer again and accepts it once.
    const pending = ctx.store.get(draftKey)?.pending;
    const same = pending && questions.every((q) => pending[q.id] === chosen[q.id]);
    const body = same
      ? pending
      : {
          trial_index: trialIndex,
          ...Object.fromEntries(questions.map((q) => [q.id, chosen[q.id]])),
          response_time_s: Math.round((Date.now() - shownAt) / 10) / 100,
        };
    save({ pending: body });
    setBusy(submit, true, t("Saving…"));
    for (const input of form.querySelectorAll("input")) input.disabled = true;
    try {
      await ctx.submit("answers", body);
      ctx.store.remove(draftKey);
    } catch (err) {
      error.textContent = errorText(err);
      for (const input of form.querySelectorAll("input")) input.disabled = false;
      setBusy(submit, false);
      update();
    }
  });
  update();

  return { el: namedPage("questions", heading, intro, form), focusTarget: heading };
}

// --- debrief ---

const REDIRECT_S = 5;

async function copyText(text, fallbackEl) {
  try {
    await navigator.clipboard.writeText(text);
    return true;
  } catch {
    // Older browsers or no permission: select the code and use the legacy command.
    try {
      const range = document.createRange();
      range.selectNodeContents(fallbackEl);
      const sel = window.getSelection();
      sel.removeAllRanges();
      sel.addRange(range);
      return document.execCommand("copy");
    } catch {
      return false;
    }
  }
}

function safeUrl(url) {
  try {
    const u = new URL(url, location.href);
    return u.protocol === "https:" || u.protocol === "http:" ? u.href : null;
  } catch {
    return null;
  }
}

/** The end of the study: the debrief, or the screened-out text; with the completion code and redirect. */
export function debriefView(state) {
  const [text, heading] = serverText(state.text_html, state.step === "screened_out" ? N_("Thank you") : N_("Thank you!"));
  const completion = state.completion ?? {};
  const timers = [];
  const parts = [text];

  if (completion.code) {
    const code = h("output", { class: "completion-code", id: "completion-code" }, completion.code);
    const status = h("span", { class: "copy-status", id: "copy-status", role: "status", "aria-live": "polite" });
    const copy = h("button", { type: "button", class: "button secondary", id: "copy-code" }, t("Copy code"));
    copy.addEventListener("click", async () => {
      const ok = await copyText(completion.code, code);
      status.textContent = ok ? t("Copied.") : t("Please select the code and copy it by hand.");
    });
    parts.push(
      h(
        "div",
        { class: "completion" },
        h("p", { class: "completion-label", id: "completion-label" }, t("Your completion code")),
        code,
        h("div", { class: "actions" }, copy, status),
      ),
    );
  }

  const url = completion.url ? safeUrl(completion.url) : null;
  if (url) {
    let left = REDIRECT_S;
    const seconds = h("span", { id: "redirect-seconds" }, formatNumber(left));
    // "… in {seconds} seconds.": the number its own element, counting down, where the language puts it
    const [before, after] = t("You will be taken back automatically in {seconds} seconds.").split("{seconds}");
    const note = h("p", { class: "redirect-note", id: "redirect-note" }, before, seconds, after ?? "");
    const link = h("a", { class: "button primary", id: "completion-link", href: url }, t("Continue to finish the study"));
    const stay = h("button", { type: "button", class: "button secondary", id: "redirect-cancel" }, t("Stay on this page"));
    const tick = () => {
      left -= 1;
      seconds.textContent = formatNumber(Math.max(0, left));
      if (left <= 0) {
        clearInterval(timer);
        location.assign(url);
      }
    };
    const timer = setInterval(tick, 1000);
    timers.push(timer);
    stay.addEventListener("click", () => {
      clearInterval(timer);
      note.textContent = t("You can continue with the button when you are ready.");
      stay.remove();
      focusElement(link);
    });
    parts.push(h("div", { class: "redirect" }, h("div", { class: "actions" }, link, stay), note));
  }

  return { el: page(...parts), focusTarget: heading, destroy: () => timers.forEach(clearInterval) };
}

// --- simple messages (declined, finished, invalid link, problems) ---

export const MESSAGES = {
  declined: {
    title: N_("Thank you"),
    text: N_("You have chosen not to take part in this study. Thank you for your time. You can close this page now."),
  },
  finished: { title: N_("Thank you!"), text: N_("You have already finished this study. Thank you!") },
  withdrawn: {
    title: N_("You have withdrawn from the study"),
    text: N_("Thank you for your time. You have withdrawn from this study; nothing more is asked of you. You can close "
      + "this page now."),
  },
  removed: {
    title: N_("Your participation has ended"),
    text: N_("Thank you for your time. The study's experimenter has removed your data from this study; nothing more is "
      + "asked of you. You can close this page now."),
  },
  invalid: { title: N_("This link is not valid"), text: N_("This link is not valid. Please check the link you were given.") },
  error: {
    title: N_("Something went wrong"),
    text: N_("Something went wrong on this page. Please reload it; what you have done so far is kept."),
    reload: true,
  },
};

MESSAGES.no_webgl = {
  title: N_("This browser cannot show the study"),
  text: N_("This study shows the road in 3D from the driver's seat, which needs WebGL, and this browser has it " +
    "turned off or does not support it. Please open your link in an up-to-date Chrome, Firefox, Edge or " +
    "Safari with hardware acceleration turned on. Nothing has been recorded yet."),
  reload: false,
};

MESSAGES.no_vr = {
  title: N_("This study needs a VR headset"),
  text: N_("This drive is made for a VR headset: the road is shown in the headset, from the driver's seat. Please " +
    "open your link in a browser on a computer with a VR headset connected (or in the headset's own browser), " +
    "or contact the experimenter."),
  reload: false,
};

export function messageView(kind, detail = null) {
  const m = MESSAGES[kind] ?? MESSAGES.error;
  const heading = h("h1", { tabindex: "-1" }, t(m.title));
  const parts = [heading, h("p", { class: "lead", id: "message-text" }, t(m.text))];
  if (detail) parts.push(h("p", { class: "message-detail" }, detail));
  if (m.reload) {
    parts.push(
      h("div", { class: "actions" }, h("button", { type: "button", class: "button primary", id: "reload", onclick: () => location.reload() }, t("Reload the page"))),
    );
  }
  const el = page(...parts);
  el.dataset.message = kind;
  el.id = `message-${kind}`;
  return { el, focusTarget: heading };
}
