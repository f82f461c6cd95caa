"""`rolle calibrate` driven end to end against FakeBus: from a script in-process (so the
chip's registers can be read), and through a real terminal with pexpect (so Ctrl-C
and a dropped SSH link are the real signals). Whatever happens, the last throttle
pulse on the chip is neutral.
"""

from __future__ import annotations

import errno
import signal
import sys
import textwrap
import tomllib
from pathlib import Path

import pexpect
import pytest
import smbus2
from helpers import TICK

from rolle import config, configfile
from rolle.calibrate import Console, run_calibrate
from rolle.errors import UserError
from rolle.hw import pca9685 as chip
from rolle.hw.fakebus import FakeBus, channel_writes, pulse_us

CONFIG = textwrap.dedent(
    """\
    # my car, calibrated by hand once
    [hw]
    backend = "sim"  # no car on the bench yet

    [steering]
    channel = 0
    left_us = 1200.0   # the old left
    center_us = 1500.0

    [throttle]
    arm_seconds = 0.05

    [server]
    port = 0
    """
)

# A whole session: centre 1520, left 1100 (then back 50), right 1900, neutral 1510,
# forward 1610, reverse 1410.
SESSION = [
    "+", "", "ok",              # centre: 1500 -> 1510 -> 1520
    "1100", "++", "ok",         # left: 1100, then 1150
    "1900", "ok",               # right
    "y",                        # throttle: wheels off the ground
    "+", "ok",                  # neutral 1510
    "y", "++", "++", "ok",      # forward 1610
    "y", "--", "--", "ok",      # reverse 1410
    "y",                        # write
]  # fmt: skip
TIMEOUT = object()


class ScriptConsole:
    """Answers prompts from a list. A callable is run when its prompt comes (a fault,
    a Ctrl-C); TIMEOUT answers as if the user said nothing for the hold time."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.lines: list[str] = []
        self.timeouts: list[float | None] = []

    def say(self, text=""):
        self.lines.append(text)

    def ask(self, prompt, timeout=None):
        self.lines.append(prompt)
        self.timeouts.append(timeout)
        if not self.answers:
            raise EOFError
        answer = self.answers.pop(0)
        if callable(answer):
            return answer()
        if answer is TIMEOUT:
            assert timeout is not None, f"{prompt!r} had no hold timeout"
            return None
        return answer

    @property
    def text(self):
        return "\n".join(self.lines)


@pytest.fixture
def car(tmp_path):
    path = tmp_path / "rolle.toml"
    path.write_text(CONFIG)
    bus = FakeBus()
    return path, bus


def pulse_of(us):
    """The pulse the chip really holds for a requested one: whole ticks of 4.08 us."""
    pwm = chip.PCA9685(FakeBus(), frequency_hz=60.0)
    return pwm.ticks_for(us) * pwm.period_us / chip.TICKS


def q(us):
    return round(pulse_of(us))


def is_subsequence(wanted, seen):
    it = iter(seen)
    return all(any(x == y for y in it) for x in wanted)


def calibrate(path, bus, answers, **kw):
    console = ScriptConsole(answers)
    code = run_calibrate(path, console=console, open_bus=lambda cfg: bus, **kw)
    return code, console


def last_throttle(bus):
    return channel_writes(bus, 8)[-1]


def test_full_session_writes_the_found_pulses_and_keeps_the_users_file(car):
    path, bus = car
    code, console = calibrate(path, bus, SESSION)
    assert code == 0, console.text
    cfg = config.load(path)
    s, t = cfg.steering, cfg.throttle
    assert (s.left_us, s.center_us, s.right_us, s.invert) == (1150.0, 1520.0, 1900.0, False)
    assert (t.reverse_us, t.neutral_us, t.forward_us) == (1410.0, 1510.0, 1610.0)
    assert (t.max_forward, t.max_reverse, t.invert) == (1.0, 1.0, False)
    text = path.read_text()
    assert text.startswith("# my car, calibrated by hand once\n")
    assert "left_us = 1150.0   # the old left" in text
    assert 'backend = "sim"  # no car on the bench yet' in text
    assert "arm_seconds = 0.05" in text and "port = 0" in text
    assert Path(str(path) + ".bak").read_text() == CONFIG
    # The steps really reached the chip, in the order typed.
    typed = [1500, 1510, 1520, 1200, 1100, 1150, 1520, 1800, 1900, 1520]
    assert is_subsequence([q(us) for us in typed], [round(us) for us in channel_writes(bus, 0)])
    assert max(channel_writes(bus, 8)) == pytest.approx(1610, abs=TICK)
    assert min(channel_writes(bus, 8)) == pytest.approx(1410, abs=TICK)
    # And it ends at the new neutral and the new centre.
    assert last_throttle(bus) == pytest.approx(1510, abs=TICK)
    assert pulse_us(bus, 0) == pytest.approx(1520, abs=TICK)


def test_the_esc_sees_neutral_before_any_other_pulse_and_for_arm_seconds(car):
    path, bus = car
    path.write_text(CONFIG.replace("arm_seconds = 0.05", "arm_seconds = 0.3"))
    calibrate(path, bus, ["q"])
    blocks = [w for w in bus.log if len(w.data) == 4]
    assert blocks[0].register == chip.channel_register(8)
    assert channel_writes(bus, 8)[0] == pytest.approx(1500, abs=TICK)
    assert blocks[2].t - blocks[0].t >= 0.3  # the held neutral, then the first steering step


def test_ctrl_c_while_the_wheels_turn_forward_leaves_neutral(car):
    path, bus = car

    def ctrl_c():
        assert pulse_us(bus, 8) == pytest.approx(1560, abs=TICK)  # the motor is running
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        calibrate(path, bus, SESSION[:12] + ["++", ctrl_c])
    assert last_throttle(bus) == pytest.approx(1510, abs=TICK)
    assert path.read_text() == CONFIG
    last_two = [w.register for w in bus.log[-2:]]
    assert last_two == [chip.channel_register(8), chip.channel_register(0)]


@pytest.mark.parametrize("cut", [3, 10, 13, 17])
def test_input_ending_anywhere_leaves_neutral_and_saves_nothing(car, cut):
    path, bus = car
    code, console = calibrate(path, bus, SESSION[:cut])
    assert code == 1
    assert "nothing saved" in console.text
    assert last_throttle(bus) == pytest.approx(1500 if cut < 11 else 1510, abs=TICK)
    assert path.read_text() == CONFIG


def test_quit_during_reverse_leaves_neutral(car):
    path, bus = car
    code, _ = calibrate(path, bus, SESSION[:16] + ["--", "q"])
    assert code == 1
    assert last_throttle(bus) == pytest.approx(1510, abs=TICK)


def test_i2c_error_mid_calibration_reports_it_and_still_writes_neutral(car):
    path, bus = car

    def pull_the_cable():
        bus.fail_next(2)  # the driver's retry fails too
        return "++"

    with pytest.raises(UserError, match="I2C error during calibration"):
        calibrate(path, bus, SESSION[:12] + [pull_the_cable])
    assert last_throttle(bus) == pytest.approx(1510, abs=TICK)
    assert path.read_text() == CONFIG


def test_a_bus_that_stays_dead_is_told_to_switch_the_esc_off(car):
    path, bus = car

    def pull_the_cable():
        bus.fail_always()
        return "++"

    console = ScriptConsole(SESSION[:12] + [pull_the_cable])
    with pytest.raises(UserError):
        run_calibrate(path, console=console, open_bus=lambda cfg: bus)
    assert "switch the ESC off" in console.text


def test_each_throttle_stage_asks_first_and_no_means_the_throttle_never_moves(car):
    path, bus = car
    code, console = calibrate(path, bus, SESSION[:8] + ["n", "y"])
    assert code == 0
    assert all(us == pytest.approx(1500, abs=TICK) for us in channel_writes(bus, 8))
    cfg = config.load(path)
    assert cfg.steering.center_us == 1520.0
    assert cfg.throttle == config.load(Path(str(path) + ".bak")).throttle
    asked = [line for line in console.lines if line.endswith("[y/N] ")]
    assert len(asked) == 2  # the throttle, then the write


def test_forward_and_reverse_confirmations_are_asked_separately(car):
    path, bus = car
    code, console = calibrate(path, bus, SESSION[:11] + ["n", "y"])
    assert code == 0
    assert all(us <= 1510 + TICK for us in channel_writes(bus, 8))
    assert config.load(path).throttle.neutral_us == 1500.0  # throttle left as it was


def test_a_throttle_left_off_neutral_without_input_returns_to_neutral(car):
    path, bus = car
    answers = SESSION[:12] + ["++", TIMEOUT, "", "ok"] + SESSION[15:]
    code, console = calibrate(path, bus, answers, hold_s=8.0)
    assert code == 0, console.text
    throttle = [round(us) for us in channel_writes(bus, 8)]
    # 1560, then neutral by itself, then Enter resumes 1560.
    i = throttle.index(q(1560))
    assert throttle[i : i + 3] == [q(1560), q(1510), q(1560)]
    assert "no input for 8 s" in console.text
    assert config.load(path).throttle.forward_us == 1560.0
    # Only throttle prompts off neutral carry the hold timeout; steering prompts wait.
    assert console.timeouts[0] is None and 8.0 in console.timeouts


def test_steering_stops_at_the_servos_safe_range(car):
    path, bus = car
    answers = ["ok", "500", "ok", "3000", "ok"] + SESSION[8:]
    code, console = calibrate(path, bus, answers)
    assert code == 0
    cfg = config.load(path)
    assert (cfg.steering.left_us, cfg.steering.right_us) == (900.0, 2100.0)
    assert max(channel_writes(bus, 0)) <= 2100 + TICK
    assert min(channel_writes(bus, 0)) >= 900 - TICK
    assert "limit" in console.text


def test_throttle_limits_stay_gentle(car):
    path, bus = car
    answers = SESSION[:11] + ["y", "2500", "ok", "y", "500", "ok", "y"]
    code, _ = calibrate(path, bus, answers)
    assert code == 0
    t = config.load(path).throttle
    assert (t.forward_us, t.reverse_us) == (1910.0, 1110.0)  # neutral 1510 +- 400


@pytest.mark.parametrize("answer", ["nan", "inf", "-inf"])
def test_a_pulse_that_is_not_a_number_is_told_and_changes_nothing(car, answer):
    path, bus = car
    code, console = calibrate(path, bus, [answer, *SESSION])
    assert code == 0, console.text
    assert f"{answer!r} is not a pulse width" in console.text
    assert config.load(path).steering.center_us == 1520.0  # the session as if it was never typed


def test_left_and_right_on_the_same_side_are_asked_again(car):
    path, bus = car
    answers = ["ok", "1300", "ok", "1400", "ok", "1200", "ok", "1800", "ok"] + SESSION[8:]
    code, console = calibrate(path, bus, answers)
    assert code == 0
    assert "opposite sides" in console.text
    assert (config.load(path).steering.left_us, config.load(path).steering.right_us) == (
        1200.0,
        1800.0,
    )


def test_an_esc_without_reverse_can_skip_it(car):
    path, bus = car
    code, _ = calibrate(path, bus, SESSION[:15] + ["y", "skip", "y"])
    assert code == 0
    t = config.load(path).throttle
    assert t.max_reverse == 0.0 and t.reverse_us == 1410.0  # mirrored, never reached


def test_real_hardware_config_without_a_bus_names_the_fix_and_uses_no_fake(tmp_path, monkeypatch):
    path = tmp_path / "rolle.toml"
    path.write_text('[hw]\nbackend = "pi"\n[camera]\nsource = "picamera2"\n[server]\nport = 0\n')

    def no_bus(number):
        raise FileNotFoundError(errno.ENOENT, "No such file or directory")

    monkeypatch.setattr(smbus2, "SMBus", no_bus)
    monkeypatch.setattr("rolle.calibrate.FakeBus", None)  # any use of the fake would crash
    with pytest.raises(UserError, match="raspi-config"):
        run_calibrate(path, console=ScriptConsole([]))


def test_calibrating_while_the_service_drives_the_chip_is_refused(tmp_path):
    path = tmp_path / "rolle.toml"
    path.write_text('[hw]\nbackend = "pi"\n[camera]\nsource = "picamera2"\n')
    with pytest.raises(UserError, match="sudo systemctl stop rolle"):
        run_calibrate(path, console=ScriptConsole([]), port_in_use=lambda host, port: True)


def test_missing_config_file_names_the_example(tmp_path):
    with pytest.raises(UserError, match="rolle-pi.toml"):
        run_calibrate(tmp_path / "nope.toml", console=ScriptConsole([]))


def test_without_config_the_file_rolle_serve_reads_is_calibrated(car, tmp_path, monkeypatch):
    path, bus = car
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # no ./rolle.toml here
    monkeypatch.setenv("ROLLE_CONFIG", str(path))
    code, console = calibrate(None, bus, SESSION)
    assert code == 0, console.text
    assert config.load(path).throttle.neutral_us == 1510.0


def test_without_config_a_rolle_toml_in_the_current_folder_still_comes_first(
    car, tmp_path, monkeypatch
):
    path, bus = car
    other = tmp_path / "other.toml"
    other.write_text(CONFIG)
    monkeypatch.chdir(path.parent)
    monkeypatch.setenv("ROLLE_CONFIG", str(other))
    code, console = calibrate(None, bus, SESSION)
    assert code == 0, console.text
    assert config.load(path).throttle.neutral_us == 1510.0
    assert other.read_text() == CONFIG


def test_without_any_config_file_calibrate_names_where_to_put_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ROLLE_CONFIG", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    with pytest.raises(UserError, match=r"rolle-pi\.toml.*xdg/rolle/rolle\.toml"):
        run_calibrate(None, console=ScriptConsole([]))


# -- the config writer --


def test_the_config_writer_keeps_comments_adds_keys_and_sections():
    text = "[steering]  # mine\nleft_us=1200 # old\n\n[camera]\nfps = 32.0\n"
    out = configfile.updated_text(
        text,
        {"steering": {"left_us": 1100.0, "right_us": 1900.0}, "throttle": {"neutral_us": 1510.0}},
    )
    assert out.startswith(
        "[steering]  # mine\nleft_us=1100.0 # old\nright_us = 1900.0\n\n[camera]\n"
    )
    parsed = tomllib.loads(out)
    assert parsed["throttle"] == {"neutral_us": 1510.0}
    assert parsed["camera"] == {"fps": 32.0}


def test_inline_tables_are_edited_in_place(car):
    path, bus = car
    path.write_text(
        'hw = { backend = "sim" }\nsteering = { left_us = 1200.0 }\nthrottle = { arm_seconds = 0.05 }\n'
    )
    code, _ = calibrate(path, bus, SESSION)
    assert code == 0
    cfg = config.load(path)
    assert cfg.steering.left_us == 1150.0 and cfg.throttle.neutral_us == 1510.0
    assert cfg.hw.backend == "sim"
    assert path.read_text().startswith('hw = { backend = "sim" }\nsteering = { left_us = 1150.0')


# -- through a real terminal --


def spawn(path: Path) -> pexpect.spawn:
    child = pexpect.spawn(
        sys.executable,
        ["-m", "rolle", "calibrate", "--config", str(path)],
        encoding="utf-8",
        timeout=20,
    )
    child.expect("calibrating the simulator's fake bus")
    return child


def exit_pulses(child) -> tuple[int, int]:
    """The fake chip's registers as the calibrating process printed them at exit."""
    child.expect(r"fake bus at exit: steering ch 0 = (\d+) us, throttle ch 8 = (\d+) us")
    return int(child.match.group(1)), int(child.match.group(2))


def answer(child, prompt: str, line: str) -> None:
    child.expect_exact(prompt)
    child.sendline(line)


def test_terminal_session_end_to_end(tmp_path):
    path = tmp_path / "rolle.toml"
    path.write_text(CONFIG)
    child = spawn(path)
    answer(child, "centre 1500 us> ", "+")
    child.expect_exact("steering ch 0 -> 1510 us")
    answer(child, "centre 1510 us> ", "")  # Enter repeats the step
    child.expect_exact("steering ch 0 -> 1520 us")
    answer(child, "centre 1520 us> ", "ok")
    answer(child, "full left 1200 us> ", "1150")
    answer(child, "full left 1150 us> ", "ok")
    answer(child, "full right 1800 us> ", "1900")
    answer(child, "full right 1900 us> ", "ok")
    answer(child, "[y/N] ", "y")
    answer(child, "neutral 1500 us> ", "+")
    answer(child, "neutral 1510 us> ", "ok")
    answer(child, "[y/N] ", "y")
    answer(child, "forward 1510 us> ", "++")
    child.expect_exact("throttle ch 8 -> 1560 us")
    answer(child, "forward 1560 us> ", "ok")
    child.expect_exact("throttle ch 8 -> 1510 us (neutral)")
    answer(child, "[y/N] ", "y")
    answer(child, "reverse 1510 us> ", "--")
    answer(child, "reverse 1460 us> ", "ok")
    answer(child, "[y/N] ", "y")
    assert exit_pulses(child) == (q(1520), q(1510))
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 0
    cfg = config.load(path)
    assert (cfg.steering.left_us, cfg.steering.center_us, cfg.steering.right_us) == (
        1150,
        1520,
        1900,
    )
    assert (cfg.throttle.reverse_us, cfg.throttle.neutral_us, cfg.throttle.forward_us) == (
        1460,
        1510,
        1560,
    )


@pytest.mark.parametrize("how", ["ctrl-c", "hangup", "sigterm"])
def test_terminal_interrupt_with_the_motor_running_leaves_neutral(tmp_path, how):
    path = tmp_path / "rolle.toml"
    path.write_text(CONFIG)
    child = spawn(path)
    answer(child, "centre 1500 us> ", "ok")
    answer(child, "full left 1200 us> ", "ok")
    answer(child, "full right 1800 us> ", "ok")
    answer(child, "[y/N] ", "y")
    answer(child, "neutral 1500 us> ", "ok")
    answer(child, "[y/N] ", "y")
    answer(child, "forward 1500 us> ", "++")
    answer(child, "forward 1550 us> ", "++")
    child.expect_exact("throttle ch 8 -> 1600 us")
    child.expect_exact("forward 1600 us> ")
    if how == "ctrl-c":
        child.sendcontrol("c")
    else:
        child.kill(signal.SIGHUP if how == "hangup" else signal.SIGTERM)
    child.expect_exact("throttle ch 8 -> 1500 us (neutral)")
    assert exit_pulses(child) == (q(1500), q(1500))
    child.expect(pexpect.EOF)
    child.close()
    assert child.exitstatus == 130
    assert path.read_text() == CONFIG


def test_console_reads_lines_from_a_pipe_with_a_timeout(tmp_path):
    import os

    r, w = os.pipe()
    with os.fdopen(r) as rf, open(os.devnull, "w") as sink:
        console = Console(rf, sink)
        assert console.ask("> ", timeout=0.05) is None
        os.write(w, b"+\nok\n")
        assert console.ask("> ", timeout=1) == "+"
        assert console.ask("> ", timeout=1) == "ok"
        os.close(w)
        with pytest.raises(EOFError):
            console.ask("> ")
