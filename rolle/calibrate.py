"""`rolle calibrate`: find the car's pulse widths from a terminal, and write them to the config.

Line-based, so it works over SSH and from a script: `+`/`-` step 10 us,
`++`/`--` step 50 us, a number jumps to that pulse, Enter repeats the last step,
`ok` keeps the value, `q` quits without saving. Steering first (centre, full
left, full right, inside the servo's safe range), then the throttle (neutral,
a gentle forward limit, a gentle reverse limit); each throttle stage asks for
confirmation first, and a throttle left off neutral with no input returns to
neutral by itself.

Whatever ends the program (done, `q`, end of input, Ctrl-C, SIGHUP when the SSH
link drops, SIGTERM, an I2C error), the last thing written is neutral throttle.
With `hw.backend = "sim"` it calibrates the simulator's fake bus, says so, and
prints the fake chip's registers at exit: that is how the tests drive it.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from rolle import config as config_mod
from rolle import configfile, configsearch, hardware
from rolle.config import Config, ThrottleConfig
from rolle.errors import UserError
from rolle.hw.actuators import Outputs
from rolle.hw.bus import Bus
from rolle.hw.fakebus import FakeBus, pulse_us
from rolle.hw.pca9685 import PCA9685

STEP_US = 10.0
BIG_STEP_US = 50.0
STEERING_SAFE_US = (900.0, 2100.0)  # RC servos: 1000..2000 us nominal, a little beyond at most
THROTTLE_WINDOW_US = 400.0  # "gentle" limits: never searched further than this from neutral
MIN_SPAN_US = 20.0
HOLD_S = 8.0  # a throttle off neutral and no input for this long: back to neutral

HELP = (
    "  +  -    step 10 us      ++  --   step 50 us      Enter  repeat the last step\n"
    "  NUMBER  go to that pulse (us)   ok  keep this value   q  quit without saving"
)


class Quit(Exception):
    """The user typed q."""


class Hangup(KeyboardInterrupt):
    """SIGHUP or SIGTERM: handled like Ctrl-C, so the same `finally` leaves the car safe."""


# -- the terminal --


class Console:
    """Prompts and answers, one line each. `ask` can time out (returns None) on a real fd."""

    def __init__(self, stdin: TextIO = sys.stdin, stdout: TextIO = sys.stdout) -> None:
        self.inp, self.out = stdin, stdout
        self._buf = b""

    def say(self, text: str = "") -> None:
        try:
            self.out.write(text + "\n")
            self.out.flush()
        except (OSError, ValueError):
            pass  # the terminal is gone (SSH dropped): keep going to the safe stop

    def ask(self, prompt: str, timeout: float | None = None) -> str | None:
        try:
            self.out.write(prompt)
            self.out.flush()
        except (OSError, ValueError):
            pass
        line = self._readline(timeout)
        return None if line is None else line.strip()

    def _fd(self) -> int | None:
        try:
            return self.inp.fileno()
        except (AttributeError, OSError, ValueError):
            return None

    def _readline(self, timeout: float | None) -> str | None:
        fd = self._fd()
        if fd is None:
            line = self.inp.readline()
            if not line:
                raise EOFError
            return line
        deadline = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._buf:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            ready, _, _ = select.select([fd], [], [], remaining)
            if not ready:
                return None
            chunk = os.read(fd, 1024)
            if not chunk:
                if self._buf:
                    line, self._buf = self._buf, b""
                    return line.decode(errors="replace")
                raise EOFError
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode(errors="replace")


def confirm(console: Console, question: str) -> bool:
    answer = console.ask(f"{question} [y/N] ")
    return (answer or "").lower() in ("y", "yes")


# -- the car, as raw pulses --


class RawChannel:
    """One of the rig's channels as `Outputs` sees it: `neutral()` writes its safe pulse."""

    def __init__(self, write: Callable[[float], None], safe_us: Callable[[], float]) -> None:
        self.write, self.safe_us = write, safe_us

    def neutral(self) -> None:
        self.write(self.safe_us())


class Rig:
    """Writes raw pulse widths to the two channels and prints each one."""

    def __init__(self, pwm: PCA9685, cfg: Config, console: Console) -> None:
        self.pwm, self.console = pwm, console
        self.steer_ch, self.throttle_ch = cfg.steering.channel, cfg.throttle.channel
        self.neutral_us = cfg.throttle.neutral_us  # the neutral the ESC is armed at
        self.center_us = cfg.steering.center_us
        self.throttle_us = self.neutral_us
        # Neutral is the one the ESC was armed at, and the centre the one found so far.
        self.outputs = Outputs(
            pwm,
            steering=RawChannel(self.steer, lambda: self.center_us),
            throttle=RawChannel(self.throttle, lambda: self.neutral_us),
        )

    def steer(self, us: float) -> None:
        self.pwm.set_pulse_us(self.steer_ch, us)
        self.console.say(f"  steering ch {self.steer_ch} -> {us:.0f} us")

    def throttle(self, us: float) -> None:
        self.pwm.set_pulse_us(self.throttle_ch, us)
        self.throttle_us = us
        note = " (neutral)" if us == self.neutral_us else ""
        self.console.say(f"  throttle ch {self.throttle_ch} -> {us:.0f} us{note}")

    def neutral(self) -> None:
        self.throttle(self.neutral_us)

    def safe_stop(self) -> bool:
        """Neutral throttle, then straight wheels, tried SAFE_ATTEMPTS times. False if it failed."""

        def failed(attempt: int, exc: OSError) -> None:
            self.console.say(f"  could not write neutral (try {attempt}): {exc}")

        try:
            self.outputs.write_neutral(on_error=failed)
        except OSError:
            self.console.say("  NEUTRAL FAILED: switch the ESC off now")
            return False
        return True


def neutral_window(t: ThrottleConfig) -> tuple[float, float]:
    """Where the neutral stage may step: the config's safe window, or any pulse with the override."""
    if t.neutral_override:
        return config_mod.PULSE_MIN_US, config_mod.PULSE_MAX_US
    return t.neutral_min_us, t.neutral_max_us


# -- one value, stepped until the user keeps it --


@dataclass
class Stage:
    label: str
    start: float
    lo: float
    hi: float
    throttle: bool = False  # writes the throttle channel: held values time out to neutral
    can_skip: bool = False
    limit_note: str = ""  # why the limits are where they are, said when a step hits one


class Dialog:
    """The questions of `rolle calibrate`, one stage at a time, and the pulses they find."""

    def __init__(self, cfg: Config, rig: Rig, console: Console, hold_s: float = HOLD_S) -> None:
        self.cfg, self.rig, self.console, self.hold_s = cfg, rig, console, hold_s

    def adjust(self, stage: Stage) -> float | None:
        """Steps one pulse until `ok`; returns it, or None for `skip`."""
        write = self.rig.throttle if stage.throttle else self.rig.steer
        value = min(stage.hi, max(stage.lo, stage.start))
        write(value)
        last = ""
        paused = False  # the hold timed out: the throttle sits at neutral until the next command
        while True:
            off_neutral = stage.throttle and not paused and value != self.rig.neutral_us
            answer = self.console.ask(
                f"{stage.label} {value:.0f} us> ", timeout=self.hold_s if off_neutral else None
            )
            if answer is None:
                self.rig.neutral()
                paused = True
                self.console.say(
                    f"  no input for {self.hold_s:g} s: throttle back to neutral; "
                    f"press Enter to go back to {value:.0f} us"
                )
                continue
            cmd = answer.lower()
            if cmd in ("ok", "y", "yes"):
                return value
            if cmd in ("q", "quit", "exit"):
                raise Quit
            if cmd in ("?", "h", "help"):
                self.console.say(HELP)
                continue
            if cmd == "skip" and stage.can_skip:
                return None
            if cmd == "n" and stage.throttle:
                self.rig.neutral()
                paused = True
                continue
            if cmd == "" and paused:  # Enter after the hold timed out: back to the value
                paused = False
                write(value)
                continue
            if cmd == "":
                cmd = last
            steps = {"+": STEP_US, "-": -STEP_US, "++": BIG_STEP_US, "--": -BIG_STEP_US}
            if cmd in steps:
                new = value + steps[cmd]
                last = cmd
            elif cmd == "":
                continue
            else:
                try:
                    new = float(cmd)
                except ValueError:
                    self.console.say(f"  {answer!r}? type + - ++ -- a pulse in us, ok, or q")
                    continue
                if not math.isfinite(new):  # "nan", "inf": no pulse width
                    self.console.say(f"  {answer!r} is not a pulse width: type a number of us")
                    continue
            if not stage.lo <= new <= stage.hi:
                new = min(stage.hi, max(stage.lo, new))
                self.console.say(
                    f"  stopped at the limit of this step, {new:.0f} us{stage.limit_note}"
                )
            value = new
            paused = False
            write(value)

    # -- the stages --

    def arm(self) -> None:
        t = self.cfg.throttle
        self.rig.pwm.init()
        self.rig.outputs.write_neutral(1)  # before anything else: the ESC must see neutral first
        self.console.say(
            f"Arming the ESC: neutral {t.neutral_us:.0f} us for {t.arm_seconds:g} s. If it beeps an "
            "error, switch it off and on again now: neutral stays on."
        )
        time.sleep(t.arm_seconds)

    def steering(self) -> dict:
        s = self.cfg.steering
        lo, hi = STEERING_SAFE_US
        self.console.say("\nSteering 1/3: step until the front wheels point straight ahead.")
        self.console.say(HELP)
        center = self.adjust(Stage("centre", s.center_us, lo, hi))
        self.rig.center_us = center
        while True:
            self.console.say(
                "\nSteering 2/3: step until the wheels are at full LEFT lock. Stop where they stop "
                "turning: a servo pushing against its stop buzzes and gets hot."
            )
            left = self.adjust(Stage("full left", s.left_us, lo, hi))
            self.rig.steer(center)
            self.console.say("\nSteering 3/3: now full RIGHT lock, the same way.")
            right = self.adjust(Stage("full right", s.right_us, lo, hi))
            self.rig.steer(center)
            if (left - center) * (right - center) < 0 and min(
                abs(left - center), abs(right - center)
            ) >= MIN_SPAN_US:
                return {"left_us": left, "center_us": center, "right_us": right, "invert": False}
            self.console.say(
                f"  left {left:.0f} us and right {right:.0f} us must lie on opposite sides of the "
                f"centre {center:.0f} us, at least {MIN_SPAN_US:g} us from it: once more"
            )

    def throttle(self) -> dict | None:
        t = self.cfg.throttle
        self.console.say(
            "\nThrottle: the next steps move the throttle off neutral, so the motor may spin.\n"
            "Put the car on a stand with the driven wheels off the ground and keep your hands clear."
        )
        if not confirm(self.console, "Wheels off the ground, continue with the throttle?"):
            return None
        self.console.say(
            "\nThrottle 1/3: step until the motor is still and the ESC shows neutral (most ESCs: "
            "1500 us, a steady light). n writes the armed neutral."
        )
        lo, hi = neutral_window(t)
        note = (
            ""
            if t.neutral_override
            else f": the safe neutral window is {lo:.0f}..{hi:.0f} us "
            "(throttle.neutral_override = true in the config allows more)"
        )
        neutral = self.adjust(
            Stage("neutral", t.neutral_us, lo, hi, throttle=True, limit_note=note)
        )
        self.rig.neutral_us = neutral
        self.rig.neutral()
        self.console.say(f"  holding the new neutral {t.arm_seconds:g} s so the ESC arms at it")
        time.sleep(t.arm_seconds)

        lo, hi = neutral - THROTTLE_WINDOW_US, neutral + THROTTLE_WINDOW_US
        while True:
            if not confirm(
                self.console, "\nThrottle 2/3, forward: the wheels WILL turn. Continue?"
            ):
                return None
            self.console.say(
                "Step away from neutral (+ on most ESCs) until the wheels turn FORWARD at the fastest "
                "speed you want at full throttle. Gentle is right: the paper's car drove slowly. "
                "If they turn backwards, step the other way."
            )
            forward = self.adjust(Stage("forward", neutral, lo, hi, throttle=True))
            self.rig.neutral()
            if abs(forward - neutral) >= MIN_SPAN_US:
                break
            self.console.say(f"  forward must be at least {MIN_SPAN_US:g} us from neutral")

        sign = 1.0 if forward > neutral else -1.0
        rlo, rhi = sorted((neutral, neutral - sign * THROTTLE_WINDOW_US))
        while True:
            if not confirm(
                self.console, "\nThrottle 3/3, reverse: the wheels WILL turn. Continue?"
            ):
                return None
            self.console.say(
                "Step the other way until the wheels turn BACKWARDS gently. Many ESCs brake on the "
                "first reverse pulse: if the wheels only stop, type n (neutral), then step again. "
                "No reverse on your ESC? type skip."
            )
            reverse = self.adjust(Stage("reverse", neutral, rlo, rhi, throttle=True, can_skip=True))
            self.rig.neutral()
            if reverse is None:
                mirrored = neutral - (forward - neutral)
                return {
                    "reverse_us": mirrored,
                    "neutral_us": neutral,
                    "forward_us": forward,
                    "invert": False,
                    "max_forward": 1.0,
                    "max_reverse": 0.0,
                }
            if abs(reverse - neutral) >= MIN_SPAN_US:
                return {
                    "reverse_us": reverse,
                    "neutral_us": neutral,
                    "forward_us": forward,
                    "invert": False,
                    "max_forward": 1.0,
                    "max_reverse": 1.0,
                }
            self.console.say(f"  reverse must be at least {MIN_SPAN_US:g} us from neutral")


# -- writing the config: rolle.configfile keeps the user's comments and layout --


def write_calibration(path: Path, updates: dict[str, dict]) -> Config:
    """Writes the values into the file (a backup beside it), validated before it replaces it."""
    configfile.update(path, updates)
    return config_mod.load(path)


# -- the command --


class _NoCamera:
    """Calibration needs no camera; `build` is given this so it opens none."""

    width, height, fps = 0, 0, 0.0

    def open(self) -> None:
        pass

    def read(self):  # pragma: no cover - never called
        raise RuntimeError("calibration has no camera")

    def close(self) -> None:
        pass


def default_open_bus(cfg: Config) -> Bus:
    return hardware.open_bus(cfg)


@contextlib.contextmanager
def _hangup_is_interrupt():
    """SIGHUP (the SSH link dropped) and SIGTERM unwind like Ctrl-C, through every `finally`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Hangup(signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGHUP, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _shown(v) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v).lower()


def _summary(console: Console, cfg: Config, updates: dict[str, dict]) -> None:
    console.say("\nNew calibration:")
    for section, values in updates.items():
        for key, value in values.items():
            old = getattr(getattr(cfg, section), key)
            mark = "" if old == value else f"   (was {_shown(old)})"
            console.say(f"  {section}.{key} = {_shown(value)}{mark}")


def run_calibrate(
    config_path: str | os.PathLike | None,
    *,
    console: Console | None = None,
    open_bus=default_open_bus,
    hold_s: float = HOLD_S,
    port_in_use=None,
) -> int:
    console = console or Console()
    if config_path is None and Path(configsearch.NAME).is_file():
        config_path = configsearch.NAME  # ./rolle.toml, the default of old
    elif config_path is None:  # else the file `rolle serve` reads (rolle.configsearch)
        found = configsearch.find(None)
        if found.path is None:
            raise UserError(
                "no config file to calibrate: start from the example (deploy/rolle-pi.toml in "
                f"RollE's source), save it as {found.save_to} or pass it with --config"
            )
        config_path = found.path
    path = Path(config_path)
    if not path.is_file():
        raise UserError(
            f"{path} does not exist: start from the example (deploy/rolle-pi.toml in RollE's source) "
            "and pass it with --config"
        )
    cfg = config_mod.load(path)
    if cfg.hw.backend == "pi":
        from rolle.doctor import default_port_in_use

        if (port_in_use or default_port_in_use)(cfg.server.host, cfg.server.port):
            raise UserError(
                f"port {cfg.server.port} is in use: the rolle service is probably driving the "
                "PCA9685; stop it first: sudo systemctl stop rolle"
            )
    else:
        console.say(
            'hw.backend = "sim": calibrating the simulator\'s fake bus, not a real car; every '
            "pulse is printed"
        )
    hw = hardware.build(cfg, bus=open_bus(cfg), camera=_NoCamera())
    rig = Rig(hw.pwm, cfg, console)
    session = Dialog(cfg, rig, console, hold_s)
    updates: dict[str, dict] = {}
    try:
        with _hangup_is_interrupt():
            try:
                session.arm()
                updates["steering"] = session.steering()
                throttle = session.throttle()
                if throttle is not None:
                    updates["throttle"] = throttle
                else:
                    console.say("  throttle left as it was")
                rig.safe_stop()
                _summary(console, cfg, updates)
                if not confirm(console, f"Write these to {path}?"):
                    console.say("nothing saved")
                    return 1
                write_calibration(path, updates)
                console.say(
                    f"saved to {path} (the old file is {path.name}.bak); restart the daemon to use "
                    "it: sudo systemctl restart rolle"
                )
                return 0
            except Quit:
                console.say("quit: nothing saved")
                return 1
            except EOFError:
                console.say("\ninput closed: nothing saved")
                return 1
            except KeyboardInterrupt:
                console.say("\ninterrupted: nothing saved")
                raise
            except OSError as exc:
                raise UserError(
                    f"I2C error during calibration ({exc}): nothing saved; check the wiring and "
                    "run rolle doctor"
                ) from None
            finally:
                stopped = rig.safe_stop()  # the last writes on every path, Ctrl-C included
                if isinstance(hw.bus, FakeBus):
                    a = cfg.hw.pca9685_address
                    console.say(
                        f"fake bus at exit: steering ch {rig.steer_ch} = "
                        f"{pulse_us(hw.bus, rig.steer_ch, a):.0f} us, throttle ch {rig.throttle_ch} = "
                        f"{pulse_us(hw.bus, rig.throttle_ch, a):.0f} us"
                    )
                if not stopped:
                    console.say("the throttle may not be at neutral: switch the ESC off")
    finally:
        hw.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        metavar="FILE",
        help='the car\'s config (hw.backend = "pi"); the pulse widths found are written '
        "into it, the old file kept as FILE.bak (default: ./rolle.toml, else the file "
        "rolle serve reads: $ROLLE_CONFIG, then ~/.config/rolle/rolle.toml)",
    )


def calibrate_command(args) -> int:
    return run_calibrate(args.config)
