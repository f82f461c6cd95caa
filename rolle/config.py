"""Typed configuration: one `rolle.toml`, one frozen dataclass per section.

Defaults live here. An unknown key or an impossible value is a `ConfigError`
with a one-line message, raised at start-up, never later.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

from rolle.errors import UserError


class ConfigError(UserError, ValueError):
    """A config file that cannot be used; the message is one line for the user."""


AWB_MODES = ("auto", "incandescent", "tungsten", "fluorescent", "indoor", "daylight", "cloudy")
PULSE_MIN_US = 500.0
PULSE_MAX_US = 2500.0
SAFE_NEUTRAL_US = (1400.0, 1600.0)  # car ESCs stop at 1500 us, give or take a trim


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(
        os.path.expanduser("~"), ".local", "share"
    )
    return Path(base) / "rolle"


@dataclass(frozen=True)
class HwConfig:
    backend: str = "sim"  # "sim": FakeBus + simulator; "pi": smbus2 + a real camera
    i2c_bus: int = 1
    pca9685_address: int = 0x40
    pwm_frequency_hz: float = 60.0
    oscillator_hz: float = 25_000_000.0  # calibrate: real chips drift by a few percent
    on_bus_error: str = "exit"  # "exit" for systemd to restart us, or "retry"
    bus_check_s: float = 1.0  # read MODE1 this often, so a bus lost while idle is noticed; 0: off
    # What `rolle neutral` (the unit's ExecStopPost) leaves on the pins once the daemon is gone:
    # "neutral" pulses (the PCA9685 keeps them while powered), or "no_pulse" (chip asleep).
    stopped_output: str = "neutral"
    # The event loop's thread (every drive's way to the PCA9685) at SCHED_FIFO priority 1
    # where the system allows it (root, CAP_SYS_NICE, RLIMIT_RTPRIO): rolle/realtime.py.
    realtime: bool = True

    def validate(self) -> None:
        _choice("hw.backend", self.backend, ("sim", "pi"))
        _choice("hw.on_bus_error", self.on_bus_error, ("exit", "retry"))
        _choice("hw.stopped_output", self.stopped_output, ("neutral", "no_pulse"))
        _range("hw.i2c_bus", self.i2c_bus, 0, 255)
        _range("hw.pca9685_address", self.pca9685_address, 0x03, 0x77)
        _range("hw.pwm_frequency_hz", self.pwm_frequency_hz, 24, 1526)
        _range("hw.oscillator_hz", self.oscillator_hz, 20_000_000, 30_000_000)
        _range("hw.bus_check_s", self.bus_check_s, 0.0, 60.0)


@dataclass(frozen=True)
class SteeringConfig:
    channel: int = 0
    left_us: float = 1200.0
    center_us: float = 1500.0
    right_us: float = 1800.0
    invert: bool = False

    def validate(self) -> None:
        _range("steering.channel", self.channel, 0, 15)
        _three_points(
            "steering", ("left_us", "center_us", "right_us"), self, "the wheels could not turn"
        )


@dataclass(frozen=True)
class ThrottleConfig:
    channel: int = 8
    reverse_us: float = 1000.0
    neutral_us: float = 1500.0
    forward_us: float = 2000.0
    invert: bool = False
    max_forward: float = 0.5  # the share of the forward range +1 reaches
    max_reverse: float = 0.5
    arm_seconds: float = 1.0  # neutral held at start so the ESC arms
    # Every failsafe and the ESC's arming write neutral_us: it must sit in this window
    # (car ESCs stop at 1500 us, give or take a trim) unless neutral_override says otherwise.
    # The window may be narrowed; reaching outside SAFE_NEUTRAL_US needs the override too.
    neutral_min_us: float = SAFE_NEUTRAL_US[0]
    neutral_max_us: float = SAFE_NEUTRAL_US[1]
    neutral_override: bool = False

    def validate(self) -> None:
        _range("throttle.channel", self.channel, 0, 15)
        _three_points(
            "throttle", ("reverse_us", "neutral_us", "forward_us"), self, "the motor could not run"
        )
        _pulse("throttle.neutral_min_us", self.neutral_min_us)
        _pulse("throttle.neutral_max_us", self.neutral_max_us)
        if self.neutral_min_us >= self.neutral_max_us:
            raise ConfigError(
                f"throttle.neutral_min_us {self.neutral_min_us:g} must be below "
                f"throttle.neutral_max_us {self.neutral_max_us:g}"
            )
        low, high = SAFE_NEUTRAL_US
        if not self.neutral_override and (self.neutral_min_us < low or self.neutral_max_us > high):
            raise ConfigError(
                f"throttle.neutral_min_us..neutral_max_us = {self.neutral_min_us:g}..{self.neutral_max_us:g} us "
                f"reaches outside the safe neutral window {low:g}..{high:g} us; to widen or move it "
                "for an ESC that really stops there, set throttle.neutral_override = true"
            )
        if not self.neutral_override and not (
            self.neutral_min_us <= self.neutral_us <= self.neutral_max_us
        ):
            raise ConfigError(
                f"throttle.neutral_us = {self.neutral_us:g} us is outside the safe neutral window "
                f"{self.neutral_min_us:g}..{self.neutral_max_us:g} us; if your ESC really stops "
                "there, set throttle.neutral_override = true in the config file"
            )
        _range("throttle.max_forward", self.max_forward, 0.0, 1.0)
        _range("throttle.max_reverse", self.max_reverse, 0.0, 1.0)
        _range("throttle.arm_seconds", self.arm_seconds, 0.0, 10.0)


@dataclass(frozen=True)
class CameraConfig:
    source: str = "sim"  # "sim", "pattern", "picamera2", "opencv", "replay"
    device: str = (
        "0"  # for "opencv": an index or a /dev/video path; for "replay": a run folder or zip
    )
    width: int = 320
    height: int = 240
    fps: float = 32.0
    rotation: int = 0  # mounting rotation applied once at capture; the paper's camera: 180
    exposure_us: int = 0  # 0: automatic
    awb_mode: str = "auto"

    def validate(self) -> None:
        _choice("camera.source", self.source, ("sim", "pattern", "picamera2", "opencv", "replay"))
        _range("camera.width", self.width, 32, 4096)
        _range("camera.height", self.height, 32, 4096)
        _range("camera.fps", self.fps, 1, 120)
        _choice("camera.rotation", self.rotation, (0, 90, 180, 270))
        _range("camera.exposure_us", self.exposure_us, 0, 1_000_000)
        _choice("camera.awb_mode", self.awb_mode, AWB_MODES)


@dataclass(frozen=True)
class PreprocessConfig:
    crop_top: float = 0.2  # fraction of the upright frame's height cut from the top (sky, horizon)
    crop_bottom: float = 0.0  # fraction cut from the bottom (the car's own bonnet)

    def validate(self) -> None:
        _range("preprocess.crop_top", self.crop_top, 0.0, 0.9)
        _range("preprocess.crop_bottom", self.crop_bottom, 0.0, 0.9)
        if self.crop_top + self.crop_bottom > 0.9:
            raise ConfigError(
                "preprocess.crop_top + preprocess.crop_bottom must leave at least 10% of the frame"
            )


@dataclass(frozen=True)
class AutopilotConfig:
    model: str = ""  # path to an .onnx; empty: see shipped_model
    # With `model` empty, the simulator starts with the shipped model; a real car never
    # does (a model trained in the simulator must not drive a real car by surprise).
    shipped_model: bool = True
    # Autonomous throttle: the constant for a steering-only model, as in the paper; the cap
    # of a model that predicts throttle (rolle.car.throttle), whose throttle rises at most
    # `throttle_rise_per_s` per second (falling is never limited).
    throttle: float = 0.3
    throttle_rise_per_s: float = 2.0
    threads: int = 1
    # Every model is first run once in a separate process: it may use this much address
    # space beyond the validator's own imports, and this long to load and answer one
    # frame; one that needs more is refused and never loaded by the daemon.
    validate_memory_mb: int = 256
    validate_timeout_s: float = 10.0
    # A model always runs in a sandbox process of its own (inference, validation, scoring):
    # it may use this much address space beyond the process's own imports (0: the same as
    # validate_memory_mb), this much CPU time for one frame, and this long by the clock
    # before the daemon kills the process and stops the car.
    sandbox_memory_mb: int = 0
    inference_cpu_s: float = 1.0
    inference_timeout_s: float = 2.0

    def validate(self) -> None:
        _range("autopilot.throttle", self.throttle, -1.0, 1.0)
        _range("autopilot.throttle_rise_per_s", self.throttle_rise_per_s, 0.01, 1000.0)
        _range("autopilot.threads", self.threads, 1, 8)
        _range("autopilot.validate_memory_mb", self.validate_memory_mb, 16, 16384)
        _range("autopilot.validate_timeout_s", self.validate_timeout_s, 1.0, 600.0)
        if self.sandbox_memory_mb != 0:
            _range("autopilot.sandbox_memory_mb", self.sandbox_memory_mb, 16, 16384)
        _range("autopilot.inference_cpu_s", self.inference_cpu_s, 0.01, 60.0)
        _range("autopilot.inference_timeout_s", self.inference_timeout_s, 0.05, 60.0)

    @property
    def sandbox_limit_mb(self) -> int:
        """The sandbox's memory limit in force."""
        return self.sandbox_memory_mb or self.validate_memory_mb


@dataclass(frozen=True)
class ServerConfig:
    host: str = "0.0.0.0"
    port: int = 8080
    token: str = ""  # empty: generated at start and printed
    jpeg_quality: int = 80
    # Run logs and run details are read in a child process at a background priority,
    # paused while the car drives autonomously (rolle/readers.py): its results kept in
    # this many MB, its memory limit, and the share of one core it may use.
    log_cache_mb: float = 32.0
    log_reader_memory_mb: int = 256
    log_reader_cpu_share: float = 0.5

    def validate(self) -> None:
        _range("server.port", self.port, 0, 65535)
        _range("server.jpeg_quality", self.jpeg_quality, 10, 100)
        _range("server.log_cache_mb", self.log_cache_mb, 0, 4096)
        _range("server.log_reader_memory_mb", self.log_reader_memory_mb, 32, 16384)
        _range("server.log_reader_cpu_share", self.log_reader_cpu_share, 0.01, 1.0)
        if self.token and len(self.token) < 8:
            raise ConfigError("server.token must be at least 8 characters")


@dataclass(frozen=True)
class RecordConfig:
    data_dir: str = ""  # empty: the per-user default (~/.local/share/rolle)
    jpeg_quality: int = 90
    queue_frames: int = 64
    flush_interval_s: float = 0.5

    def validate(self) -> None:
        _range("record.jpeg_quality", self.jpeg_quality, 10, 100)
        _range("record.queue_frames", self.queue_frames, 1, 10_000)
        _range("record.flush_interval_s", self.flush_interval_s, 0.05, 1.0)

    def resolved_data_dir(self) -> Path:
        return Path(self.data_dir).expanduser() if self.data_dir else default_data_dir()


@dataclass(frozen=True)
class FailsafeConfig:
    command_timeout_s: float = 0.5

    def validate(self) -> None:
        _range("failsafe.command_timeout_s", self.command_timeout_s, 0.05, 5.0)


@dataclass(frozen=True)
class SimConfig:
    track: str = ""  # empty: the shipped default track
    seed: int = 0
    randomize: bool = False  # a wider world per seed: styles, edges, lawns, props
    unseen_textures: bool = False  # randomize from the styles kept for evaluation only
    camera_height_m: float = 0.12
    camera_pitch_deg: float = 20.0
    camera_hfov_deg: float = 62.2  # Pi camera v2
    shadows: bool = True
    light: float = 1.0  # daylight on the garden; dusk about 0.03
    moving_shadows: float = 0.0  # darkness of shadows sweeping over the ground; 0: none
    # -- the car: a dynamic bicycle model with saturating tyres --
    physics: str = "dynamic"  # or "kinematic": no slip, for teaching
    friction: float = 0.7  # tyre-ground peak mu: rubber on dry concrete (docs/simulator.md)
    mass_kg: float = 0.9
    yaw_inertia_kg_m2: float = 0.005
    wheelbase_m: float = 0.17
    weight_front: float = 0.45  # share of the weight on the front axle
    cornering_stiffness: float = 5.0  # lateral force per unit load per radian of slip
    rolling_resistance: float = 0.015
    max_steer_deg: float = 25.0
    top_speed_m_s: float = 6.0  # a full-forward pulse on flat ground
    motor_lag_s: float = 0.3
    esc_deadband: float = 0.03  # ESC commands this close to neutral do not move the car
    servo_rate_deg_s: float = 300.0  # at the wheels
    servo_deadband_us: float = 10.0
    steering_backlash_deg: float = 1.0  # play in the linkage, at the wheels
    # -- the latency chain, from exposure to wheels --
    latency: bool = True  # false: a command acts the moment it is written, as if instant
    latency_s: float = 0.0  # a fixed extra delay
    pi_model: str = "pi4"  # whose inference time eval and collect assume
    inference_s: float = 0.0  # with pi_model = "measured": your Pi's preprocess + inference
    readout_s: float = 0.023  # the sensor's rolling readout, first row to last
    capture_s: float = 0.005  # ISP and the copy to the application
    # -- camera realism, each switchable --
    motion_blur: bool = True
    noise: bool = True
    auto_exposure: bool = True
    white_balance: bool = True
    vignetting: bool = True
    lens_distortion: bool = True
    rolling_shutter: bool = False
    jpeg: bool = False  # frames round-tripped through JPEG (a USB camera in MJPEG mode)
    min_exposure_s: float = 0.0  # the shortest exposure auto-exposure may choose

    def validate(self) -> None:
        _range("sim.camera_height_m", self.camera_height_m, 0.02, 1.0)
        _range("sim.camera_pitch_deg", self.camera_pitch_deg, 0.0, 80.0)
        _range("sim.camera_hfov_deg", self.camera_hfov_deg, 20.0, 170.0)
        _range("sim.light", self.light, 0.001, 10.0)
        _range("sim.moving_shadows", self.moving_shadows, 0.0, 0.95)
        _choice("sim.physics", self.physics, ("dynamic", "kinematic"))
        _range("sim.friction", self.friction, 0.05, 3.0)
        _range("sim.mass_kg", self.mass_kg, 0.1, 20.0)
        _range("sim.yaw_inertia_kg_m2", self.yaw_inertia_kg_m2, 1e-5, 5.0)
        _range("sim.wheelbase_m", self.wheelbase_m, 0.05, 1.0)
        _range("sim.weight_front", self.weight_front, 0.2, 0.8)
        _range("sim.cornering_stiffness", self.cornering_stiffness, 0.5, 50.0)
        _range("sim.rolling_resistance", self.rolling_resistance, 0.0, 0.3)
        _range("sim.max_steer_deg", self.max_steer_deg, 5.0, 45.0)
        _range("sim.top_speed_m_s", self.top_speed_m_s, 0.5, 40.0)
        _range("sim.motor_lag_s", self.motor_lag_s, 0.01, 5.0)
        _range("sim.esc_deadband", self.esc_deadband, 0.0, 0.5)
        _range("sim.servo_rate_deg_s", self.servo_rate_deg_s, 10.0, 5000.0)
        _range("sim.servo_deadband_us", self.servo_deadband_us, 0.0, 100.0)
        _range("sim.steering_backlash_deg", self.steering_backlash_deg, 0.0, 10.0)
        _range("sim.latency_s", self.latency_s, 0.0, 2.0)
        _choice("sim.pi_model", self.pi_model, ("pi3b+", "pi4", "pi5", "measured"))
        _range("sim.inference_s", self.inference_s, 0.0, 2.0)
        if self.pi_model != "measured" and self.inference_s != 0.0:
            raise ConfigError(
                f'sim.inference_s is used only with sim.pi_model = "measured" (it is {self.pi_model!r})'
            )
        _range("sim.readout_s", self.readout_s, 0.0, 0.2)
        _range("sim.capture_s", self.capture_s, 0.0, 0.5)
        _range("sim.min_exposure_s", self.min_exposure_s, 0.0, 0.1)


@dataclass(frozen=True)
class PilotConfig:
    serial: str = ""  # e.g. "/dev/ttyACM0": read a RollE Pilot plugged into the Pi
    baud: int = 115200

    def validate(self) -> None:
        _choice("pilot.baud", self.baud, (9600, 19200, 38400, 57600, 115200, 230400))


MQTT_SCHEMES = {"mqtt": 1883, "mqtts": 8883}
MQTT_USERNAME_ENV = "ROLLE_MQTT_USERNAME"
MQTT_PASSWORD_ENV = "ROLLE_MQTT_PASSWORD"


@dataclass(frozen=True)
class MqttConfig:
    broker: str = ""  # "mqtt://host:port" or "mqtts://host:port" (TLS); empty: no MQTT bridge
    username: str = ""  # else ROLLE_MQTT_USERNAME (the environment wins over the file)
    password: str = ""  # else ROLLE_MQTT_PASSWORD
    client_id: str = ""  # empty: the broker's client gets a random id
    prefix: str = "RollE_MKII/"  # topics are <prefix>steering, ...; one prefix per car
    conventions: str = "rolle"  # "rolle" signs, or "paper": steering +1 left, throttle -1 forward
    telemetry_hz: float = 10.0  # <prefix>telemetry rate; 0: off
    camera_hz: float = 0.0  # <prefix>camera JPEG rate; 0: off
    ca_file: str = ""  # mqtts: a CA certificate (PEM) to trust; empty: the system's CAs
    # A broker off this machine without a login lets anyone who reaches it drive the car:
    # allowed only when said so (true), e.g. on the car's own closed Wi-Fi.
    anonymous: bool = False

    def validate(self) -> None:
        if self.broker:
            self.address()
        _choice("mqtt.conventions", self.conventions, ("rolle", "paper"))
        _range("mqtt.telemetry_hz", self.telemetry_hz, 0.0, 50.0)
        _range("mqtt.camera_hz", self.camera_hz, 0.0, 60.0)
        if (
            not self.prefix.endswith("/")
            or self.prefix.startswith("$")
            or any(c in self.prefix for c in "+#\0")
        ):
            raise ConfigError(
                f"mqtt.prefix {self.prefix!r} must end with '/', not start with '$', and hold no '+', '#' or NUL"
            )
        if len(self.client_id) > 128:
            raise ConfigError("mqtt.client_id must be at most 128 characters")
        if self.password and not self.username:
            raise ConfigError("mqtt.password is set without mqtt.username")
        if self.ca_file and not self.broker.startswith("mqtts://"):
            raise ConfigError("mqtt.ca_file needs a TLS broker (mqtts://host:port)")

    def address(self) -> tuple[str, str, int]:
        """(scheme, host, port) of `broker`; a ConfigError names what is wrong with it."""
        scheme, sep, rest = self.broker.partition("://")
        if not sep or scheme not in MQTT_SCHEMES:
            raise ConfigError(
                f"mqtt.broker {self.broker!r} must look like mqtt://host:port or mqtts://host:port"
            )
        if "@" in rest:
            raise ConfigError(
                "mqtt.broker must not hold credentials: use mqtt.username and mqtt.password"
            )
        if any(c in rest for c in "/?#"):
            raise ConfigError(f"mqtt.broker {self.broker!r} must be only a host and a port")
        host, port = rest, MQTT_SCHEMES[scheme]
        if rest.startswith("["):  # an IPv6 literal: [::1]:1883
            host, _, tail = rest[1:].partition("]")
            if tail and not tail.startswith(":"):
                raise ConfigError(f"mqtt.broker {self.broker!r} has a bad IPv6 address")
            port_text = tail[1:] if tail else ""
        elif ":" in rest:
            host, _, port_text = rest.rpartition(":")
            if ":" in host:
                raise ConfigError(
                    f"mqtt.broker {self.broker!r}: write an IPv6 address in [brackets]"
                )
        else:
            port_text = ""
        if port_text:
            if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
                raise ConfigError(f"mqtt.broker port {port_text!r} is not a port (1..65535)")
            port = int(port_text)
        if not host:
            raise ConfigError(f"mqtt.broker {self.broker!r} names no host")
        return scheme, host, port

    def credentials(self, environ=os.environ) -> tuple[str | None, str | None]:
        """(username, password): the environment's if set, else the file's; None when unset."""
        username = environ.get(MQTT_USERNAME_ENV) or self.username or None
        password = environ.get(MQTT_PASSWORD_ENV) or self.password or None
        if password and not username:
            raise ConfigError(
                f"an MQTT password is set without a username (mqtt.username or {MQTT_USERNAME_ENV})"
            )
        return username, password


@dataclass(frozen=True)
class TrainerConfig:
    # Another RollE daemon that trains for this one (a laptop for a Pi): its address and
    # its access token. Empty url: this daemon trains itself, if its Python has PyTorch.
    url: str = ""  # "http://laptop.local:8080"
    token: str = ""  # the trainer's server.token

    def validate(self) -> None:
        if not self.url:
            if self.token:
                raise ConfigError("trainer.token is set without trainer.url")
            return
        parts = urlsplit(self.url)
        try:
            port = parts.port
        except ValueError:
            port = -1
        if (
            parts.scheme not in ("http", "https")
            or not parts.hostname
            or port == -1
            or parts.username is not None
            or parts.query
            or parts.fragment
            or parts.path not in ("", "/")
        ):
            raise ConfigError(
                f"trainer.url {self.url!r} must look like http://host:port "
                "(or https://; no path, no credentials)"
            )
        if len(self.token) < 8:
            raise ConfigError("trainer.url needs trainer.token: the trainer's server.token")

    def base(self) -> str:
        return self.url.rstrip("/")


@dataclass(frozen=True)
class Config:
    hw: HwConfig = field(default_factory=HwConfig)
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    throttle: ThrottleConfig = field(default_factory=ThrottleConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    server: ServerConfig = field(default_factory=ServerConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    pilot: PilotConfig = field(default_factory=PilotConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def validate(self) -> Config:
        for f in dataclasses.fields(self):
            getattr(self, f.name).validate()
        if self.hw.backend == "pi" and self.camera.source == "sim":
            raise ConfigError(
                'hw.backend = "pi" needs a real camera: set camera.source to "picamera2" or "opencv"'
            )
        if self.hw.backend == "sim" and self.camera.source in ("picamera2", "opencv"):
            raise ConfigError(
                'a real camera needs hw.backend = "pi"; for the simulator use camera.source = "sim"'
            )
        if self.steering.channel == self.throttle.channel:
            raise ConfigError(
                f"steering.channel and throttle.channel are both {self.steering.channel}"
            )
        return self

    def replace(self, **sections: dict) -> Config:
        """A copy with some fields of some sections changed: replace(server={"port": 0})."""
        changes = {}
        for name, values in sections.items():
            section = getattr(self, name)
            fields = {f.name: f for f in dataclasses.fields(section)}
            for key in values:
                if key not in fields:
                    raise ConfigError(f"unknown key {name}.{key}{_did_you_mean(key, fields)}")
            typed = {k: _coerce(name, fields[k], v) for k, v in values.items()}
            changes[name] = dataclasses.replace(section, **typed)
        return dataclasses.replace(self, **changes).validate()


def _range(name: str, value, lo, hi) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{name} = {value:g} is outside {lo:g}..{hi:g}")


def _pulse(name: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number of microseconds, got {value!r}")
    if not PULSE_MIN_US <= value <= PULSE_MAX_US:
        raise ConfigError(
            f"{name} = {value:g} us is outside the servo pulse range {PULSE_MIN_US:g}..{PULSE_MAX_US:g} us"
        )


def _three_points(section: str, names: tuple[str, str, str], cfg, consequence: str) -> None:
    """Calibrated pulses: each in range, the ends apart, the middle strictly between them."""
    for name in names:
        _pulse(f"{section}.{name}", getattr(cfg, name))
    low, mid, high = (getattr(cfg, n) for n in names)
    if low == high:
        raise ConfigError(
            f"{section}.{names[0]} equals {section}.{names[2]} ({low:g} us): {consequence}"
        )
    if not min(low, high) < mid < max(low, high):
        raise ConfigError(
            f"{section}.{names[1]} {mid:g} must lie between {names[0]} {low:g} and {names[2]} {high:g}"
        )


def _choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ConfigError(f"{name} = {value!r} is not one of {', '.join(repr(c) for c in choices)}")


def _did_you_mean(key: str, valid) -> str:
    near = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f" (did you mean '{near[0]}'?)" if near else f" (valid: {', '.join(sorted(valid))})"


def _coerce(section: str, f: dataclasses.Field, value):
    name = f"{section}.{f.name}"
    kind = f.type if not isinstance(f.type, str) else _TYPES[f.type]
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be a whole number, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        return float(value)
    if kind is str:
        if isinstance(value, int) and not isinstance(value, bool) and f.name == "device":
            return str(value)
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    raise AssertionError(f"unhandled config type {kind!r}")  # pragma: no cover


_TYPES = {"bool": bool, "int": int, "float": float, "str": str}


def from_dict(data: dict) -> Config:
    """Build and validate a Config from parsed TOML; unknown keys are errors."""
    sections = {f.name: f for f in dataclasses.fields(Config)}
    built = {}
    for section, values in data.items():
        if section not in sections:
            raise ConfigError(f"unknown section [{section}]{_did_you_mean(section, sections)}")
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] must be a table of keys")
        cls = typing.get_type_hints(Config)[section]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {}
        for key, value in values.items():
            if key not in fields:
                raise ConfigError(f"unknown key {section}.{key}{_did_you_mean(key, fields)}")
            kwargs[key] = _coerce(section, fields[key], value)
        built[section] = cls(**kwargs)
    return Config(**built).validate()


def load(path: str | os.PathLike | None) -> Config:
    """Read a config file, or return the embedded defaults for None."""
    if path is None:
        return Config().validate()
    return loads(_read(Path(path)), str(path))


def _read(p: Path) -> str:
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {p} is not UTF-8 text") from None


def loads(text: str, source: str = "config") -> Config:
    """Parse and validate config text; errors name `source`."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source} is not valid TOML: {exc}") from None
    try:
        return from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def as_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


# -- a few keys from a file that may be broken elsewhere (`rolle neutral`) --


@dataclass(frozen=True)
class Partial:
    """What `load_keys` read: a Config with the asked-for keys (defaults for the rest)."""

    config: Config
    error: str | None  # why the whole file does not load (None: it does)
    defaulted: tuple[str, ...] = ()  # asked-for keys the file has but that could not be used


_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_-]+)\s*\]\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_-]+)\s*=")


def load_keys(
    path: str | os.PathLike, keys: dict[str, tuple[str, ...]], required: tuple[str, ...] = ()
) -> Partial:
    """Only `keys` ({section: names}) from the file, each checked on its own; defaults for the rest.

    The rest of the file may be broken (an unknown key, a bad value, even a TOML syntax
    error: then each `key = value` line is read alone, under the last [section] seen).
    An asked-for key that is unreadable or impossible takes its default and is named in
    `defaulted`, unless it is in `required` ("section.key"): then it is a ConfigError,
    as a missing or unreadable file is.
    """
    p = Path(path)
    text = _read(p)
    try:
        return Partial(loads(text, str(p)), None)
    except ConfigError as exc:
        error = str(exc)
    try:
        data, unreadable = tomllib.loads(text), set()
    except tomllib.TOMLDecodeError:
        data, unreadable = _line_by_line(text)
    hints = typing.get_type_hints(Config)
    sections, defaulted = {}, []
    for section, names in keys.items():
        table = data.get(section)
        table = table if isinstance(table, dict) else {}
        cls = hints[section]
        fields = {f.name: f for f in dataclasses.fields(cls)}
        values, bad = {}, {}
        for name in names:
            if f"{section}.{name}" in unreadable:
                bad[name] = "unreadable"
            elif name in table:
                try:
                    values[name] = _coerce(section, fields[name], table[name])
                except ConfigError as exc:
                    bad[name] = str(exc)
        kept = _valid_subset(cls, values, names, bad)
        sections[section] = cls(**kept)
        for name, why in bad.items():
            if f"{section}.{name}" in required:
                raise ConfigError(f"{p}: {section}.{name} cannot be used ({why})")
            defaulted.append(f"{section}.{name}")
    return Partial(Config(**sections), error, tuple(defaulted))


def _valid_subset(cls, values: dict, order: tuple[str, ...], bad: dict) -> dict:
    """All of `values` if the section validates with them, else the ones added in `order` that
    keep it valid; each one left out is put in `bad` with the reason."""
    try:
        cls(**values).validate()
        return values
    except ConfigError:
        pass
    kept: dict = {}
    for name in order:
        if name not in values:
            continue
        try:
            cls(**kept, **{name: values[name]}).validate()
        except ConfigError as exc:
            bad[name] = str(exc)
            continue
        kept[name] = values[name]
    return kept


def _line_by_line(text: str) -> tuple[dict, set[str]]:
    """What a file with a TOML syntax error still says, and the `section.key`s that do not parse."""
    data: dict[str, dict] = {}
    unreadable: set[str] = set()
    section: str | None = None
    for line in text.splitlines():
        header = _HEADER.match(line)
        if header:
            section = header.group(1)
            continue
        key = _KEY.match(line)
        if not key:
            continue
        try:
            item = tomllib.loads(line)
        except tomllib.TOMLDecodeError:
            if section is not None:
                unreadable.add(f"{section}.{key.group(1)}")
            continue
        if section is None:  # a top-level inline table: steering = { center_us = 1500 }
            for name, table in item.items():
                if isinstance(table, dict):
                    data.setdefault(name, {}).update(table)
        else:
            data.setdefault(section, {}).update(item)
    return data, unreadable
