"""The simulated 1/16 car, driven by the pulses on the PWM pins.

The car never sees a steering or throttle value. It reads what the emulated PCA9685
outputs on the steering and throttle channels, as the servo and the ESC would, and
inverts the calibration: so in simulation every command goes through the same
actuator mapping, driver and registers as on the real car.

Two models of the body (`CarParams.dynamic`):

- dynamic (the default): a bicycle model with tyre slip. Each axle's lateral force
  grows linearly with its slip angle and saturates at the friction limit, which the
  axle shares with its drive force (a friction circle), so a bend taken too fast
  understeers and the car leaves its line. Mass, yaw inertia, rolling resistance and
  a DC motor behind an ESC with a dead band. The lateral states are integrated
  linearly-implicitly, so the model is stable at any speed and, at low speed, settles
  exactly on the kinematic bicycle's path;
- kinematic: no slip at all (the car follows its wheels), for teaching.

The servo turns at a limited rate, ignores changes smaller than its dead band, and
the linkage has play (backlash) between the servo and the wheels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

from rolle.config import Config
from rolle.hw.fakebus import FakeBus, output_us

G = 9.81
V_EPS = 0.05  # m/s: below this a tyre's slip is measured against this speed instead
SLIDE_DROP = 0.15  # a sliding tyre grips this much less than at its peak (at 3x the peak slip)


@dataclass(frozen=True)
class CarParams:
    wheelbase_m: float = 0.17
    max_steer_deg: float = 25.0
    steer_rate_deg_s: float = 300.0  # the servo's slew rate at the wheels
    servo_deadband: float = 0.0  # command changes smaller than this are ignored (value units)
    backlash_deg: float = 0.0  # play between the servo and the wheels
    top_speed_m_s: float = 6.0  # a full-forward pulse, steady on flat ground
    reverse_speed_m_s: float = 3.0  # a full-reverse pulse
    speed_lag_s: float = 0.3  # motor and ESC: throttle to speed through a first-order lag
    coast_lag_s: float = 0.8  # no pulse: the ESC cuts the motor and the car rolls out
    esc_deadband: float = 0.03  # ESC commands this close to neutral do not move the car
    length_m: float = 0.26  # body, for the map
    body_width_m: float = 0.12
    dynamic: bool = True
    mass_kg: float = 0.9
    yaw_inertia_kg_m2: float = 0.005
    weight_front: float = 0.45
    cornering_stiffness: float = 5.0  # per radian, per unit of normal load
    friction: float = 0.7
    front_grip: float = 0.9  # the front axle's share of mu: the front slides first (understeer)
    rolling_resistance: float = 0.015

    @cached_property  # read every physics step
    def max_steer_rad(self) -> float:
        return math.radians(self.max_steer_deg)

    @cached_property  # read every physics step
    def lf(self) -> float:
        """Centre of mass to the front axle."""
        return self.wheelbase_m * (1.0 - self.weight_front)

    @cached_property  # read every physics step
    def lr(self) -> float:
        """Centre of mass to the rear axle."""
        return self.wheelbase_m * self.weight_front

    @classmethod
    def from_config(cls, cfg: Config) -> CarParams:
        """The car [sim] describes; the servo's dead band in microseconds becomes a share of
        the calibrated steering half-range."""
        s, st = cfg.sim, cfg.steering
        half_us = min(abs(st.right_us - st.center_us), abs(st.center_us - st.left_us))
        return cls(
            wheelbase_m=s.wheelbase_m,
            max_steer_deg=s.max_steer_deg,
            steer_rate_deg_s=s.servo_rate_deg_s,
            servo_deadband=s.servo_deadband_us / half_us,
            backlash_deg=s.steering_backlash_deg,
            top_speed_m_s=s.top_speed_m_s,
            reverse_speed_m_s=s.top_speed_m_s / 2,
            speed_lag_s=s.motor_lag_s,
            esc_deadband=s.esc_deadband,
            dynamic=s.physics == "dynamic",
            mass_kg=s.mass_kg,
            yaw_inertia_kg_m2=s.yaw_inertia_kg_m2,
            weight_front=s.weight_front,
            cornering_stiffness=s.cornering_stiffness,
            friction=s.friction,
            rolling_resistance=s.rolling_resistance,
        )

    def ideal_servo(self) -> CarParams:
        """The same car with a servo that has neither dead band nor play."""
        return replace(self, servo_deadband=0.0, backlash_deg=0.0)


def invert_three_point(us: float, low_us: float, mid_us: float, high_us: float) -> float:
    """The inverse of rolle.hw.actuators.three_point: a pulse back to a value in [-1, 1]."""
    d = us - mid_us
    span = high_us - mid_us if d * (high_us - mid_us) >= 0 else mid_us - low_us
    return max(-1.0, min(1.0, d / span))


class PwmInputs:
    """What the servo and the ESC make of the pins: None means no pulse on that pin."""

    def __init__(self, bus: FakeBus, cfg: Config) -> None:
        self.bus = bus
        self.address = cfg.hw.pca9685_address
        self.steering_cfg, self.throttle_cfg = cfg.steering, cfg.throttle

    def steering(self) -> float | None:
        """The steering value the servo turns to (-1 full left), or None: it holds."""
        us = output_us(self.bus, self.steering_cfg.channel, self.address)
        if us <= 0:
            return None
        c = self.steering_cfg
        v = invert_three_point(us, c.left_us, c.center_us, c.right_us)
        return -v if c.invert else v

    def esc(self) -> float | None:
        """The ESC command as a share of full forward (+1) or full reverse (-1), or None."""
        us = output_us(self.bus, self.throttle_cfg.channel, self.address)
        if us <= 0:
            return None
        c = self.throttle_cfg
        v = invert_three_point(us, c.reverse_us, c.neutral_us, c.forward_us)
        return -v if c.invert else v

    def period_s(self) -> float:
        """The chip's PWM period: a new pulse reaches the pin at the start of the next one."""
        with self.bus._lock:
            return self.bus.devices[self.address].period_us / 1e6


@dataclass
class CarState:
    x: float = 0.0  # rear axle, world metres
    y: float = 0.0
    yaw: float = 0.0  # radians, counter-clockwise from +x
    speed: float = 0.0  # m/s along the heading
    steer: float = 0.0  # front wheel angle, radians, positive to the left
    lateral: float = 0.0  # m/s, the centre of mass's velocity to the left of the heading
    yaw_rate: float = 0.0  # rad/s, counter-clockwise


class Car:
    """The body, the servo and the motor. Poses are referenced at the rear axle."""

    def __init__(self, params: CarParams | None = None) -> None:
        self.p = p = params or CarParams()
        self.s = CarState()
        # What the physics step reads from the parameters, worked out once (the same
        # expressions as in the step, so the same numbers).
        m, fzf = p.mass_kg, p.mass_kg * G * p.weight_front
        fzr = m * G * (1.0 - p.weight_front)
        self._loads = (fzf, fzr)
        self._grip = (
            p.friction * m * G,
            (p.front_grip * p.friction * fzf) ** 2,
            (p.friction * fzr) ** 2,
        )
        self._stiffness = (p.cornering_stiffness * fzf, p.cornering_stiffness * fzr)
        self._roll = p.rolling_resistance * G
        self._servo_rate = math.radians(p.steer_rate_deg_s)
        self._servo_band = p.servo_deadband * p.max_steer_rad / 2
        self._play = math.radians(p.backlash_deg) / 2
        self._target = 0.0  # radians at the wheels; a servo with no pulse holds its last position
        self._horn = 0.0  # where the servo is, in radians at the wheels
        self.lat_accel = 0.0  # m/s^2, the body's lateral acceleration in the last step

    @property
    def centre(self) -> tuple[float, float]:
        """The middle of the wheelbase: what 'the car's centre' means for the path."""
        h = self.p.wheelbase_m / 2
        return self.s.x + h * math.cos(self.s.yaw), self.s.y + h * math.sin(self.s.yaw)

    def cg_velocity(self) -> tuple[float, float]:
        """The centre of mass's velocity in world coordinates (m/s)."""
        c, s = math.cos(self.s.yaw), math.sin(self.s.yaw)
        u, v = self.s.speed, self.s.lateral
        return u * c - v * s, u * s + v * c

    def place(self, x: float, y: float, yaw: float, speed: float = 0.0) -> None:
        """Put the car down at a pose; `x, y` is the car's centre. The car is at rest
        unless `speed` says otherwise, and it does not slide or turn."""
        h = self.p.wheelbase_m / 2
        self.s.x, self.s.y = x - h * math.cos(yaw), y - h * math.sin(yaw)
        self.s.yaw, self.s.speed = yaw, speed
        self.s.lateral = self.p.lr * speed * math.tan(self.s.steer) / self.p.wheelbase_m
        self.s.yaw_rate = speed * math.tan(self.s.steer) / self.p.wheelbase_m

    def set_steer(self, radians: float) -> None:
        """Turn the wheels (and the servo) to an angle at once: for resets and tests."""
        self.s.steer = self._horn = self._target = radians

    def step(self, dt: float, steering: float | None, esc: float | None) -> float:
        """Advance by dt seconds with the servo's and the ESC's inputs; returns the distance."""
        self._servo(dt, steering)
        drive, lag = self._motor(esc)
        if self.p.dynamic:
            return self._dynamic(dt, drive, lag)
        return self._kinematic(dt, drive, lag)

    def _servo(self, dt: float, steering: float | None) -> None:
        p, s = self.p, self.s
        if steering is not None:
            target = -steering * p.max_steer_rad  # +1 steers right: clockwise
            if abs(target - self._target) > self._servo_band:
                self._target = target  # a change inside the dead band does not reach the motor
        max_delta = self._servo_rate * dt
        self._horn += max(-max_delta, min(max_delta, self._target - self._horn))
        play = self._play
        # The wheels stay put until the horn has taken up the play on either side.
        s.steer = min(max(s.steer, self._horn - play), self._horn + play)

    def _motor(self, esc: float | None) -> tuple[float, float]:
        """The speed the motor pulls towards and its time constant."""
        p = self.p
        if esc is None:
            return 0.0, p.coast_lag_s  # no pulse: the motor is cut, the drivetrain drags
        e = 0.0 if abs(esc) < p.esc_deadband else esc
        top = p.top_speed_m_s if e >= 0 else p.reverse_speed_m_s
        if p.dynamic:
            # A DC motor's speed follows its voltage; rolling resistance takes a little off,
            # so the no-load speed is set to make `top` the steady speed on flat ground.
            top += self._roll * p.speed_lag_s
        return e * top, p.speed_lag_s

    def _kinematic(self, dt: float, target: float, lag: float) -> float:
        p, s = self.p, self.s
        v0 = s.speed
        s.speed = target + (v0 - target) * math.exp(-dt / lag)
        v = 0.5 * (v0 + s.speed)
        # Exact arc for a constant speed and wheel angle over the step.
        omega = v * math.tan(s.steer) / p.wheelbase_m
        s.yaw_rate, s.lateral = omega, p.lr * omega
        self.lat_accel = v * omega
        if abs(omega * dt) < 1e-9:
            s.x += v * dt * math.cos(s.yaw)
            s.y += v * dt * math.sin(s.yaw)
        else:
            r = v / omega
            y1 = s.yaw + omega * dt
            s.x += r * (math.sin(y1) - math.sin(s.yaw))
            s.y -= r * (math.cos(y1) - math.cos(s.yaw))
            s.yaw = math.atan2(math.sin(y1), math.cos(y1))
        return abs(v) * dt

    def _dynamic(self, h: float, target: float, lag: float) -> float:
        p, s = self.p, self.s
        m, iz, lf, lr = p.mass_kg, p.yaw_inertia_kg_m2, p.lf, p.lr
        u, v, r, d = s.speed, s.lateral, s.yaw_rate, s.steer
        cd, sd = math.cos(d), math.sin(d)
        fzf, fzr = self._loads
        grip, grip_f2, grip_r2 = self._grip  # the friction limit; squared, each axle's

        # Drive force (all four wheels, shared by load), limited by grip.
        fx = m * (target - u) / lag
        fx = max(-grip, min(grip, fx))
        fxf, fxr = fx * p.weight_front, fx * (1.0 - p.weight_front)
        cap_f = math.sqrt(max(0.0, grip_f2 - fxf * fxf))
        cap_r = math.sqrt(max(0.0, grip_r2 - fxr * fxr))

        # Tyre lateral forces: linear in slip, saturating at what the friction circle leaves.
        vf = v + lf * r
        long_f = u * cd + vf * sd
        lat_f = -u * sd + vf * cd
        stiff_f, stiff_r = self._stiffness
        kf = stiff_f / max(abs(long_f), V_EPS)
        fyf = -kf * lat_f
        kr = stiff_r / max(abs(u), V_EPS)
        fyr = -kr * (v - lr * r)
        # d(force)/d(v, r): zero once an axle slides.
        if abs(fyf) >= cap_f:
            fyf, dff = math.copysign(_sliding(cap_f, abs(fyf)), fyf), 0.0
        else:
            dff = -kf * cd
        if abs(fyr) >= cap_r:
            fyr, dfr = math.copysign(_sliding(cap_r, abs(fyr)), fyr), 0.0
        else:
            dfr = -kr

        # Lateral and yaw: linearly implicit Euler (stable however stiff the tyres are at
        # low speed, where it settles on the kinematic bicycle's path).
        side_f = fyf * cd + fxf * sd  # the front axle's force across the body
        f1 = (side_f + fyr) / m - u * r
        f2 = (lf * side_f - lr * fyr) / iz
        a11 = (dff * cd + dfr) / m
        a12 = (dff * cd * lf - dfr * lr) / m - u
        a21 = (lf * dff * cd - lr * dfr) / iz
        a22 = (lf * lf * dff * cd + lr * lr * dfr) / iz
        m11, m12, m21, m22 = 1 - h * a11, -h * a12, -h * a21, 1 - h * a22
        det = m11 * m22 - m12 * m21
        v1 = v + h * (m22 * f1 - m12 * f2) / det
        r1 = r + h * (m11 * f2 - m21 * f1) / det

        # Along the body: drive, the front tyres' drag when steered, rolling resistance,
        # and the turn of the body under its velocity, with the new lateral velocity and
        # yaw rate (symplectic: a spinning car does not gain energy).
        roll = self._roll * max(-1.0, min(1.0, u / V_EPS))
        u1 = u + h * ((fxr + fxf * cd - fyf * sd) / m - roll + v1 * r1)
        if (u * u1 < 0 or abs(u1) < 1e-3) and target * u1 <= 0 and abs(r1) < 1.0:
            u1 = 0.0  # resistance and braking stop the car, they do not reverse it

        # The centre of mass moves with the mean of the old and the new velocity.
        c0, s0 = math.cos(s.yaw), math.sin(s.yaw)
        yaw1 = s.yaw + h * r1
        c1, s1 = math.cos(yaw1), math.sin(yaw1)
        vx0, vy0 = u * c0 - v * s0, u * s0 + v * c0
        vx1, vy1 = u1 * c1 - v1 * s1, u1 * s1 + v1 * c1
        gx = s.x + lr * c0 + 0.5 * h * (vx0 + vx1)
        gy = s.y + lr * s0 + 0.5 * h * (vy0 + vy1)
        # The lateral acceleration the body felt, from the change of its velocity.
        cm, sm = math.cos(s.yaw + 0.5 * h * r1), math.sin(s.yaw + 0.5 * h * r1)
        self.lat_accel = (-(vx1 - vx0) * sm + (vy1 - vy0) * cm) / h
        s.yaw = math.atan2(s1, c1)
        s.x, s.y = gx - lr * c1, gy - lr * s1
        s.speed, s.lateral, s.yaw_rate = u1, v1, r1
        return 0.5 * h * (math.hypot(vx0, vy0) + math.hypot(vx1, vy1))


def _sliding(cap: float, linear: float) -> float:
    """A saturated tyre's force: its peak, falling off as the slip grows past it (the
    shape of a simplified Pacejka curve), so a car that slides keeps sliding."""
    if cap <= 0:
        return 0.0
    past = min(1.0, (linear / cap - 1.0) / 2.0)
    return cap * (1.0 - SLIDE_DROP * past)
