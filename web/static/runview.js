// The run view: one recorded run's frames with a scrubber and playback, its steering and
// throttle curves with the modes as bands, curation (exclude a dragged range, trim, undo) and
// the model against the human (score a model, its curve over the driver's). Everything shown
// comes from the car: the log, the frames, the exclusions in run.json, the score job's result.
//
// Opened by the Runs panel through a "rolle:open-run" event; tells it "rolle:run-changed"
// after the exclusions change. Its keys (arrows step, Space plays) work only while the view
// has focus, and never reach the page's driving keys.

import { api, confirmDialog, el } from "./panels.js";

const SPEEDS = [1, 2, 4];
const PREFETCH_BEHIND = 8;
const PREFETCH_AHEAD = 24;
// Every so many frames across the whole run, fetched when nothing nearer is wanted: a fast
// drag then always has a frame close to the cursor to show until the exact one arrives.
const SPARSE_FRAMES = 500;
const MAX_BLOBS = 2000; // about 30 MB of JPEGs
const PARALLEL = 6;
const BACKGROUND = 2; // requests in flight for the sparse frames, at most
const POLL_MS = 250;
const DRAG_PX = 4; // a press that moves less is a click: seek
const COLORS = {
  steering: "#38bdf8",
  throttle: "#4ade80",
  recorded: "#f59e0b",
  scored: "#e879f9",
  // the model's throttle, beside the driver's green: dashed as it drove, teal once scored
  recordedThrottle: "#bef264",
  scoredThrottle: "#2dd4bf",
  takeover: "rgba(239, 68, 68, .26)",
  autonomous: "rgba(245, 158, 11, .16)",
  excluded: "rgba(3, 6, 10, .62)",
  background: "#0a1016",
  grid: "#263444",
  cursor: "#f8fafc",
  selection: "rgba(248, 250, 252, .16)",
};

// -- inclusive frame ranges, as run.json keeps them --

export function mergeRanges(ranges) {
  const out = [];
  for (const [a, b] of [...ranges].sort((x, y) => x[0] - y[0] || x[1] - y[1])) {
    const last = out[out.length - 1];
    if (last && a <= last[1] + 1) last[1] = Math.max(last[1], b);
    else out.push([a, b]);
  }
  return out;
}

export function subtractRange(ranges, [a, b]) {
  const out = [];
  for (const [x, y] of ranges) {
    if (y < a || x > b) out.push([x, y]);
    else {
      if (x < a) out.push([x, a - 1]);
      if (y > b) out.push([b + 1, y]);
    }
  }
  return out;
}

function excludedSet(ranges) {
  return (frame) => ranges.some(([a, b]) => frame >= a && frame <= b);
}

// -- frames over HTTP: a bounded cache of JPEG blobs and a queue that follows the cursor --

class Frames {
  constructor(url, onLoad) {
    this.url = url;
    this.onLoad = onLoad;
    this.blobs = new Map(); // frame -> Blob, oldest first
    this.inflight = new Map(); // frame -> {abort, later}
    this.queue = [];
    this.later = [];
    this.failed = new Set();
  }

  has(n) {
    return this.blobs.has(n);
  }

  get(n) {
    const blob = this.blobs.get(n);
    if (blob) {
      this.blobs.delete(n);
      this.blobs.set(n, blob);
    }
    return blob;
  }

  // Frames wanted now, most wanted first, and frames for later (fetched a few at a time, so
  // the cursor's own frame never waits behind them). What was queued and not started is
  // forgotten, and a request for a neighbour no longer wanted is dropped: the browser has
  // only a few connections to the car, and a fast drag must not wait behind stale frames.
  want(frames, later = []) {
    const wanted = new Set(frames);
    // The cursor's own frames run to the end: during a drag they are what gets drawn.
    for (const [n, req] of this.inflight) if (!req.target && !req.later && !wanted.has(n)) req.abort();
    this.target = frames[0];
    const missing = (n) => !this.blobs.has(n) && !this.inflight.has(n) && !this.failed.has(n);
    this.queue = frames.filter(missing);
    this.later = later.filter(missing);
    this.pump();
  }

  pump() {
    while (this.inflight.size < PARALLEL && this.queue.length) this.load(this.queue.shift(), false);
    while (this.inflight.size < BACKGROUND && this.later.length) this.load(this.later.shift(), true);
  }

  async load(n, later) {
    const ctl = new AbortController();
    this.inflight.set(n, { abort: () => ctl.abort(), later, target: n === this.target });
    try {
      const resp = await fetch(this.url(n), { credentials: "same-origin", signal: ctl.signal });
      if (!resp.ok) {
        this.failed.add(n);
        return;
      }
      const blob = await resp.blob();
      this.blobs.set(n, blob);
      while (this.blobs.size > MAX_BLOBS) this.blobs.delete(this.blobs.keys().next().value);
      this.onLoad(n);
    } catch {
      // dropped, or the link went: the frame is asked for again when it is wanted again
    } finally {
      this.inflight.delete(n);
      this.pump();
    }
  }
}

export class RunView {
  constructor(root) {
    this.root = root;
    this.id = null;
    this.generation = 0;
    this.log = null;
    this.cursor = 0;
    this.playing = false;
    this.speed = 1;
    this.excluded = [];
    this.curating = Promise.resolve(); // the curation edit in flight, if any
    this.selection = null; // [first index, last index] into the log's columns
    this.score = null; // the job's result
    this.drawnFrame = null;
    this.decoding = false;
    this.shown = 0;
    this.renderQueued = false;
    this.edits = 0; // exclusion changes made by this view
    this.build();
    new ResizeObserver(() => this.layout()).observe(this.curves);
  }

  // -- the DOM --

  build() {
    const r = this.root;
    r.classList.add("runview");
    r.tabIndex = 0; // focusable: its keys work only while focus is inside it
    r.setAttribute("aria-label", "Run view");
    this.title = el("h2", { id: "rv-title", text: "Run" });
    this.closeButton = el("button", { type: "button", class: "small", text: "Close", onclick: () => this.close() });
    this.closeButton.setAttribute("aria-label", "Close the run view");
    this.summary = el("p", { class: "rv-summary muted" });
    this.canvas = el("canvas", { class: "rv-frame", width: 320, height: 240 });
    this.canvas.setAttribute("role", "img");
    this.canvas.setAttribute("aria-label", "The recorded frame at the cursor");
    this.hudFrame = el("span", { class: "tag tag-dim rv-where" });
    this.hudMode = el("span", { class: "tag rv-mode" });
    this.readout = el("dl", { class: "readouts rv-readouts" });
    this.values = {};
    this.valueRows = {};
    for (const [key, id, label] of [
      ["steering", "steering", "Steering"],
      ["throttle", "throttle", "Throttle"],
      ["recorded", "recorded", "Predicted (recorded)"],
      ["scored", "scored", "Model (scored)"],
      ["recordedThrottle", "recorded-throttle", "Predicted throttle (recorded)"],
      ["scoredThrottle", "scored-throttle", "Model throttle (scored)"],
    ]) {
      const dd = el("dd", { id: `rv-${id}`, text: "–" });
      this.values[key] = dd;
      this.valueRows[key] = el("div", {}, el("dt", { text: label }), dd);
      this.readout.append(this.valueRows[key]);
    }

    this.play = el("button", { type: "button", class: "small rv-play", text: "Play", onclick: () => this.toggle() });
    this.play.setAttribute("aria-keyshortcuts", "Space");
    this.speedButtons = SPEEDS.map((s) => {
      const b = el("button", { type: "button", class: "seg small", text: `${s}×`, onclick: () => this.setSpeed(s) });
      b.setAttribute("aria-pressed", String(s === 1));
      b.setAttribute("aria-label", `Play at ${s}× speed`);
      return b;
    });
    this.scrub = el("input", { type: "range", class: "rv-scrub", min: 0, max: 0, value: 0, step: 1 });
    this.scrub.setAttribute("aria-label", "Frame");
    this.scrub.addEventListener("input", () => this.seek(Number(this.scrub.value), { fromScrubber: true }));
    // In fine mode a drag let go at the window's edge moves the window on: drag again to go on.
    this.scrub.addEventListener("change", () => {
      if (this.fine && (this.cursor <= Number(this.scrub.min) || this.cursor >= Number(this.scrub.max))) this.scrubWindow(true);
    });
    // Fine: the scrubber spans one frame a pixel around the cursor, for a long run on a
    // narrow screen; the step buttons move one frame (the keys' work, for a touch screen).
    this.fine = false;
    this.fineButton = el("button", { type: "button", class: "seg small rv-fine", text: "Fine", onclick: () => this.setFine(!this.fine) });
    this.fineButton.setAttribute("aria-pressed", "false");
    this.fineButton.title = "Scrub frame by frame around the cursor";
    this.prevButton = el("button", { type: "button", class: "small rv-step", text: "‹", onclick: () => this.seek(this.cursor - 1) });
    this.prevButton.setAttribute("aria-label", "Previous frame");
    this.nextButton = el("button", { type: "button", class: "small rv-step", text: "›", onclick: () => this.seek(this.cursor + 1) });
    this.nextButton.setAttribute("aria-label", "Next frame");
    this.scrubSpan = el("span", { class: "rv-scrub-span muted" });

    this.curves = el("canvas", { class: "rv-curves" });
    this.curves.setAttribute("role", "img");
    this.curves.setAttribute("aria-label", "Steering and throttle over the run; drag to select a stretch, click to go there");
    this.curves.addEventListener("pointerdown", (e) => this.press(e));
    this.curves.addEventListener("pointermove", (e) => this.drag(e));
    this.curves.addEventListener("pointerup", (e) => this.lift(e));
    this.curves.addEventListener("pointercancel", () => (this.pressed = null));

    this.excludeButton = el("button", { type: "button", class: "small danger-ghost", text: "Exclude selection", onclick: () => this.curate(() => this.excludeSelection()) });
    this.includeButton = el("button", { type: "button", class: "small", text: "Include selection", onclick: () => this.curate(() => this.includeSelection()) });
    this.trimStart = el("button", { type: "button", class: "small", text: "Trim start", onclick: () => { const at = this.cursor; this.curate(() => this.trim("start", at)); } });
    this.trimStart.title = "Exclude every frame before the cursor";
    this.trimEnd = el("button", { type: "button", class: "small", text: "Trim end", onclick: () => { const at = this.cursor; this.curate(() => this.trim("end", at)); } });
    this.trimEnd.title = "Exclude every frame after the cursor";
    this.undoButton = el("button", { type: "button", class: "small", text: "Undo", onclick: () => this.curate(() => this.undoLast()) });
    this.msg = el("p", { class: "msg rv-msg", role: "status" });

    this.modelSelect = el("select", { class: "rv-model" });
    this.modelSelect.setAttribute("aria-label", "Model to score");
    this.scoreButton = el("button", { type: "button", class: "small primary", text: "Score", onclick: () => this.startScore() });
    this.scoreButton.setAttribute("aria-label", "Score the model against this run");
    this.progress = el("progress", { class: "rv-progress", max: 1, value: 0 });
    this.progress.hidden = true;
    this.scoreText = el("p", { class: "rv-score muted", text: "Score a model to draw its steering over the driver's." });
    this.moments = el("ol", { class: "rv-moments" });

    // The model's throttle has a key only where the run or the score has it: a steering-only
    // run looks as it always did.
    this.keys = {
      recordedThrottle: el("span", { class: "k k-recorded-throttle", text: "predicted throttle (recorded)" }),
      scoredThrottle: el("span", { class: "k k-scored-throttle", text: "model throttle (scored)" }),
    };
    const legend = el(
      "p",
      { class: "rv-legend" },
      el("span", { class: "k k-steering", text: "steering" }),
      el("span", { class: "k k-throttle", text: "throttle" }),
      el("span", { class: "k k-recorded", text: "predicted (recorded)" }),
      el("span", { class: "k k-scored", text: "model (scored)" }),
      this.keys.recordedThrottle,
      this.keys.scoredThrottle,
      el("span", { class: "k k-takeover", text: "takeover" }),
      el("span", { class: "k k-autonomous", text: "autonomous" }),
      el("span", { class: "k k-excluded", text: "excluded" }),
    );

    r.replaceChildren(
      el("header", { class: "card-head" }, this.title, this.closeButton),
      this.summary,
      el(
        "div",
        { class: "rv-main" },
        el("div", { class: "rv-stage" }, this.canvas, el("div", { class: "rv-hud" }, this.hudFrame, this.hudMode)),
        el(
          "div",
          { class: "rv-side" },
          this.readout,
          el("div", { class: "rv-scorebox" }, el("div", { class: "rv-scorerow" }, this.modelSelect, this.scoreButton), this.progress, this.scoreText, this.moments),
        ),
      ),
      el(
        "div",
        { class: "rv-transport" },
        this.play,
        el("div", { class: "row rv-speeds", role: "group", "aria-label": "Speed" }, ...this.speedButtons),
        el("div", { class: "row rv-steps" }, this.prevButton, this.nextButton),
        this.fineButton,
        this.scrubSpan,
      ),
      this.scrub,
      this.curves,
      legend,
      el("div", { class: "rv-curate" }, this.excludeButton, this.includeButton, this.trimStart, this.trimEnd, this.undoButton),
      this.msg,
      el("p", { class: "keys-help rv-keys" }, "With the run view focused: ", el("kbd", { text: "←" }), el("kbd", { text: "→" }), " step a frame (", el("kbd", { text: "Shift" }), " 10), ", el("kbd", { text: "Space" }), " plays, ", el("kbd", { text: "Home" }), el("kbd", { text: "End" }), ", ", el("kbd", { text: "Esc" }), " clears the selection. Drag across the curves to select."),
    );
    r.addEventListener("keydown", (e) => this.key(e));
    r.addEventListener("pointerdown", (e) => {
      if (!e.target.closest("select, input, button")) r.focus({ preventScroll: true });
    });
    // The page blurs a clicked button so its keys drive again; a click in here keeps the
    // focus in the run view instead, or the arrows would steer the car. At once, not later:
    // the page's handler (on the document) runs next and finds the button no longer focused,
    // and a key pressed straight after the click reaches the run view.
    r.addEventListener("click", (e) => {
      if (e.detail > 0 && e.target.closest("button")) r.focus({ preventScroll: true });
    });
  }

  // -- opening and closing --

  async open(id) {
    const gen = ++this.generation;
    this.stopPlaying();
    Object.assign(this, { id, log: null, score: null, info: null, selection: null, drawnFrame: null, cursor: 0, freshest: null });
    this.showThrottleKeys();
    this.root.hidden = false;
    this.root.dataset.run = id;
    this.root.dataset.state = "loading";
    delete this.root.dataset.details;
    this.title.textContent = `Run ${id}`;
    this.say("");
    this.scoreText.textContent = "Score a model to draw its steering over the driver's.";
    this.moments.replaceChildren();
    this.progress.hidden = true;
    this.root.scrollIntoView({ block: "start" });
    this.root.focus({ preventScroll: true });
    const base = `/api/runs/${encodeURIComponent(id)}`;
    // The log is all it takes to show frames; the details (exclusions, counts) follow.
    const details = api(base);
    details.catch(() => {}); // reported below, once the log is in
    this.loadModels();
    let log;
    try {
      log = await api(`${base}/log`);
    } catch (err) {
      if (gen === this.generation) this.say(`Could not open run ${id}: ${err.message}`, "error");
      return;
    }
    if (gen !== this.generation) return;
    this.log = log;
    this.info = { frames: log.frame.length, excluded_frames: 0 };
    this.excluded = [];
    this.showThrottleKeys();
    this.targets = new Set(); // frames recently wanted under the cursor
    this.freshest = null; // the last of them to arrive
    this.frames = new Frames((n) => `${base}/frames/${n}`, (n) => {
      if (this.targets.has(n)) this.freshest = n;
      this.requestRender();
    });
    this.t0 = log.timestamp[0] ?? 0;
    this.stride = Math.max(1, Math.ceil(log.frame.length / SPARSE_FRAMES));
    this.lastWanted = null;
    this.setFine(false);
    if (log.error) this.say(log.error, "error");
    this.root.dataset.state = "ready";
    this.root.dataset.frames = String(log.frame.length);
    this.updateSummary();
    this.layout();
    this.seek(0);
    const edits = this.edits;
    try {
      const info = await details;
      if (gen !== this.generation) return;
      if (this.edits === edits) {
        // asked for before any change made here: a change's own answer is newer
        this.info = info;
        this.excluded = info.excluded || [];
      }
      this.background = null;
      this.updateSummary();
      this.readouts();
      this.requestRender();
      this.root.dataset.details = "1";
    } catch (err) {
      if (gen === this.generation) this.say(`Run ${id}: ${err.message}`, "error");
    }
  }

  close() {
    this.generation++;
    this.stopPlaying();
    this.root.hidden = true;
    this.id = null;
    this.log = null;
    delete this.root.dataset.run;
  }

  async loadModels() {
    let models = [];
    try {
      models = await api("/api/models");
    } catch {
      // the Models panel says why; scoring just has no choice
    }
    const current = this.modelSelect.value;
    this.modelSelect.replaceChildren(...models.map((m) => el("option", { value: m.name, text: m.name + (m.active ? " (active)" : "") })));
    const pick = models.find((m) => m.name === current) || models.find((m) => m.active) || models[0];
    if (pick) this.modelSelect.value = pick.name;
    this.scoreButton.disabled = models.length === 0;
  }

  // -- where the cursor is --

  get count() {
    return this.log ? this.log.frame.length : 0;
  }

  seek(i, { fromScrubber = false } = {}) {
    if (!this.log || !this.count) return;
    this.cursor = Math.max(0, Math.min(this.count - 1, Math.round(i)));
    if (!fromScrubber) this.showCursor();
    if (this.playing) this.playT = this.log.timestamp[this.cursor] - this.t0;
    this.prefetch();
    this.readouts();
    this.requestRender();
  }

  // The scrubber's range: the whole run, or in fine mode one frame a pixel around the cursor.
  setFine(on) {
    this.fine = on && this.count > 1;
    this.fineButton.setAttribute("aria-pressed", String(this.fine));
    this.scrubWindow(true);
  }

  scrubWindow(recentre) {
    const n = this.count;
    let lo = 0;
    let hi = Math.max(0, n - 1);
    if (this.fine) {
      const span = Math.min(n, Math.max(20, Math.round(this.scrub.clientWidth || 300)));
      lo = Number(this.scrub.min);
      if (recentre || this.cursor < lo || this.cursor > lo + span - 1) lo = this.cursor - Math.floor(span / 2);
      lo = Math.max(0, Math.min(n - span, lo));
      hi = lo + span - 1;
    }
    this.scrub.min = String(lo);
    this.scrub.max = String(hi);
    this.scrub.value = String(this.cursor);
    this.root.dataset.scrub = `${lo}-${hi}`;
    this.scrubSpan.textContent = this.fine && this.log ? `frames ${this.log.frame[lo]}–${this.log.frame[hi]}` : "";
  }

  // The scrubber follows the cursor; in fine mode its window moves when the cursor leaves it.
  showCursor() {
    if (this.fine && (this.cursor < Number(this.scrub.min) || this.cursor > Number(this.scrub.max))) this.scrubWindow(true);
    else this.scrub.value = String(this.cursor);
  }

  prefetch() {
    const f = this.log.frame;
    // A cursor that jumped far (a fast drag) wants its own frame first and nothing around it
    // that it will have left before the answers come.
    const jumped = Math.abs(this.cursor - (this.lastWanted ?? this.cursor)) > PREFETCH_AHEAD;
    this.lastWanted = this.cursor;
    const ahead = jumped ? 0 : this.playing ? PREFETCH_AHEAD * this.speed : PREFETCH_AHEAD / 2;
    const behind = jumped ? 0 : PREFETCH_BEHIND;
    const order = [this.cursor];
    this.targets.add(f[this.cursor]);
    if (this.targets.size > 256) this.targets.delete(this.targets.values().next().value);
    for (let d = 1; d <= Math.max(ahead, behind); d++) {
      if (d <= ahead && this.cursor + d < f.length) order.push(this.cursor + d);
      if (d <= behind && this.cursor - d >= 0) order.push(this.cursor - d);
    }
    const sparse = [];
    for (let i = 0; i < f.length; i += this.stride) sparse.push(f[i]);
    this.frames.want(order.map((i) => f[i]), sparse);
  }

  // The cached frame nearest the cursor, within the sparse frames' spacing.
  nearestCached() {
    const f = this.log.frame;
    for (let d = 0; d <= this.stride; d++) {
      if (this.cursor + d < f.length && this.frames.has(f[this.cursor + d])) return f[this.cursor + d];
      if (d && this.cursor - d >= 0 && this.frames.has(f[this.cursor - d])) return f[this.cursor - d];
    }
    return null;
  }

  readouts() {
    const L = this.log;
    const i = this.cursor;
    const fmt = (v) => (typeof v === "number" ? (v >= 0 ? "+" : "−") + Math.abs(v).toFixed(3) : "–");
    const t = L.timestamp[i] - this.t0;
    const total = L.timestamp[this.count - 1] - this.t0;
    this.hudFrame.textContent = `frame ${L.frame[i]} · ${t.toFixed(2)} s / ${total.toFixed(1)} s`;
    this.root.dataset.cursor = String(L.frame[i]);
    const mode = L.mode[i];
    const out = excludedSet(this.excluded)(L.frame[i]);
    this.hudMode.textContent = out ? `${mode} · excluded` : mode;
    this.hudMode.dataset.mode = mode;
    this.hudMode.classList.toggle("is-excluded", out);
    this.values.steering.textContent = fmt(L.steering[i]);
    this.values.throttle.textContent = fmt(L.throttle[i]);
    this.values.recorded.textContent = fmt(L.predicted?.[i]);
    this.values.scored.textContent = fmt(this.score?.predicted?.[i]);
    this.values.recordedThrottle.textContent = fmt(L.predicted_throttle?.[i]);
    this.values.scoredThrottle.textContent = fmt(this.score?.predicted_throttle?.[i]);
  }

  // The model's throttle, in the key and the readouts, only when the run recorded one or the
  // scored model predicts one.
  showThrottleKeys() {
    const has = { recordedThrottle: !!this.log?.predicted_throttle, scoredThrottle: !!this.score?.predicted_throttle };
    for (const [key, on] of Object.entries(has)) {
      this.keys[key].hidden = !on;
      this.valueRows[key].hidden = !on;
    }
  }

  // -- playback at the recorded rate --

  toggle() {
    if (this.playing) this.stopPlaying();
    else this.startPlaying();
  }

  startPlaying() {
    if (!this.log || this.count < 2) return;
    if (this.cursor >= this.count - 1) this.seek(0);
    this.playing = true;
    this.playT = this.log.timestamp[this.cursor] - this.t0;
    this.lastTick = performance.now();
    this.play.textContent = "Pause";
    this.root.dataset.playing = "1";
    const step = (now) => {
      if (!this.playing) return;
      this.playT += ((now - this.lastTick) / 1000) * this.speed;
      this.lastTick = now;
      const i = this.indexAt(this.playT + this.t0);
      if (i !== this.cursor) {
        this.cursor = i;
        this.showCursor();
        this.prefetch();
        this.readouts();
        this.requestRender();
      }
      if (i >= this.count - 1) this.stopPlaying();
      else requestAnimationFrame(step);
    };
    requestAnimationFrame(step);
  }

  stopPlaying() {
    this.playing = false;
    this.play.textContent = "Play";
    delete this.root.dataset.playing;
  }

  setSpeed(s) {
    this.speed = s;
    this.speedButtons.forEach((b, k) => b.setAttribute("aria-pressed", String(SPEEDS[k] === s)));
  }

  // The last frame captured at or before Unix time t.
  indexAt(t) {
    const ts = this.log.timestamp;
    let lo = 0;
    let hi = ts.length - 1;
    while (lo < hi) {
      const mid = (lo + hi + 1) >> 1;
      if (ts[mid] <= t) lo = mid;
      else hi = mid - 1;
    }
    return lo;
  }

  // -- drawing --

  requestRender() {
    if (this.renderQueued) return;
    this.renderQueued = true;
    requestAnimationFrame(() => {
      this.renderQueued = false;
      this.drawFrame();
      this.drawCurves();
    });
  }

  async drawFrame() {
    if (!this.log || this.decoding) return;
    const want = this.log.frame[this.cursor];
    if (want === this.drawnFrame) return;
    // The exact frame if it is here, else the nearest one that is, else the last frame the
    // cursor asked for to arrive: during a fast drag the picture follows a moment behind.
    let frame = this.frames.has(want) ? want : this.nearestCached();
    if (frame === null && this.freshest !== null && this.frames.has(this.freshest)) frame = this.freshest;
    if (frame === null || frame === this.drawnFrame) return;
    const blob = this.frames.get(frame);
    this.decoding = true;
    try {
      const bitmap = await createImageBitmap(blob);
      if (this.canvas.width !== bitmap.width || this.canvas.height !== bitmap.height) {
        this.canvas.width = bitmap.width;
        this.canvas.height = bitmap.height;
      }
      this.canvas.getContext("2d").drawImage(bitmap, 0, 0);
      bitmap.close();
      this.drawnFrame = frame;
      this.shown += 1;
      this.canvas.dataset.frame = String(frame);
      this.canvas.dataset.shown = String(this.shown);
    } catch {
      // not a picture the browser can decode: the frame number says where we are
    } finally {
      this.decoding = false;
    }
    if (this.log && this.log.frame[this.cursor] !== this.drawnFrame) this.requestRender();
  }

  layout() {
    const c = this.curves;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(c.clientWidth * dpr));
    const h = Math.max(1, Math.round(c.clientHeight * dpr));
    if (c.width !== w || c.height !== h) {
      c.width = w;
      c.height = h;
    }
    this.background = null;
    if (this.fine) this.scrubWindow(false); // a pixel is still one frame
    this.requestRender();
  }

  // Frame index i owns the slot [xOf(i), xOf(i + 1)) of the curves (canvas pixels): the
  // same columns the curves are drawn in, so what is shown under a pixel is what it selects.
  xOf(i) {
    return this.count ? (i / this.count) * this.curves.width : 0;
  }

  // The frame indexes under the screen column at clientX (several when the run has more
  // frames than the curves have pixels). Beyond either edge: the first or last column.
  spanAt(clientX) {
    const c = this.curves;
    const left = c.getBoundingClientRect().left + c.clientLeft; // inside the border
    const width = Math.max(1, c.clientWidth);
    const col = Math.max(0, Math.min(width - 1, Math.floor(clientX - left)));
    const n = this.count;
    const lo = Math.min(n - 1, Math.floor((col * n) / width));
    return [lo, Math.max(lo, Math.min(n - 1, Math.ceil(((col + 1) * n) / width) - 1))];
  }

  indexOfX(clientX) {
    const [lo, hi] = this.spanAt(clientX);
    return Math.round((lo + hi) / 2);
  }

  // Bands, curves and exclusions change rarely: they are drawn once into an offscreen canvas.
  paintBackground() {
    const { width: w, height: h } = this.curves;
    const bg = document.createElement("canvas");
    bg.width = w;
    bg.height = h;
    const g = bg.getContext("2d");
    const L = this.log;
    const n = this.count;
    const pad = Math.round(6 * (window.devicePixelRatio || 1));
    const y = (v) => pad + (1 - (v + 1) / 2) * (h - 2 * pad);
    g.fillStyle = COLORS.background;
    g.fillRect(0, 0, w, h);
    // modes as bands
    let start = 0;
    for (let i = 1; i <= n; i++) {
      if (i === n || L.mode[i] !== L.mode[start]) {
        const color = COLORS[L.mode[start]];
        if (color) {
          g.fillStyle = color;
          g.fillRect(this.xOf(start), 0, Math.max(1, this.xOf(i) - this.xOf(start)), h);
        }
        start = i;
      }
    }
    g.strokeStyle = COLORS.grid;
    g.lineWidth = 1;
    for (const v of [-1, 0, 1]) {
      g.beginPath();
      g.moveTo(0, Math.round(y(v)) + 0.5);
      g.lineTo(w, Math.round(y(v)) + 0.5);
      g.stroke();
    }
    const series = [
      [L.throttle, COLORS.throttle, 1, []],
      [L.predicted_throttle, COLORS.recordedThrottle, 1.5, [5, 4]],
      [this.score?.predicted_throttle, COLORS.scoredThrottle, 1.5, []],
      [L.predicted, COLORS.recorded, 1.5, [5, 4]],
      [L.steering, COLORS.steering, 2, []],
      [this.score?.predicted, COLORS.scored, 2, []],
    ];
    for (const [values, color, width, dash] of series) {
      if (values) this.polyline(g, values, y, color, width * (window.devicePixelRatio || 1), dash);
    }
    // excluded stretches: darkened, with the frames still drawn under them
    g.fillStyle = COLORS.excluded;
    const frameIndex = new Map(L.frame.map((f, i) => [f, i]));
    for (const [a, b] of this.excluded) {
      const ia = frameIndex.get(a) ?? this.nearestIndex(a);
      const ib = frameIndex.get(b) ?? this.nearestIndex(b);
      g.fillRect(this.xOf(ia), 0, Math.max(2, this.xOf(ib + 1) - this.xOf(ia)), h);
    }
    this.background = bg;
  }

  nearestIndex(frame) {
    const f = this.log.frame;
    let lo = 0;
    let hi = f.length - 1;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (f[mid] < frame) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  // One column per pixel: the lowest and highest value in it, so 20,000 frames draw fast.
  polyline(g, values, y, color, width, dash) {
    const w = this.curves.width;
    const n = values.length;
    g.save();
    g.strokeStyle = color;
    g.lineWidth = width;
    g.setLineDash(dash);
    g.lineJoin = "round";
    g.beginPath();
    let pen = false;
    const perPx = n / Math.max(1, w);
    if (perPx <= 1) {
      for (let i = 0; i < n; i++) {
        const v = values[i];
        if (v === null || v === undefined) {
          pen = false;
          continue;
        }
        const x = this.xOf(i + 0.5);
        if (pen) g.lineTo(x, y(v));
        else g.moveTo(x, y(v));
        pen = true;
      }
    } else {
      for (let x = 0; x < w; x++) {
        const a = Math.floor(x * perPx);
        const b = Math.min(n, Math.floor((x + 1) * perPx));
        let lo = Infinity;
        let hi = -Infinity;
        for (let i = a; i < b; i++) {
          const v = values[i];
          if (v === null || v === undefined) continue;
          if (v < lo) lo = v;
          if (v > hi) hi = v;
        }
        if (lo === Infinity) {
          pen = false;
          continue;
        }
        if (pen) g.lineTo(x + 0.5, y(lo));
        else g.moveTo(x + 0.5, y(lo));
        g.lineTo(x + 0.5, y(hi));
        pen = true;
      }
    }
    g.stroke();
    g.restore();
  }

  drawCurves() {
    if (!this.log) return;
    const c = this.curves;
    if (!this.background || this.background.width !== c.width || this.background.height !== c.height) this.paintBackground();
    const g = c.getContext("2d");
    g.clearRect(0, 0, c.width, c.height);
    g.drawImage(this.background, 0, 0);
    if (this.selection) {
      const [a, b] = this.selection;
      g.fillStyle = COLORS.selection;
      g.fillRect(this.xOf(a), 0, Math.max(2, this.xOf(b + 1) - this.xOf(a)), c.height);
    }
    const x = Math.round(this.xOf(this.cursor + 0.5)) + 0.5;
    g.strokeStyle = COLORS.cursor;
    g.lineWidth = Math.max(1, window.devicePixelRatio || 1);
    g.beginPath();
    g.moveTo(x, 0);
    g.lineTo(x, c.height);
    g.stroke();
    this.updateButtons();
  }

  // -- selecting on the curves --

  press(e) {
    if (!this.log || !this.count || e.button !== 0) return;
    this.curves.setPointerCapture(e.pointerId);
    this.pressed = { x: e.clientX, span: this.spanAt(e.clientX), dragging: false };
  }

  drag(e) {
    const p = this.pressed;
    if (!p) return;
    if (!p.dragging && Math.abs(e.clientX - p.x) < DRAG_PX) return;
    p.dragging = true;
    const [lo, hi] = this.spanAt(e.clientX);
    this.selection = [Math.min(p.span[0], lo), Math.max(p.span[1], hi)];
    this.root.dataset.selection = this.selectionFrames().join("-");
    this.requestRender();
  }

  lift(e) {
    const p = this.pressed;
    this.pressed = null;
    if (!p) return;
    if (!p.dragging) {
      this.seek(this.indexOfX(e.clientX));
      return;
    }
    this.seek(this.selection[0]);
    const [a, b] = this.selectionFrames();
    this.say(`Selected frames ${a}–${b}: Exclude selection leaves them out of training.`);
  }

  selectionFrames() {
    return this.selection ? this.selection.map((i) => this.log.frame[i]) : null;
  }

  clearSelection() {
    this.selection = null;
    delete this.root.dataset.selection;
    this.requestRender();
  }

  // -- curation: every change is a PUT of the whole list; the car keeps the undo history --
  // in the run's run.json, so Undo works after the run is reopened, and on any page.

  // Edits run one after another, each built from the answer to the one before: two quick
  // clicks (Trim start, then Trim end) must not both start from the same old list.
  curate(edit) {
    const next = this.curating.then(edit);
    this.curating = next.catch(() => {});
    return next;
  }

  // How many of the run's frames the ranges cover.
  coveredFrames(ranges) {
    const f = this.log.frame;
    const below = (v) => {
      let lo = 0;
      let hi = f.length;
      while (lo < hi) {
        const mid = (lo + hi) >> 1;
        if (f[mid] < v) lo = mid + 1;
        else hi = mid;
      }
      return lo;
    };
    return ranges.reduce((sum, [a, b]) => sum + Math.max(0, below(b + 1) - below(a)), 0);
  }

  // A change that leaves out more than half the run is asked about first: a slip (a trim at
  // the wrong end, a selection across the whole run) must never pass silently. Once that
  // was confirmed, a smaller change on top is not asked again.
  async mayExclude(ranges) {
    const total = this.count;
    const after = this.coveredFrames(ranges);
    const before = this.coveredFrames(this.excluded);
    const added = after - before;
    if (added <= 0 || after * 2 <= total) return true;
    if (before * 2 > total && added * 2 <= total) return true;
    const kept = total - after;
    return confirmDialog(
      "Leave out most of this run?",
      `This change leaves out ${after} of the run's ${total} frames: only ${kept} would be kept for training. Undo takes it back.`,
      `Leave out ${after} frames`,
    );
  }

  async setExcluded(ranges, note, { asked = false } = {}) {
    if (!asked && !(await this.mayExclude(ranges))) {
      this.say("Not changed.");
      return false;
    }
    return this.changed(
      api(`/api/runs/${encodeURIComponent(this.id)}/excluded`, {
        method: "PUT",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ ranges }),
      }),
      note,
    );
  }

  // The car's answer to a change (its exclusions, counts and undo steps), shown everywhere.
  async changed(request, note) {
    try {
      const res = await request;
      this.excluded = res.excluded;
      this.info = { ...this.info, ...res };
      this.edits += 1;
      this.background = null;
      this.updateSummary();
      this.readouts();
      this.scoreSummary();
      this.requestRender();
      this.say(note);
      document.dispatchEvent(new CustomEvent("rolle:run-changed", { detail: { id: this.id } }));
      return true;
    } catch (err) {
      this.say(`Not changed: ${err.message}`, "error");
      return false;
    }
  }

  async excludeSelection() {
    const sel = this.selectionFrames();
    if (!sel) return;
    if (await this.setExcluded(mergeRanges([...this.excluded, sel]), `Excluded frames ${sel[0]}–${sel[1]}.`)) this.clearSelection();
  }

  async includeSelection() {
    const sel = this.selectionFrames();
    if (!sel) return;
    if (await this.setExcluded(subtractRange(this.excluded, sel), `Frames ${sel[0]}–${sel[1]} are kept again.`)) this.clearSelection();
  }

  // Trim start leaves out the frames before the cursor, Trim end the frames after it. A
  // trim on the wrong side of the other one (the end before the start) would leave out the
  // whole run: it is offered swapped instead, and changes nothing unless confirmed.
  async trim(which, at = this.cursor) {
    const f = this.log.frame;
    const first = f[0];
    const last = f[f.length - 1];
    const here = f[at];
    const range = which === "start" ? [first, here - 1] : [here + 1, last];
    if (range[0] > range[1]) return;
    const head = this.excluded.find(([a]) => a === first); // the trimmed start, if any
    const tail = this.excluded.find(([, b]) => b === last); // the trimmed end
    if (which === "end" && head && here <= head[1]) return this.swapTrims(here, head[1] + 1, head, "end");
    if (which === "start" && tail && here >= tail[0]) return this.swapTrims(tail[0] - 1, here, tail, "start");
    const text = which === "start" ? `Trimmed the start: frames before ${here} excluded.` : `Trimmed the end: frames after ${here} excluded.`;
    await this.setExcluded(mergeRanges([...this.excluded, range]), text);
  }

  // Keep frames `from`..`to` (the two trims the right way round) in place of the old trim.
  async swapTrims(from, to, old, which) {
    const f = this.log.frame;
    const ends = [[f[0], from - 1], [to + 1, f[f.length - 1]]].filter(([a, b]) => a <= b);
    const ranges = mergeRanges([...subtractRange(this.excluded, old), ...ends]);
    const kept = this.count - this.coveredFrames(ranges);
    const [title, where] = which === "end"
      ? ["Trim end before the trim start?", `Frame ${from} is before the trimmed start (frame ${to})`]
      : ["Trim start after the trim end?", `Frame ${to} is after the trimmed end (frame ${from})`];
    const ok = await confirmDialog(
      title,
      `${where}: trimming here would leave out the whole run. Swap the two instead and keep frames ${from}–${to} (${kept} frames)?`,
      `Swap: keep ${from}–${to}`,
    );
    if (!ok) {
      this.say(`Not changed: the trim end must come after the trim start (here frames ${from}–${to} would be kept).`);
      return;
    }
    await this.setExcluded(ranges, `Trims swapped: frames ${from}–${to} kept.`, { asked: true });
  }

  async undoLast() {
    if (!this.info?.undo) return;
    await this.changed(api(`/api/runs/${encodeURIComponent(this.id)}/excluded/undo`, { method: "POST" }), "Undone.");
  }

  updateButtons() {
    const has = !!this.selection;
    this.excludeButton.disabled = !has;
    this.includeButton.disabled = !has || !this.excluded.length;
    this.undoButton.disabled = !this.info?.undo;
    this.undoButton.title = this.info?.undo ? `${this.info.undo} step${this.info.undo === 1 ? "" : "s"} to undo, kept with the run` : "Nothing to undo";
    this.trimStart.disabled = !this.count || this.cursor === 0;
    this.trimEnd.disabled = !this.count || this.cursor >= this.count - 1;
    this.prevButton.disabled = !this.count || this.cursor === 0;
    this.nextButton.disabled = !this.count || this.cursor >= this.count - 1;
  }

  updateSummary() {
    const i = this.info || {};
    const L = this.log;
    const total = L ? L.frame.length : i.frames || 0;
    const excluded = i.excluded_frames ?? 0;
    const seconds = L && L.timestamp.length > 1 ? L.timestamp[L.timestamp.length - 1] - this.t0 : 0;
    const modes = L ? L.mode.reduce((m, k) => ((m[k] = (m[k] || 0) + 1), m), {}) : {};
    const pct = (k) => (modes[k] ? ` · ${k} ${Math.round((100 * modes[k]) / total)}%` : "");
    this.summary.textContent = `${total} frames · ${seconds.toFixed(1)} s · ${total - excluded} kept, ${excluded} excluded${pct("takeover")}${pct("autonomous")}`;
    this.root.dataset.kept = String(total - excluded);
  }

  // -- the model against the human --

  async startScore() {
    const model = this.modelSelect.value;
    if (!model || !this.id) return;
    const gen = this.generation;
    this.scoreButton.disabled = true;
    this.progress.hidden = false;
    this.progress.value = 0;
    this.scoreText.textContent = `Scoring ${model}…`;
    try {
      const { job } = await api(`/api/runs/${encodeURIComponent(this.id)}/score`, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ model }),
      });
      for (;;) {
        const state = await api(`/api/jobs/${encodeURIComponent(job)}`);
        if (gen !== this.generation) return;
        this.progress.value = state.progress;
        if (state.state === "done") {
          this.score = { ...state.result, model };
          this.background = null;
          this.showThrottleKeys();
          this.scoreSummary();
          this.readouts();
          this.requestRender();
          break;
        }
        if (state.state === "error") throw new Error(state.error);
        this.scoreText.textContent = state.paused
          ? `Scoring ${model}: waiting while the car drives autonomously…`
          : `Scoring ${model}… ${Math.round(state.progress * 100)}%`;
        await new Promise((r) => setTimeout(r, POLL_MS));
      }
    } catch (err) {
      if (gen === this.generation) this.scoreText.textContent = `Could not score: ${err.message}`;
    } finally {
      if (gen === this.generation) {
        this.scoreButton.disabled = false;
        this.progress.hidden = true;
      }
    }
  }

  // MSE and mean absolute error as the car computed them (the throttle's too, when the model
  // predicts it); recomputed here over the same frames (kept, steered by a person) once the
  // exclusions change after scoring.
  scoreSummary() {
    const s = this.score;
    if (!s) return;
    const same = JSON.stringify(s.excluded) === JSON.stringify(this.excluded);
    const thr = s.predicted_throttle;
    let { mse, mae, frames, throttle_mse: tMse, throttle_mae: tMae } = s;
    if (!same) {
      const out = excludedSet(this.excluded);
      const L = this.log;
      const sum = { sq: 0, ab: 0, tSq: 0, tAb: 0 };
      frames = 0;
      for (let i = 0; i < L.frame.length; i++) {
        if (L.mode[i] === "autonomous" || out(L.frame[i])) continue;
        const d = s.predicted[i] - L.steering[i];
        sum.sq += d * d;
        sum.ab += Math.abs(d);
        if (thr) {
          const t = thr[i] - L.throttle[i];
          sum.tSq += t * t;
          sum.tAb += Math.abs(t);
        }
        frames++;
      }
      mse = frames ? sum.sq / frames : null;
      mae = frames ? sum.ab / frames : null;
      tMse = frames ? sum.tSq / frames : null;
      tMae = frames ? sum.tAb / frames : null;
    }
    const num = (v) => (v === null || v === undefined ? "–" : v.toFixed(4));
    const throttle = thr
      ? [` Throttle: MSE `, el("b", { class: "rv-throttle-mse", text: num(tMse) }), ` · mean abs. error `, el("b", { class: "rv-throttle-mae", text: num(tMae) }), "."]
      : [];
    this.scoreText.replaceChildren(
      el("strong", { text: s.model }),
      ` against the driver: ${thr ? "steering " : ""}MSE `,
      el("b", { class: "rv-mse", text: num(mse) }),
      ` · mean abs. error `,
      el("b", { class: "rv-mae", text: num(mae) }),
      ` over ${frames} frames${same ? "" : " (recomputed for the current exclusions)"}.`,
      ...throttle,
    );
    this.root.dataset.mse = mse === null ? "" : String(mse);
    const out = excludedSet(this.excluded);
    const moments = (s.disagreements || []).filter((m) => !out(m.frame));
    this.moments.replaceChildren(
      ...moments.map((m) => {
        const b = el("button", {
          type: "button",
          class: "link",
          text: `frame ${m.frame} · ${m.t.toFixed(1)} s · driver ${m.steering.toFixed(2)}, model ${m.predicted.toFixed(2)}`,
          onclick: () => this.seek(this.nearestIndex(m.frame)),
        });
        return el("li", {}, b);
      }),
    );
    if (moments.length) this.moments.prepend(el("li", { class: "muted rv-moments-head", text: "Where they disagree most:" }));
  }

  // -- keys, only while the view has focus --

  key(e) {
    if (!this.log || e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.target instanceof HTMLSelectElement) return;
    const step = e.shiftKey ? 10 : 1;
    const fps = this.count > 1 ? (this.count - 1) / Math.max(1e-6, this.log.timestamp[this.count - 1] - this.t0) : 1;
    const actions = {
      ArrowLeft: () => this.seek(this.cursor - step),
      ArrowRight: () => this.seek(this.cursor + step),
      PageUp: () => this.seek(this.cursor - Math.round(fps)),
      PageDown: () => this.seek(this.cursor + Math.round(fps)),
      Home: () => this.seek(0),
      End: () => this.seek(this.count - 1),
      Space: () => !e.repeat && this.toggle(),
      Escape: () => this.clearSelection(),
    };
    const act = actions[e.code];
    if (!act) return;
    // The page's own keys drive the car: here they belong to the run view alone.
    e.preventDefault();
    e.stopPropagation();
    act();
  }

  say(text, kind = "ok") {
    this.msg.textContent = text;
    this.msg.className = `msg rv-msg msg-${kind}`;
    this.msg.setAttribute("role", kind === "error" ? "alert" : "status");
  }
}

const root = document.getElementById("runview");
if (root) {
  const view = new RunView(root);
  document.addEventListener("rolle:open-run", (e) => view.open(e.detail.id));
  document.addEventListener("rolle:models-changed", () => view.id && view.loadModels());
  window.rolleRunView = view; // for the tests and the bench, which read its state
}
