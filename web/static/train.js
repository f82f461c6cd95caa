// The Train panel: pick runs, set the recipe, start a training job on the car's daemon,
// watch it (progress, loss curves, samples/s, ETA, device), cancel it, activate the model.
// Everything drawn comes from the car's answers (GET /api/train, /api/jobs/{job}).

import { api, el, evaluationText } from "./panels.js";

const $ = (id) => document.getElementById(id);
const POLL_MS = 500;

function clock(s) {
  if (typeof s !== "number" || !Number.isFinite(s)) return "–";
  s = Math.max(0, Math.round(s));
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const sec = String(s % 60).padStart(2, "0");
  return h ? `${h}:${String(m).padStart(2, "0")}:${sec}` : `${m}:${sec}`;
}

const loss = (x) => (typeof x === "number" ? x.toFixed(4) : "–");

// Train loss as a line over (fractional) epochs, validation loss as dots at each epoch's end.
export function drawCurves(canvas, history, epochs) {
  const ctx = canvas.getContext("2d");
  const w = (canvas.width = canvas.clientWidth * devicePixelRatio || 300);
  const h = (canvas.height = canvas.clientHeight * devicePixelRatio || 120);
  ctx.clearRect(0, 0, w, h);
  canvas.dataset.points = String(history.length);
  if (!history.length) return;
  const pad = 8 * devicePixelRatio;
  const ys = history.flatMap(([, t, v]) => [t, v]).filter((y) => typeof y === "number");
  const top = Math.max(...ys) * 1.1 || 1;
  const X = (e) => pad + (Math.min(e, epochs) / Math.max(1, epochs)) * (w - 2 * pad);
  const Y = (y) => h - pad - (y / top) * (h - 2 * pad);
  ctx.lineWidth = 2 * devicePixelRatio;
  ctx.strokeStyle = "#4ea1ff";
  ctx.beginPath();
  history.forEach(([e, t], i) => (i ? ctx.lineTo(X(e), Y(t)) : ctx.moveTo(X(e), Y(t))));
  ctx.stroke();
  ctx.fillStyle = "#ff9f43";
  for (const [e, , v] of history) {
    if (typeof v !== "number") continue;
    ctx.beginPath();
    ctx.arc(X(e), Y(v), 4 * devicePixelRatio, 0, 2 * Math.PI);
    ctx.fill();
  }
}

class TrainPanel {
  constructor() {
    this.panel = $("train-panel");
    this.runs = $("train-runs");
    this.form = $("train-form");
    this.start = $("train-start");
    this.cancel = $("train-cancel");
    this.bar = $("train-progress");
    this.stats = $("train-stats");
    this.msg = $("train-msg");
    this.curves = $("train-curves");
    this.result = $("train-result");
    this.job = null;
    this.form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      this.begin();
    });
    this.cancel.addEventListener("click", () => this.stop());
    $("train-runs-refresh").addEventListener("click", () => this.loadRuns());
    document.addEventListener("rolle:run-changed", () => this.loadRuns());
  }

  say(text, kind = "ok") {
    this.msg.textContent = text;
    this.msg.className = `msg msg-${kind}`;
    this.msg.setAttribute("role", kind === "error" ? "alert" : "status");
  }

  async load() {
    let info;
    try {
      info = await api("/api/train");
    } catch (err) {
      this.say(`Training: ${err.message}`, "error");
      return;
    }
    this.info = info;
    const d = info.defaults;
    $("train-epochs").value = d.epochs;
    $("train-samples").value = d.samples_per_epoch;
    $("train-takeover").value = d.takeover_weight;
    $("train-augment").checked = d.augment;
    $("train-throttle").disabled = !info.outputs_supported;
    $("train-throttle").parentElement.title = info.outputs_supported ? "" : "this trainer learns steering only";
    this.start.disabled = !info.available;
    if (!info.available) this.say("This daemon cannot train: its Python has no PyTorch (install rolle[train]) and no [trainer] url is set.", "error");
    else if (info.trainer) this.say(`Trains on ${info.trainer}: the chosen runs are sent there, the model comes back.`, "ok");
    await this.loadRuns();
    if (info.job) this.follow(info.job);
  }

  async loadRuns() {
    let runs;
    try {
      runs = await api("/api/runs");
    } catch (err) {
      this.say(`Runs: ${err.message}`, "error");
      return;
    }
    const chosen = new Set([...this.runs.querySelectorAll("input:checked")].map((i) => i.value));
    this.runs.replaceChildren(
      ...runs.map((r) => {
        const box = el("input", { type: "checkbox", value: r.id, checked: chosen.has(r.id), disabled: !!r.recording });
        box.setAttribute("aria-label", `Train on run ${r.id}`);
        const frames = r.excluded_frames ? `${r.kept_frames} of ${r.frames} frames (${r.excluded_frames} excluded)` : `${r.frames} frames`;
        return el("li", { "data-run": r.id }, el("label", {}, box, el("span", { class: "run-id", text: r.id }), el("span", { class: "muted", text: ` ${frames}` })));
      }),
    );
    $("train-runs-empty").hidden = runs.length > 0;
    const held = $("train-holdout");
    const was = held.value;
    held.replaceChildren(el("option", { value: "", text: "none" }), ...runs.map((r) => el("option", { value: r.id, text: r.id })));
    held.value = runs.some((r) => r.id === was) ? was : "";
  }

  recipe() {
    const runs = [...this.runs.querySelectorAll("input:checked")].map((i) => i.value);
    const body = {
      runs,
      epochs: Number($("train-epochs").value),
      samples_per_epoch: Number($("train-samples").value),
      takeover_weight: Number($("train-takeover").value),
      augment: $("train-augment").checked,
    };
    if ($("train-throttle").checked) body.outputs = ["steering", "throttle"];
    const held = $("train-holdout").value;
    if (held && !runs.includes(held)) body.holdout = held;
    return body;
  }

  async begin() {
    const body = this.recipe();
    if (!body.runs.length) {
      this.say("Choose at least one run to learn from.", "error");
      return;
    }
    this.result.replaceChildren();
    try {
      const { job } = await api("/api/train", { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      this.say("Training started.", "wait");
      this.follow(job);
    } catch (err) {
      this.say(`Refused: ${err.message}`, "error");
    }
  }

  follow(job) {
    this.job = job;
    this.running(true);
    clearTimeout(this.timer);
    this.poll();
  }

  running(on) {
    this.start.disabled = on || !this.info?.available;
    this.cancel.hidden = !on;
    this.panel.dataset.state = on ? "running" : "idle";
  }

  async poll() {
    let j;
    try {
      j = await api(`/api/jobs/${encodeURIComponent(this.job)}`);
    } catch (err) {
      this.say(`Training: ${err.message}`, "error");
      this.running(false);
      return;
    }
    this.show(j);
    if (j.state === "running") this.timer = setTimeout(() => this.poll(), POLL_MS);
    else this.finished(j);
  }

  show(j) {
    this.bar.value = j.progress;
    this.bar.textContent = `${Math.round(j.progress * 100)}%`;
    $("train-pct").textContent = `${Math.round(j.progress * 100)}%`;
    const parts = [
      j.epoch ? `epoch ${j.epoch}/${j.epochs}` : j.stage || "starting",
      j.batch ? `batch ${j.batch}/${j.batches}` : null,
      `loss ${loss(j.loss)}`,
      `val ${loss(j.val_loss)}`,
      j.samples_per_s ? `${Math.round(j.samples_per_s)} samples/s` : null,
      j.state === "running" ? `ETA ${clock(j.eta_s)}` : null,
      j.device ? `on ${j.device}` : null,
      j.trainer ? `at ${j.trainer}` : null,
      j.state === "running" && j.sending ? `sending ${j.sending} (${Math.round((j.sent_bytes || 0) / 1e6)} MB)` : null,
      j.state === "running" && /^(validating|evaluating)/.test(j.stage || "") ? j.stage : null,
    ];
    this.stats.textContent = parts.filter(Boolean).join(" · ");
    drawCurves(this.curves, j.history || [], j.epochs || 1);
  }

  finished(j) {
    this.running(false);
    this.panel.dataset.state = j.state;
    if (j.state === "done") {
      const name = j.result.model;
      this.say(`${name} is trained and validated.`, "ok");
      const activate = el("button", { type: "button", class: "small", text: `Activate ${name}` });
      activate.addEventListener("click", async () => {
        activate.disabled = true;
        try {
          await api(`/api/models/${encodeURIComponent(name)}/activate`, { method: "POST" });
          this.say(`${name} is active: switch to Autonomous to let it steer.`, "ok");
        } catch (err) {
          this.say(`Could not activate ${name}: ${err.message}`, "error");
          activate.disabled = false;
        }
        document.dispatchEvent(new CustomEvent("rolle:model-trained", { detail: { name } }));
      });
      const ev = j.result.evaluation || {};
      const rows = Object.entries(ev).map(([role, row]) =>
        el("li", { class: `train-eval-${role}` }, el("strong", { text: `${role === "model" ? "new" : "active"} ${row.name}: ` }), evaluationText(row)),
      );
      this.result.replaceChildren(el("ul", { class: "list train-eval" }, ...rows), activate);
      document.dispatchEvent(new CustomEvent("rolle:model-trained", { detail: { name } }));
    } else if (j.state === "cancelled") {
      this.say("Training cancelled: nothing was kept.", "ok");
    } else {
      this.say(j.code ? `${j.error} (${j.code})` : j.error || "training failed", "error");
    }
  }

  async stop() {
    if (!this.job) return;
    this.cancel.disabled = true;
    try {
      await api(`/api/jobs/${encodeURIComponent(this.job)}`, { method: "DELETE" });
      this.say("Cancelling…", "wait");
    } catch (err) {
      this.say(`Could not cancel: ${err.message}`, "error");
    } finally {
      this.cancel.disabled = false;
    }
  }
}

const panel = new TrainPanel();
panel.load();
