// The calibration panel: the page's counterpart of `rolle calibrate`. Edits go to the
// car as `calibrate` messages and are applied to the wheels at once; Save writes them
// into the config. It moves hardware, so it is locked until asked for, and the throttle
// needs a second confirmation.

import { api, confirmDialog } from "./panels.js";

// A pulse width changes only when it is typed: a number field's own steps (↑/↓, Page Up and
// Page Down, the mouse wheel over a focused field, the spin buttons, hidden in style.css)
// would move the servo, or the motor, by a key pressed for something else, and Save
// would write it. The keys do nothing here, as docs/page.md says.
const STEP_KEYS = new Set(["ArrowUp", "ArrowDown", "PageUp", "PageDown"]);

function typedOnly(input) {
  input.addEventListener("keydown", (e) => {
    if (STEP_KEYS.has(e.key)) e.preventDefault();
  });
  input.addEventListener("wheel", (e) => {
    if (document.activeElement === input) e.preventDefault();
  }, { passive: false });
}

export class CalibrationPanel {
  constructor({ send, claim, toast }) {
    Object.assign(this, { send, claim, toast });
    this.form = document.getElementById("cal-form");
    this.unlockButton = document.getElementById("cal-unlock");
    this.throttleSet = document.getElementById("cal-throttle");
    this.throttleUnlock = document.getElementById("cal-throttle-unlock");
    this.msg = document.getElementById("cal-msg");
    this.inputs = [...this.form.querySelectorAll("input[data-key]")];
    this.unlocked = false;
    this.throttleOn = false;
    this.preview = 0; // where the wheels point while calibrating: -1, 0, 1
    this.hold = 0; // the motor test while a Hold button is pressed
    this.timer = null;
    this.poll = null;
    this.lockThrottle(true);

    this.unlockButton.addEventListener("click", () => this.unlock());
    this.throttleUnlock.addEventListener("click", () => this.unlockThrottle());
    document.getElementById("cal-lock").addEventListener("click", () => this.lock());
    document.getElementById("cal-save").addEventListener("click", () => this.apply(true));
    this.form.addEventListener("submit", (e) => e.preventDefault());
    for (const b of this.form.querySelectorAll("[data-preview]")) {
      b.addEventListener("click", () => this.point(Number(b.dataset.preview)));
    }
    for (const input of this.inputs) {
      if (input.type === "number") typedOnly(input);
      input.addEventListener("input", () => this.changed(input));
      input.addEventListener("change", () => this.changed(input));
      input.addEventListener("focus", () => {
        if (input.dataset.previewAt !== undefined) this.point(Number(input.dataset.previewAt));
      });
    }
    for (const b of this.form.querySelectorAll("[data-hold]")) {
      const on = (e) => { this.hold = Number(b.dataset.hold); b.setPointerCapture?.(e.pointerId); };
      const off = () => { this.hold = 0; };
      b.addEventListener("pointerdown", on);
      b.addEventListener("pointerup", off);
      b.addEventListener("pointercancel", off);
      b.addEventListener("lostpointercapture", off);
    }
  }

  // What the wheels should do while calibrating; null when the panel is locked.
  get override() {
    if (!this.unlocked) return null;
    return { steering: this.preview, throttle: this.throttleOn ? this.hold : 0 };
  }

  async unlock() {
    const ok = await confirmDialog(
      "Calibrate the steering?",
      "The page will move the steering servo as you edit. Put the car on a stand, wheels off the ground, and keep clear of the wheels.",
      "Unlock steering",
    );
    if (!ok) return;
    try {
      this.fill(await api("/api/calibration"));
    } catch (err) {
      this.toast(`Calibration is not available: ${err.message}`, "error");
      return;
    }
    this.claim();
    this.unlocked = true;
    this.form.hidden = false;
    this.unlockButton.hidden = true;
    this.point(0);
    this.say("Unlocked: edit a value and watch the wheels. Nothing is saved until you press Save.");
    this.poll = setInterval(() => this.pulses(), 400);
  }

  async unlockThrottle() {
    const ok = await confirmDialog(
      "Calibrate the throttle?",
      "The motor can spin while you edit the throttle. Lift the drive wheels off the ground and keep hands and cables clear.",
      "Unlock throttle",
    );
    if (!ok) return;
    this.throttleOn = true;
    this.lockThrottle(false);
  }

  lock() {
    this.unlocked = false;
    this.throttleOn = false;
    this.hold = 0;
    this.form.hidden = true;
    this.unlockButton.hidden = false;
    this.lockThrottle(true);
    clearInterval(this.poll);
    this.say("");
  }

  // The throttle's fields stay disabled until the second confirmation.
  lockThrottle(locked) {
    for (const node of this.throttleSet.querySelectorAll("input, button[data-hold]")) node.disabled = locked;
    this.throttleSet.classList.toggle("locked", locked);
    this.throttleUnlock.hidden = !locked;
  }

  point(value) {
    this.preview = value;
    for (const b of this.form.querySelectorAll("[data-preview]")) {
      b.setAttribute("aria-pressed", String(Number(b.dataset.preview) === value));
    }
  }

  changed(input) {
    if (input.dataset.previewAt !== undefined) this.point(Number(input.dataset.previewAt));
    clearTimeout(this.timer);
    const v = input.validity;
    const bad = v.badInput || v.rangeUnderflow || v.rangeOverflow;
    input.setAttribute("aria-invalid", String(bad));
    if (bad) {
      // Not sent: the car would refuse it. Said here, next to the values, until it is fixed.
      const label = input.labels?.[0]?.textContent || input.dataset.key;
      this.say(`${label} must be a number from ${input.min} to ${input.max}`, "error");
      return;
    }
    if (this.failed === input) this.say("");
    this.timer = setTimeout(() => this.apply(false, input.dataset.group), 120);
  }

  values(group) {
    const out = {};
    for (const input of this.inputs) {
      if (input.dataset.group !== group) continue;
      if (input.type === "checkbox") out[input.dataset.key] = input.checked;
      else if (input.value !== "" && Number.isFinite(Number(input.value))) out[input.dataset.key] = Number(input.value);
    }
    return out;
  }

  apply(save, group = null) {
    if (!this.unlocked) return;
    const msg = { type: "calibrate", save };
    if (group !== "throttle") msg.steering = this.values("steering");
    if (this.throttleOn && group !== "steering") {
      msg.throttle = this.values("throttle");
      msg.confirm_throttle = true;
    }
    if (!this.send(msg)) this.say("Not connected: nothing was changed.", "error");
  }

  // The car's answer to a calibrate message: the values now in force, all of them valid,
  // so an earlier refusal no longer holds.
  answer(msg) {
    this.fill(msg);
    if (msg.saved_to) this.say(`Saved to ${msg.saved_to}`, "ok");
    else if (this.msg.classList.contains("msg-error")) this.say("");
  }

  // A `calibrating` refusal: shown in the panel (true), or left to the caller when locked.
  refused(text) {
    if (!this.unlocked) return false;
    this.say(text, "error");
    return true;
  }

  fill(cal) {
    for (const input of this.inputs) {
      const v = cal?.[input.dataset.group]?.[input.dataset.key];
      if (v === undefined || input === document.activeElement) continue;
      if (input.type === "checkbox") input.checked = !!v;
      else input.value = String(v);
    }
  }

  async pulses() {
    try {
      const st = await api("/api/status");
      document.getElementById("cal-pwm-s").textContent = st.pwm?.steering_us ?? "–";
      document.getElementById("cal-pwm-t").textContent = st.pwm?.throttle_us ?? "–";
    } catch {
      // The connection banner already says the car is unreachable.
    }
  }

  say(text, kind = "ok") {
    this.msg.textContent = text;
    this.msg.className = `msg msg-${kind}`;
    this.msg.setAttribute("role", kind === "error" ? "alert" : "status");
    this.failed = kind === "error" ? document.activeElement : null;
  }
}
