// The RollE pilot page: one websocket to the car, live view, driving, and the panels.
// Binary messages are camera frames; text messages are JSON, handled by type. What the
// page shows comes from the car: the page only adds what the pilot's hands are doing.
// The page reacts to the car's refusals and notices by their `code`; their text is for
// people and is shown as it comes.

import { CalibrationPanel } from "./calibrate.js";
import { api, ModelsPanel, RunsPanel, el } from "./panels.js";
import { DRIVE_KEYS, GamepadPilot, Joystick, KeyboardPilot } from "./pilot.js";
import { SimMap } from "./simmap.js";
import { LiveView } from "./view.js";

const TICK_MS = 50; // pilot commands go out at a steady 20 Hz
const STALL_MS = 1500; // no message for this long: the link is gone, even if no close came
const LATCH_SHOW_MS = 300; // a latch the page's next tick clears at once is not worth a banner
const REST = { steering: 0, throttle: 0, hands: false };
const $ = (id) => document.getElementById(id);

// Opening /?token=… is answered by the server with a cookie and a redirect; should the
// token still be in the address (a proxy, a bookmark), take it out of sight and history.
if (new URLSearchParams(location.search).has("token")) {
  history.replaceState(null, "", location.pathname + location.hash);
}

const car = { client: null, sim: false, t: null, connected: false, control: "none", fault: null };
let ws = null;
let want = false; // this page means to pilot: it sends drive (or heartbeat) every tick
let lastMessage = 0;
let attempts = 0;
let reconnectTimer = null;
let everConnected = false;
let padMoved = false;
let releasedAt = -Infinity; // the car's watchdog answers a release with a failsafe notice
let stopping = false; // this page sent Stop and the car has not answered yet: no takeover
let tookOver = false; // the last command sent was a takeover: the next one gives the wheel back
let handsOn = false; // the last command sent carried the pilot's hands (not at rest)
let latchedAt = null; // since when the car has reported its throttle latched

const view = new LiveView($("view"));
const keyboard = new KeyboardPilot();
const joystick = new Joystick($("joystick"), $("joy-knob"), () => (want ? sendNow() : claim()), () => sendNow());
const gamepad = new GamepadPilot((button) => {
  if (button === "stop") stop();
  else if (button === "record") toggleRecord();
  else if (button === "autonomous") setMode(car.t?.mode === "autonomous" ? "manual" : "autonomous");
});
const runs = new RunsPanel({ list: $("runs"), empty: $("runs-empty"), refresh: $("runs-refresh"), toast });
const models = new ModelsPanel({ list: $("models"), empty: $("models-empty"), file: $("model-file"), msg: $("model-msg"), toast });
document.addEventListener("rolle:model-trained", () => models.load()); // the Train panel made one
const cal = new CalibrationPanel({ send, claim, toast });
const simMap = new SimMap($("map"), $("sim-info"));

// -- the link --

function connect() {
  clearTimeout(reconnectTimer);
  const socket = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  socket.binaryType = "blob";
  ws = socket;
  setLink("wait", everConnected ? "reconnecting…" : "connecting…");
  socket.onopen = () => {
    attempts = 0;
    lastMessage = performance.now();
  };
  socket.onmessage = (ev) => {
    if (socket !== ws) return;
    lastMessage = performance.now();
    if (typeof ev.data === "string") handle(JSON.parse(ev.data));
    else view.frame(ev.data);
  };
  socket.onclose = () => {
    if (socket === ws) lost();
  };
}

// The link is gone: the car's failsafe has already put it to neutral.
function lost() {
  const socket = ws;
  ws = null;
  if (socket) {
    socket.onmessage = socket.onclose = null;
    try { socket.close(); } catch { /* already closed */ }
  }
  const was = car.connected;
  car.connected = false;
  car.control = "none";
  want = false;
  tookOver = false;
  // Nothing is sent until a fresh press: a key or a thumb held through the outage is forgotten.
  keyboard.releaseAll();
  joystick.reset();
  setLink("down", "disconnected, car stopped");
  banner("disconnected, car stopped", "reconnecting…");
  document.body.dataset.link = "down";
  render();
  attempts += 1;
  if (!was && attempts >= 3) checkAccess();
  const delay = Math.min(2000, 400 * 2 ** Math.min(attempts - 1, 3));
  reconnectTimer = setTimeout(connect, delay);
}

async function checkAccess() {
  try {
    await api("/api/status");
  } catch (err) {
    if (err.code === "unauthorized") $("denied").hidden = false;
  }
}

function send(msg) {
  if (!ws || ws.readyState !== WebSocket.OPEN) return false;
  if (ws.bufferedAmount > 64 * 1024) return false; // a congested link: never queue stale commands
  ws.send(JSON.stringify(msg));
  return true;
}

// -- messages from the car --

function handle(msg) {
  switch (msg.type) {
    case "hello":
      car.client = msg.client;
      car.sim = !!msg.sim;
      car.connected = true;
      everConnected = true;
      stopping = false;
      $("denied").hidden = true;
      document.body.dataset.link = "up";
      document.body.dataset.car = car.sim ? "sim" : "car";
      setLink("up", "connected", msg.sim ? " · simulator" : " · car");
      banner(null);
      telemetry({ ...msg.status, type: "telemetry", control: msg.status.pilot ? "other" : "none" });
      $("auto-throttle").value = msg.status.autopilot_throttle;
      $("sim-panel").hidden = !car.sim;
      if (car.sim) simMap.load();
      runs.load();
      models.load();
      break;
    case "telemetry":
      telemetry(msg);
      break;
    case "error":
      refused(msg);
      break;
    case "failsafe":
      failsafe(msg);
      break;
    case "fault":
      car.fault = msg.error;
      render();
      if (msg.error) toast(msg.error, "error");
      break;
    case "mode":
      if (car.t) car.t.mode = msg.mode; // before the next frame's telemetry: the tick must know
      stopping = false;
      if (msg.mode === "autonomous") {
        models.clearHint();
        toast("Autonomous: the model steers. Steer yourself to take over; Space or Stop ends it.");
      }
      render();
      break;
    case "session":
      toast(`Autonomous session: ${duration(msg.autonomous_s)}, ${plural(msg.interventions, "intervention")}, autonomy ${pct(msg.autonomy)}`);
      break;
    case "lap":
      toast(typeof msg.lap_s === "number" ? `Lap: ${lapTime(msg.lap_s)}` : "Lap timing started: press L each time the car crosses the line");
      break;
    case "recording":
      if (msg.on) toast(`Recording run ${msg.run}`);
      else toast(`Run ${msg.run} saved${msg.reason ? ` (${msg.reason})` : ""}`, msg.code ? "error" : "info");
      runs.load();
      if (!msg.on) setTimeout(() => runs.load(), 1500); // the writer finishes the run just after
      break;
    case "control":
      if (msg.pilot && msg.pilot !== car.client) toast("Another pilot has taken control: this page watches", "warn");
      break;
    case "model":
      models.load();
      if (msg.model) toast(`Model ${msg.model} is active`);
      break;
    case "calibration":
      cal.answer(msg);
      break;
    default:
      break; // a newer car may send more; this page ignores what it does not know
  }
}

// A request the car refused. `code` says what to do; `about` which request it was.
function refused(msg) {
  switch (msg.code) {
    case "another_pilot":
      want = false;
      toast("Another pilot holds control: this page can watch and Stop", "warn");
      return;
    case "calibrating":
      if (cal.refused(msg.error)) return; // shown in the panel, beside the values
      break;
    case "stop_latched":
      if (msg.about === "drive") {
        // Sent once per stop; the banner stays while the controls are held.
        toast("Stopped: let go of the controls to drive again", "warn");
        return;
      }
      break;
    default:
      break;
  }
  toast(msg.error, "error");
}

function failsafe(msg) {
  // Whoever stopped the car, it now holds the throttle at neutral until this page's
  // controls are back at rest; the page keeps reporting what the hands really do.
  stopping = false;
  tookOver = false;
  if (msg.code === "no_command" && performance.now() - releasedAt < 2000) toast("Control released: the car is at neutral");
  else if (msg.code === "stop_pressed") toast("Stopped: throttle neutral, manual mode", "warn");
  else toast(`Car stopped: ${msg.reason}`, "warn");
}

function telemetry(t) {
  car.t = t;
  car.control = t.control ?? car.control;
  if ("fault" in t) car.fault = t.fault;
  if (t.latched) latchedAt ??= performance.now();
  else latchedAt = null;
  if (car.control === "other" && want) {
    want = false;
    toast("Another pilot holds control: this page can watch and Stop", "warn");
  }
  view.update(t);
  if (t.sim) simMap.pose(t.sim);
  render();
}

// -- pilot commands --

// Starts piloting. The first command goes out at once; it carries the hands as they are
// before the press or touch that called this (at rest), unless `first` says otherwise.
function claim(first = null) {
  if (!car.connected) return false;
  if (car.control === "other") {
    toast("Another pilot holds control: this page can watch and Stop", "warn");
    return false;
  }
  if (!want) {
    want = true;
    command(first ?? read(performance.now()));
  }
  return true;
}

function release() {
  want = false;
  releasedAt = performance.now();
  keyboard.releaseAll();
  joystick.reset();
  render();
}

function stop() {
  send({ type: "stop" }); // anyone may stop, pilot or not
  stopping = true; // until the car answers, a held key is no takeover of a car that stops
  tookOver = false;
}

function setMode(mode) {
  if (claim()) send({ type: "mode", mode });
}

function toggleRecord() {
  if (claim()) send({ type: "record", on: !car.t?.recording });
}

function markLap() {
  if (car.sim) {
    toast("In the simulator, laps are timed at the start line by themselves");
    return;
  }
  if (claim()) send({ type: "lap" });
}

function limit() {
  return Number($("limit").value);
}

const autonomous = () => car.t?.mode === "autonomous" && !stopping;

// What the hands are doing now: steering, throttle (within the limit), and whether any
// control is held (`hands`: a drive key down, the joystick touched, a gamepad stick or
// trigger beyond its dead zone).
function read(now) {
  const key = keyboard.update(now);
  const pad = gamepad.read();
  const padStart = !!pad && !padMoved;
  padMoved = !!pad;
  const override = cal.override;
  if (override) return { ...override, source: "calibration", hands: false, padStart };
  let c, source;
  if (joystick.active) [c, source] = [joystick.command(), "touch joystick"];
  else if (pad) [c, source] = [pad, "gamepad"];
  else [c, source] = [key, keyboard.active ? "keyboard" : null];
  const lim = limit();
  return {
    steering: c.steering,
    throttle: Math.max(-lim, Math.min(lim, c.throttle * lim)),
    source,
    hands: joystick.active || !!pad || keyboard.holding,
    padStart,
  };
}

// One command for the car. Manual: drive. Autonomous: a takeover drive while the hands
// are on a control (the car keeps the autonomous throttle unless the pilot gives one),
// one plain drive to give the wheel back, else the heartbeat.
function command(c) {
  let msg;
  if (!autonomous()) {
    msg = { type: "drive", steering: round(c.steering), throttle: round(c.throttle) };
  } else if (c.hands) {
    const throttle = c.throttle !== 0 ? c.throttle : Number(car.t.autopilot_throttle ?? 0);
    msg = { type: "drive", steering: round(c.steering), throttle: round(throttle), takeover: true };
  } else if (tookOver || car.t?.takeover) {
    msg = { type: "drive", steering: 0, throttle: 0 };
  } else {
    msg = { type: "heartbeat" };
  }
  if (!send(msg)) return false;
  keyboard.sent();
  tookOver = msg.takeover === true;
  handsOn = c.hands && c.throttle !== 0;
  return true;
}

// The hands' state at once, between ticks: a control let go reaches the car before the
// next press or touch does, so the car sees them come back to rest, however quick.
function sendNow() {
  if (want && car.connected) command(read(performance.now()));
}

function tick() {
  const now = performance.now();
  if (ws && car.connected && now - lastMessage > STALL_MS) {
    lost();
    return;
  }
  const c = read(now);
  if (c.source) setText("r-input", c.source === "gamepad" && gamepad.name ? `gamepad · ${gamepad.name.slice(0, 28)}` : c.source);
  // A stick pushed from rest starts piloting, once per push; the car sees the rest first.
  if (c.padStart && !want && !claim(REST)) return;
  if (!want || !car.connected) return;
  command(c);
}

const round = (v) => Math.round(v * 1000) / 1000;

// -- words and numbers for people --

const plural = (n, one, many = `${one}s`) => `${n} ${n === 1 ? one : many}`;
const pct = (v) => (typeof v === "number" ? `${Math.round(v)}%` : "–");

function duration(s) {
  if (typeof s !== "number") return "–";
  const total = Math.floor(s);
  const h = Math.floor(total / 3600), m = Math.floor((total % 3600) / 60), sec = total % 60;
  const two = (v) => String(v).padStart(2, "0");
  return h ? `${h}:${two(m)}:${two(sec)}` : `${m}:${two(sec)}`;
}

function lapTime(s) {
  if (typeof s !== "number") return "–";
  if (s < 60) return `${s.toFixed(2)} s`;
  return `${Math.floor(s / 60)}:${(s % 60).toFixed(2).padStart(5, "0")}`;
}

function clock(iso) {
  const d = iso ? new Date(iso) : null;
  return d && !Number.isNaN(d.getTime()) ? d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" }) : "";
}

// -- drawing the state --

function setText(id, text) {
  const node = $(id);
  if (node.textContent !== text) node.textContent = text;
}

function setLink(kind, text, detail = "") {
  pill($("link"), kind, text, detail);
}

function pill(node, kind, text, detail = "") {
  node.className = `pill pill-${kind}`;
  if (node.textContent === text + detail) return;
  node.replaceChildren(text, detail ? el("span", { class: "detail", text: detail }) : "");
}

function banner(title, detail = "", kind = "down") {
  const node = $("banner");
  if (!title) {
    node.hidden = true;
    node.dataset.title = "";
    node.replaceChildren();
    return;
  }
  if (node.dataset.title === title && !node.hidden) return;
  node.dataset.title = title;
  node.className = `banner banner-${kind}`;
  node.replaceChildren(el("strong", { text: title }), detail ? el("span", { text: detail }) : "");
  node.hidden = false;
}

const fmt = (v, digits = 2) => (typeof v === "number" ? (v >= 0 ? "+" : "−") + Math.abs(v).toFixed(digits) : "–");

function render() {
  const up = car.connected;
  const t = (up && car.t) || {}; // while disconnected the page knows nothing of the car
  const auto = t.mode === "autonomous";
  const other = up && car.control === "other";
  const mine = up && car.control === "you";
  const takeover = auto && !!t.takeover;

  $("mode-manual").setAttribute("aria-pressed", String(!auto));
  $("mode-auto").setAttribute("aria-pressed", String(auto));
  const rec = $("record");
  rec.setAttribute("aria-pressed", String(!!t.recording));
  setText("record-label", t.recording ? `Recording · ${t.recorded_frames ?? 0} frames` : "Record");
  for (const id of ["mode-manual", "mode-auto", "record", "auto-throttle", "sim-reset"]) $(id).disabled = !up || other;
  $("stop").disabled = !up;

  const ctl = $("control");
  ctl.disabled = !up || other;
  ctl.textContent = other ? "Another pilot drives" : mine && want ? "Release control" : "Take control";
  ctl.dataset.state = other ? "other" : mine ? "you" : "free";
  document.body.dataset.control = other ? "other" : mine ? "you" : "free";

  if (up) {
    const latched = mine && want && t.latched && (handsOn || performance.now() - (latchedAt ?? Infinity) > LATCH_SHOW_MS);
    if (car.fault) banner("Fault: car stopped", car.fault, "fault");
    else if (other) banner("Another pilot holds control", "You are watching. Stop still works.", "watch");
    else if (latched) banner("Stopped: let go of the controls to drive again", "The car holds the throttle at neutral until your keys, joystick or gamepad are back at rest.", "latched");
    else if (t.lap?.wrong_way === true) banner("Wrong way", "The car is going against the track's direction: turn it round. Laps driven backwards do not count.", "wrongway");
    else banner(null);
  }

  setText("hud-mode", up ? (auto ? "autonomous" : "manual") : "offline");
  $("hud-mode").dataset.mode = auto ? "autonomous" : "manual";
  $("hud-takeover").hidden = !takeover;
  $("view-wrap").dataset.takeover = String(takeover);
  $("hud-autonomy").hidden = !(auto && typeof t.autonomy === "number");
  setText("hud-autonomy-pct", pct(t.autonomy));
  $("hud-rec").hidden = !t.recording;
  setText("hud-rec-frames", String(t.recorded_frames ?? 0));
  setText("r-mode", up ? (takeover ? "Takeover" : auto ? "Autonomous" : "Manual") : "–");
  setText("r-rec", t.recording ? `● ${t.recorded_frames ?? 0} frames${t.dropped_frames ? `, ${t.dropped_frames} dropped` : ""}` : "off");
  $("r-rec").classList.toggle("rec-on", !!t.recording);
  setText("r-steer", fmt(t.steering));
  setText("r-pred", fmt(t.predicted));
  // Under the commanded throttle, the model's own (before its cap and rise limit).
  const modelThr = up && typeof t.predicted_throttle === "number" ? ` · model ${fmt(t.predicted_throttle)}` : "";
  setText("gauge-label", `throttle${modelThr}`);
  // A model that predicts throttle drives at its own, up to the slider: the slider is its cap.
  setText("auto-throttle-name", t.model_predicts_throttle ? "Autonomous throttle cap" : "Autonomous throttle");
  setText("r-fps", typeof t.fps === "number" ? `${t.fps.toFixed(0)} fps` : "–");
  setText("r-age", typeof t.sent_age_ms === "number" ? `${t.sent_age_ms.toFixed(0)} ms` : "–");
  // Capture to wheels exists only while the model steers; otherwise it would repeat the frame age.
  const modelSteers = auto && !takeover && typeof t.latency_ms === "number";
  setText("r-latency", modelSteers ? `${t.latency_ms.toFixed(0)} ms` : "autonomous only");
  $("r-latency").classList.toggle("off", !modelSteers);
  setText("r-model", t.model || "none");
  const pwm = t.pwm || {};
  setText("r-pwm", up && typeof pwm.steering_us === "number"
    ? `steering ${pwm.steering_us.toFixed(0)} µs · throttle ${pwm.throttle_us.toFixed(0)} µs` : "–");
  $("legend-pred").hidden = typeof t.predicted !== "number";

  noModel(up, t);
  mqtt(up ? t.mqtt : null);
  autonomy(up, t);
  laps(up, t);

  const thr = typeof t.throttle === "number" ? t.throttle : 0;
  const lim = auto ? Number(t.autopilot_throttle ?? 0) : limit();
  gauge(thr, lim, auto, up);

  const at = $("auto-throttle");
  if (document.activeElement !== at && typeof t.autopilot_throttle === "number" && !at.matches(":active")) {
    at.value = t.autopilot_throttle;
  }
  setText("auto-throttle-out", Number(at.value).toFixed(2));
}

// Beside the Autonomous button: why it would be refused, and where to fix that.
function noModel(up, t) {
  const node = $("no-model");
  const show = up && !t.model;
  node.hidden = !show;
  if (!show) return;
  const key = car.sim ? "sim" : "car";
  if (node.dataset.key === key) return;
  node.dataset.key = key;
  const link = el("a", { href: "#models-panel", text: "Models" });
  node.replaceChildren(
    car.sim
      ? "No model is active, so Autonomous is refused. Activate one in "
      : "No model is active. A real car starts without one, so a model trained in the simulator never drives it by surprise. Activate one in ",
    link,
    ".",
  );
}

function mqtt(link) {
  const node = $("mqtt");
  node.hidden = !link;
  if (!link) return;
  const kinds = { connected: ["up", "connected"], connecting: ["wait", "connecting…"], down: ["down", "down"] };
  const [kind, state] = kinds[link.state] || ["wait", String(link.state)];
  const detail = link.broker ? ` · ${link.broker}` : "";
  node.className = `pill pill-${kind}`;
  node.title = `the car's link to its MQTT broker: ${state}${detail}`;
  if (node.textContent === `MQTT ${state}${detail}`) return;
  // On a phone only "MQTT" and the colour fit: the state and broker are in the title.
  node.replaceChildren("MQTT", el("span", { class: "state", text: ` ${state}` }), detail ? el("span", { class: "detail", text: detail }) : "");
}

// The autonomy figures, large while the model drives, then the last session's summary.
function autonomy(up, t) {
  const card = $("auto-card");
  const live = up && t.mode === "autonomous" && typeof t.autonomy === "number";
  const last = up && !live ? t.last_session : null;
  card.hidden = !live && !last;
  if (card.hidden) return;
  const s = live ? t : last;
  const state = live ? (t.takeover ? "takeover" : "live") : "last";
  card.dataset.state = state;
  const badge = $("auto-state");
  badge.className = `badge badge-${state}`;
  setText("auto-state", { takeover: "you steer", live: "model steers", last: "last session" }[state]);
  const value = Math.max(0, Math.min(100, s.autonomy ?? 0));
  const ring = $("auto-ring");
  ring.style.setProperty("--p", String(value));
  ring.dataset.level = value >= 90 ? "high" : value >= 60 ? "mid" : "low";
  ring.setAttribute("aria-valuenow", String(Math.round(value)));
  setText("auto-pct", pct(s.autonomy));
  setText("auto-interventions", String(s.interventions ?? 0));
  setText("auto-interventions-label", (s.interventions ?? 0) === 1 ? "intervention" : "interventions");
  setText("auto-time", duration(s.autonomous_s));
  setText("auto-summary", live
    ? "Each takeover is one intervention: it costs 6 s."
    : `Ended ${clock(s.end)}: ${duration(s.autonomous_s)} autonomous, ${plural(s.interventions ?? 0, "intervention")}, autonomy ${pct(s.autonomy)}.`);
}

// Laps: timed from the start line in the simulator, marked with L on a real car.
function laps(up, t) {
  const card = $("lap-card");
  card.hidden = !up;
  if (!up) return;
  const lap = t.lap && typeof t.lap === "object" ? t.lap : null; // {count, current_s, last_s, best_s[, wrong_way]}
  const count = lap?.count ?? 0;
  setText("lap-count", lap ? `${plural(count, "lap")} done` : "");
  setText("lap-current-label", `Lap ${count + 1}`);
  const running = typeof lap?.current_s === "number";
  lapValue(running ? lapTime(lap.current_s) : "not started", !running);
  const wrong = lap?.wrong_way === true; // the simulator's warning: a real car cannot tell
  $("lap-wrong-way").hidden = !wrong;
  let times;
  if (lap && typeof lap.best_s === "number") times = `Best ${lapTime(lap.best_s)} · last ${lapTime(lap.last_s)}`;
  else if (car.sim) times = lap?.current_s != null ? "The clock stops when the car crosses the start line." : "The clock starts when the car crosses the start line.";
  else times = lap ? "Press L again when the car crosses your line." : "Press L each time the car crosses your start line: the first press starts the clock.";
  setText("lap-times", times);
}

function lapValue(text, quiet) {
  setText("lap-current", text);
  $("lap-current").classList.toggle("quiet", quiet);
}

let shownGauge = "";
function gauge(thr, lim, auto, up) {
  const key = `${thr}|${lim}|${auto}|${up}`;
  if (key === shownGauge) return; // style writes cost a layout: only when something moved
  shownGauge = key;
  const fill = $("gauge-fill");
  fill.style.height = `${Math.abs(thr) * 50}%`;
  fill.style.bottom = thr >= 0 ? "50%" : `${50 - Math.abs(thr) * 50}%`;
  fill.dataset.dir = thr >= 0 ? "fwd" : "rev";
  $("throttle-meter").setAttribute("aria-valuenow", thr.toFixed(2));
  setText("throttle-meter", up ? fmt(thr) : "–");
  $("gauge-limit-f").style.bottom = `${50 + lim * 50}%`;
  $("gauge-limit-r").style.bottom = `${50 - (auto ? 0 : lim) * 50}%`;
}

setInterval(() => {
  const fps = view.fps();
  setText("r-view-fps", car.connected ? `${fps} fps` : "–");
  setText("hud-fps", car.connected ? `${fps} fps` : "– fps");
}, 500);

// -- toasts --

function toast(text, kind = "info") {
  const box = $("toasts");
  const last = box.lastElementChild;
  if (last && last.dataset.text === text) {
    last.dataset.count = String(Number(last.dataset.count || 1) + 1);
    return;
  }
  const node = el("div", { class: `toast toast-${kind}`, "data-text": text, text });
  if (kind === "error" || kind === "warn") node.setAttribute("role", "alert");
  box.append(node);
  while (box.children.length > 4) box.firstElementChild.remove();
  placeToasts();
  setTimeout(() => {
    node.remove();
    placeToasts();
  }, kind === "error" ? 8000 : 5000);
}

// Toasts never cover the joystick or Stop (a phone shows both with the view, and a thumb
// needs to see them): they go to the bottom, or else the top, on the side that stays clear;
// where nothing is clear they shrink to the newest message on one line. The view may be
// covered for a moment; the controls never.
const TOAST_SPOTS = ["bottom right", "bottom left", "top right", "top left"];

function placeToasts() {
  const box = $("toasts");
  if (!box.children.length) return;
  const keep = ["joystick", "stop"].map((id) => $(id).getBoundingClientRect()).filter((r) => r.width && r.height);
  const bar = document.querySelector(".bar").getBoundingClientRect();
  box.style.setProperty("--toast-top", `${Math.max(0, bar.bottom) + 8}px`);
  const overlap = (a, b) => Math.max(0, Math.min(a.right, b.right) - Math.max(a.left, b.left)) * Math.max(0, Math.min(a.bottom, b.bottom) - Math.max(a.top, b.top));
  const cost = () => {
    const r = box.getBoundingClientRect();
    return keep.reduce((sum, k) => sum + overlap(r, k), 0);
  };
  let best = null;
  for (const compact of [false, true]) {
    box.classList.toggle("compact", compact);
    for (const spot of TOAST_SPOTS) {
      box.dataset.spot = spot;
      const c = cost();
      if (c === 0) return;
      if (!best || c < best.c) best = { c, spot, compact };
    }
  }
  box.classList.toggle("compact", best.compact);
  box.dataset.spot = best.spot;
}

let placing = false;
const placeSoon = () => {
  if (placing) return;
  placing = true;
  requestAnimationFrame(() => {
    placing = false;
    placeToasts();
  });
};
addEventListener("scroll", placeSoon, { passive: true });
addEventListener("resize", placeSoon);

// A page that was touched is on a touch screen, whatever the browser reports: no keyboard help.
addEventListener("pointerdown", (e) => {
  if (e.pointerType === "touch" && !document.body.dataset.touch) {
    document.body.dataset.touch = "1";
    placeSoon();
  }
}, { passive: true });

// -- the controls --

$("stop").addEventListener("click", stop);
$("mode-manual").addEventListener("click", () => setMode("manual"));
$("mode-auto").addEventListener("click", () => setMode("autonomous"));
$("record").addEventListener("click", toggleRecord);
$("control").addEventListener("click", () => (want && car.control === "you" ? release() : claim()));
$("sim-reset").addEventListener("click", () => {
  if (claim()) send({ type: "reset" }); // the map's trail breaks where the car jumps back
});

const limitInput = $("limit");
const savedLimit = Number(localStorage.getItem("rolle.limit"));
if (savedLimit > 0 && savedLimit <= 1) limitInput.value = savedLimit;
const showLimit = () => {
  setText("limit-out", Number(limitInput.value).toFixed(2));
  localStorage.setItem("rolle.limit", limitInput.value);
  render();
};
limitInput.addEventListener("input", showLimit);
showLimit();

$("auto-throttle").addEventListener("input", (e) => {
  setText("auto-throttle-out", Number(e.target.value).toFixed(2));
  if (claim()) send({ type: "autopilot", throttle: Number(e.target.value) });
});

const typing = (t) => t instanceof HTMLElement && (t.isContentEditable || t.matches("textarea, input:not([type=range]):not([type=checkbox]):not([type=file]):not([type=radio])"));
const formField = (t) => t instanceof HTMLElement && t.matches("input, select, textarea");

addEventListener("keydown", (e) => {
  if (typing(e.target) || e.ctrlKey || e.metaKey || e.altKey) return;
  if (e.code === "Space") {
    e.preventDefault(); // Space is Stop, never a click on the focused button
    if (!e.repeat) stop();
    return;
  }
  if (e.code === "KeyL") {
    if (!e.repeat) markLap();
    return;
  }
  if (e.code in DRIVE_KEYS) {
    if (formField(e.target)) return; // arrows move a slider the keyboard focused
    e.preventDefault();
    if (e.repeat) return;
    if (claim()) keyboard.press(e.code);
  }
});
addEventListener("keyup", (e) => {
  if (e.code === "Space" && !typing(e.target)) e.preventDefault();
  if (keyboard.release(e.code)) sendNow();
});
// Key-ups are lost while the window has no focus: let go of everything instead.
addEventListener("blur", () => keyboard.releaseAll());
document.addEventListener("visibilitychange", () => {
  if (document.hidden && want) {
    send({ type: "stop" });
    release();
  }
});
// A control used with the pointer gives the focus back, so the keys drive again.
document.addEventListener("click", (e) => {
  const b = e.target.closest?.("button, a.button");
  if (b && e.detail > 0) b.blur();
});
for (const r of document.querySelectorAll("input[type=range]")) r.addEventListener("pointerup", () => r.blur());

setInterval(tick, TICK_MS);
render();
connect();
