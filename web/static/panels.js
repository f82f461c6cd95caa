// The HTTP side of the page: runs, models and the confirmation dialog.
// Every list is drawn from what the car answers; the page keeps no copy of its own.

export class ApiError extends Error {
  constructor(message, status, code) {
    super(message);
    this.status = status;
    this.code = code; // the car's machine code ("not_found", "bad_model", ...): act on this
  }
}

const HTTP_CODES = { 401: "unauthorized", 403: "forbidden_origin", 404: "not_found", 413: "too_large" };

// fetch() with the cookie, JSON answers, and the server's own error on failure: its text
// for people, its code for the page (an answer without one gets the HTTP status's).
export async function api(path, options = {}) {
  const resp = await fetch(path, { credentials: "same-origin", ...options });
  const type = resp.headers.get("Content-Type") || "";
  const body = type.includes("application/json") ? await resp.json() : null;
  if (!resp.ok) {
    const message = (body && body.error) || `${resp.status} ${resp.statusText}`;
    const code = (body && body.code) || HTTP_CODES[resp.status] || `http_${resp.status}`;
    throw new ApiError(message, resp.status, code);
  }
  return body;
}

export function el(tag, props = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (k in node && typeof v !== "string") node[k] = v;
    else node.setAttribute(k, v);
  }
  for (const c of children) if (c !== null && c !== undefined) node.append(c);
  return node;
}

// A modal yes/no question; resolves true only for the confirming button.
export function confirmDialog(title, text, okLabel) {
  const dlg = document.getElementById("confirm");
  document.getElementById("confirm-title").textContent = title;
  document.getElementById("confirm-text").textContent = text;
  document.getElementById("confirm-ok").textContent = okLabel;
  dlg.returnValue = "";
  dlg.showModal();
  return new Promise((resolve) => {
    dlg.addEventListener("close", () => resolve(dlg.returnValue === "ok"), { once: true });
  });
}

const fmtBytes = (n) => (n >= 1e6 ? `${(n / 1e6).toFixed(1)} MB` : `${Math.max(1, Math.round(n / 1e3))} kB`);

function when(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return Number.isNaN(d.getTime()) ? iso : d.toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
}

// The share of left, straight and right frames, from the 21-bin steering histogram.
export function balance(hist) {
  const counts = hist?.counts || [];
  const total = counts.reduce((a, b) => a + b, 0);
  if (!total) return null;
  const mid = Math.floor(counts.length / 2);
  const sum = (a, b) => counts.slice(a, b).reduce((x, y) => x + y, 0);
  return {
    left: sum(0, mid) / total,
    straight: counts[mid] / total,
    right: sum(mid + 1, counts.length) / total,
    total,
  };
}

const SVG = "http://www.w3.org/2000/svg";

function histogramSvg(hist) {
  const counts = hist?.counts || [];
  const max = Math.max(1, ...counts);
  const n = counts.length || 21;
  const svg = document.createElementNS(SVG, "svg");
  svg.setAttribute("viewBox", `0 0 ${n * 10} 44`);
  svg.setAttribute("class", "hist");
  svg.setAttribute("aria-hidden", "true");
  counts.forEach((c, i) => {
    const h = c ? Math.max(1.5, (c / max) * 38) : 0;
    const r = document.createElementNS(SVG, "rect");
    r.setAttribute("x", i * 10 + 1);
    r.setAttribute("y", 40 - h);
    r.setAttribute("width", 8);
    r.setAttribute("height", h);
    r.setAttribute("rx", 1.5);
    const side = i < Math.floor(n / 2) ? "l" : i > Math.floor(n / 2) ? "r" : "c";
    r.setAttribute("class", `bar bar-${side}`);
    svg.append(r);
  });
  const axis = document.createElementNS(SVG, "line");
  Object.entries({ x1: 0, x2: n * 10, y1: 40.5, y2: 40.5, class: "axis" }).forEach(([k, v]) => axis.setAttribute(k, v));
  svg.append(axis);
  return svg;
}

export class RunsPanel {
  constructor({ list, empty, refresh, toast }) {
    Object.assign(this, { list, empty, toast });
    refresh.addEventListener("click", () => this.load());
    this.generation = 0;
    this.gone = new Set(); // runs this page deleted
    document.addEventListener("rolle:run-changed", () => this.load()); // the run view curated one
  }

  async load() {
    const gen = ++this.generation;
    let runs;
    try {
      runs = await api("/api/runs");
    } catch (err) {
      this.toast(`Runs: ${err.message}`, "error");
      return;
    }
    if (gen !== this.generation) return;
    runs = runs.filter((r) => !this.gone.has(r.id));
    // A run whose summary has not changed keeps its item, histogram and all: no flicker.
    const old = new Map([...this.list.children].map((n) => [n.dataset.run, n]));
    const fresh = [];
    const items = runs.map((r) => {
      const key = JSON.stringify(r);
      const kept = old.get(r.id);
      if (kept && kept.dataset.key === key && kept.dataset.filled) return kept;
      const node = this.item(r);
      node.dataset.key = key;
      if (kept?.dataset.filled) node.querySelector(".run-hist").replaceWith(kept.querySelector(".run-hist"));
      fresh.push(r);
      return node;
    });
    this.list.replaceChildren(...items);
    this.empty.hidden = runs.length > 0;
    for (const r of fresh) {
      if (gen !== this.generation) return;
      if (this.gone.has(r.id)) continue;
      try {
        this.fill(r.id, await api(`/api/runs/${encodeURIComponent(r.id)}`));
      } catch (err) {
        // busy: the car drives autonomously and run details wait for manual mode
        // (docs/interfaces.md); the item stays as it is and is filled in later, quietly.
        if (err.code === "busy") this.retryLater();
        else if (err.code !== "not_found") this.toast(`Run ${r.id}: ${err.message}`, "error");
      }
    }
  }

  retryLater() {
    if (this.retry) return;
    this.retry = setTimeout(() => {
      this.retry = null;
      this.load();
    }, 5000);
  }

  item(r) {
    const id = encodeURIComponent(r.id);
    const frames = r.excluded_frames ? `${r.kept_frames} of ${r.frames} frames kept (${r.excluded_frames} excluded)` : `${r.frames} frames`;
    const stats = [frames, r.duration_s != null ? `${r.duration_s.toFixed(1)} s` : null, fmtBytes(r.bytes)]
      .filter(Boolean)
      .join(" · ");
    const flags = [r.recording ? "recording" : null, r.interrupted ? "interrupted" : null, r.source].filter(Boolean);
    const download = el("a", { class: "button small", href: `/api/runs/${id}/zip`, download: `${r.id}.zip`, text: "Download" });
    download.setAttribute("aria-label", `Download run ${r.id}`);
    const del = el("button", { type: "button", class: "small danger-ghost", text: "Delete" });
    del.setAttribute("aria-label", `Delete run ${r.id}`);
    del.disabled = !!r.recording;
    del.addEventListener("click", () => this.remove(r));
    const open = el("button", { type: "button", class: "small", text: "Open" });
    open.setAttribute("aria-label", `Open run ${r.id}`);
    open.addEventListener("click", () => document.dispatchEvent(new CustomEvent("rolle:open-run", { detail: { id: r.id } })));
    return el(
      "li",
      { class: "run", "data-run": r.id },
      el(
        "div",
        { class: "run-head" },
        el("span", { class: "run-id", text: r.id }),
        ...flags.map((f) => el("span", { class: `badge badge-${f}`, text: f })),
      ),
      el("div", { class: "run-meta muted", text: [stats, when(r.started)].filter(Boolean).join(" · ") }),
      el("figure", { class: "run-hist" }, el("div", { class: "hist-wait muted", text: "histogram…" }), el("figcaption", { class: "balance" })),
      el("div", { class: "run-actions" }, open, download, del),
    );
  }

  fill(id, info) {
    const li = [...this.list.children].find((n) => n.dataset.run === id);
    if (!li) return;
    li.dataset.filled = "1";
    const fig = li.querySelector(".run-hist");
    const svg = histogramSvg(info.histogram);
    const b = balance(info.histogram);
    const caption = fig.querySelector("figcaption");
    fig.replaceChildren(svg, caption);
    if (!b) {
      caption.textContent = "no frames";
      return;
    }
    const pct = (x) => `${Math.round(x * 100)}%`;
    const text = `left ${pct(b.left)} · straight ${pct(b.straight)} · right ${pct(b.right)}`;
    fig.setAttribute("role", "img");
    fig.setAttribute("aria-label", `Steering histogram: ${text}`);
    caption.replaceChildren(
      el("span", { class: "l", text: `◀ ${pct(b.left)}` }),
      el("span", { class: "c", text: `${pct(b.straight)} straight` }),
      el("span", { class: "r", text: `${pct(b.right)} ▶` }),
    );
    const skew = b.left - b.right;
    if (Math.abs(skew) > 0.2 && b.total >= 20) {
      caption.append(el("span", { class: "skew", text: `${skew > 0 ? "left" : "right"}-heavy: drive the other way round too` }));
    }
    // Who steered the kept frames: takeovers are the corrections training weighs more.
    const modes = info.modes || {};
    const kept = Object.values(modes).reduce((a, c) => a + c, 0);
    const shares = ["takeover", "autonomous"].filter((k) => modes[k]).map((k) => `${k} ${pct(modes[k] / kept)}`);
    if (shares.length) caption.append(el("span", { class: "modes", text: `${shares.join(" · ")} of the kept frames` }));
  }

  async remove(r) {
    const ok = await confirmDialog(
      "Delete this run?",
      `Run ${r.id} (${r.frames} frames) will be deleted from the car. This cannot be undone.`,
      "Delete run",
    );
    if (!ok) return;
    this.gone.add(r.id); // listings still in flight must not ask after the deleted run
    try {
      await api(`/api/runs/${encodeURIComponent(r.id)}`, { method: "DELETE" });
      this.toast(`Deleted run ${r.id}`);
    } catch (err) {
      this.toast(`Could not delete ${r.id}: ${err.message}`, "error");
    }
    await this.load();
  }
}

// A model's outputs as the car read them from its file: "steering [N,1]", one per output;
// the one [N,2] output of a model that chooses its speed as "steering, throttle [N,2]".
function outputsText(outputs) {
  if (!Array.isArray(outputs)) return "outputs unknown";
  if (!outputs.length) return "no outputs";
  const shape = (o) => (Array.isArray(o.shape) ? `[${o.shape.map((d) => d ?? "?").join(",")}]` : "");
  if (outputs.length === 1 && Array.isArray(outputs[0].shape) && outputs[0].shape[1] === 2) {
    return `steering, throttle ${shape(outputs[0])}`;
  }
  return outputs.map((o) => `${o.name || "(unnamed)"} ${shape(o)}`.trim()).join(", ");
}

// A model's evaluation row: "sim: paper 100% 0.02 m, sbend 98% 0.05 m · held-out MSE 0.0123".
export function evaluationText(row) {
  if (!row) return "";
  const sim = row.sim?.tracks
    ? `sim: ${row.sim.tracks.map((t) => (t.error ? `${t.track} failed` : `${t.track} ${Math.round(t.autonomy)}% ${t.mean_abs_cte_m.toFixed(2)} m`)).join(", ")}`
    : row.sim?.error || null;
  const held = row.holdout ? (row.holdout.error ? row.holdout.error : `held-out ${row.holdout.run} MSE ${typeof row.holdout.mse === "number" ? row.holdout.mse.toFixed(4) : "–"}`) : null;
  return [sim, held].filter(Boolean).join(" · ");
}

// What a model learned from and how well, from its card (a trained model's; others have little).
function cardText(card) {
  if (!card || card.source !== "trained") return null;
  const runs = card.runs || [];
  const frames = card.frames?.total ?? runs.reduce((a, r) => a + (r.frames || 0), 0);
  const parts = [
    `learned from ${frames} frames of ${runs.length === 1 ? "run" : `${runs.length} runs`} ${runs.map((r) => r.id).join(", ")}`,
    typeof card.val_loss === "number" ? `val MSE ${card.val_loss.toFixed(4)}` : null,
    card.recipe ? `${card.recipe.epochs} epoch${card.recipe.epochs === 1 ? "" : "s"}` : null,
    card.trained_on ? `on ${card.trained_on.host} (${card.trained_on.device})` : null,
  ];
  const ev = card.evaluation;
  if (ev?.model) parts.push(evaluationText(ev.model));
  if (ev?.active) parts.push(`vs ${ev.active.name}: ${evaluationText(ev.active)}`);
  return parts.filter(Boolean).join(" · ");
}

function validationText(v) {
  if (!v) return "not validated since the car started (it is, before it drives)";
  if (!v.ok) return "failed validation";
  const parts = [typeof v.seconds === "number" ? `${v.seconds.toFixed(2)} s` : null, typeof v.model_mb === "number" ? `${v.model_mb} MB` : null].filter(Boolean);
  return `validated${parts.length ? ` (${parts.join(", ")})` : ""}`;
}

export class ModelsPanel {
  constructor({ list, empty, file, msg, toast }) {
    Object.assign(this, { list, empty, file, msg, toast });
    this.names = new Set();
    file.addEventListener("change", () => this.upload());
  }

  async load() {
    try {
      const models = await api("/api/models");
      this.names = new Set(models.map((m) => m.name));
      this.list.replaceChildren(...models.map((m) => this.item(m)));
      this.empty.hidden = models.length > 0;
    } catch (err) {
      this.toast(`Models: ${err.message}`, "error");
    }
  }

  item(m) {
    const name = el("span", { class: "model-name", text: m.name });
    const date = m.created ? `trained ${when(m.created)}` : m.modified ? `file of ${when(m.modified)}` : null;
    const meta = el("span", { class: "muted model-meta", text: [fmtBytes(m.bytes), m.builtin ? "shipped" : null, date].filter(Boolean).join(" · ") });
    const outputs = el("span", { class: "muted model-outputs", text: `outputs: ${outputsText(m.outputs)}` });
    const valid = el("span", { class: `muted model-valid${m.validation?.ok ? " ok" : ""}`, text: validationText(m.validation) });
    const card = cardText(m.card);
    const actions = el("div", { class: "model-actions" });
    if (m.active) {
      actions.append(el("span", { class: "badge badge-active", text: "active" }));
    } else {
      const activate = el("button", { type: "button", class: "small", text: "Activate" });
      activate.setAttribute("aria-label", `Activate ${m.name}`);
      activate.addEventListener("click", () => this.activate(m.name, activate));
      actions.append(activate);
    }
    if (!m.builtin) {
      const del = el("button", { type: "button", class: "small danger-ghost", text: "Delete" });
      del.setAttribute("aria-label", `Delete model ${m.name}`);
      del.disabled = !!m.active;
      del.title = m.active ? "The active model cannot be deleted: activate another one first" : `Delete ${m.name} from the car`;
      del.addEventListener("click", () => this.remove(m));
      actions.append(del);
    }
    return el(
      "li",
      { class: `model${m.active ? " is-active" : ""}`, "data-model": m.name },
      el("div", { class: "model-info" }, name, meta, outputs, valid, card && el("span", { class: "muted model-card", text: card })),
      actions,
    );
  }

  say(text, kind = "ok") {
    this.msg.textContent = text;
    this.msg.className = `msg msg-${kind}`;
    this.msg.setAttribute("role", kind === "error" ? "alert" : "status");
    this.hint = false;
  }

  // The car switched to autonomous: "switch to Autonomous" has been done.
  clearHint() {
    if (this.hint) this.say("");
  }

  async upload() {
    const f = this.file.files[0];
    if (!f) return;
    this.say(`Checking ${f.name}…`, "wait");
    const form = new FormData();
    form.append("file", f, f.name);
    const known = this.names;
    try {
      const res = await api("/api/models", { method: "POST", body: form });
      if (res.active) this.say(`${res.name} is valid and replaced the active model: the car drives with the new version now.`, "ok");
      else if (known.has(res.name)) this.say(`${res.name} is valid and replaced the earlier ${res.name}. Activate it to drive with it.`, "ok");
      else this.say(`${res.name} is valid and kept. Activate it to drive with it.`, "ok");
    } catch (err) {
      this.say(`Refused: ${err.message}`, "error");
    } finally {
      this.file.value = "";
    }
    await this.load();
    document.dispatchEvent(new CustomEvent("rolle:models-changed"));
  }

  async activate(name, button) {
    button.disabled = true;
    try {
      await api(`/api/models/${encodeURIComponent(name)}/activate`, { method: "POST" });
      this.say(`${name} is active: switch to Autonomous to let it steer.`, "ok");
      this.hint = true;
    } catch (err) {
      this.say(`Could not activate ${name}: ${err.message}`, "error");
    }
    await this.load();
  }

  async remove(m) {
    const ok = await confirmDialog(
      "Delete this model?",
      `${m.name} (${fmtBytes(m.bytes)}) will be deleted from the car. This cannot be undone: to use it again, upload it again.`,
      "Delete model",
    );
    if (!ok) return;
    try {
      await api(`/api/models/${encodeURIComponent(m.name)}`, { method: "DELETE" });
      this.say(`Deleted ${m.name}.`, "ok");
    } catch (err) {
      this.say(`Could not delete ${m.name}: ${err.message}`, "error");
    }
    await this.load();
    document.dispatchEvent(new CustomEvent("rolle:models-changed"));
  }
}
