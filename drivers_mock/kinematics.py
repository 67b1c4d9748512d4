"""Differential-drive kinematics of the WHILL base and the mapping from (steering, throttle) to wheel speeds.

The mapping (what a joystick-style drive command means to the mock WHILL):

    v     = throttle * V_MAX                         forward speed of the axle midpoint, m/s
    kappa = -steering * CURVATURE_MAX                path curvature, 1/m (steering +1 = full right)
    omega = kappa * v                                yaw rate, counter-clockwise positive, rad/s
    left  = (v - omega * TRACK / 2) / WHEEL_RADIUS   wheel angular speeds, rad/s, forward positive
    right = (v + omega * TRACK / 2) / WHEEL_RADIUS

so throttle 1 is the top speed of the WHILL's speed setting (default 1.25 m/s, the speed the paper's vehicle
drove at, so that, as in the paper's data, cruising is full throttle; the hardware allows up to 1.7 m/s), steering
sets the curvature (full steering: a 2 m radius) and with it the difference of the wheel speeds, and throttle 0 stands
still whatever the steering. Steering by curvature keeps the PID gains of the reference controller meaningful at
any speed: its lateral term asks for a turn of the path, which is what this mapping delivers. When the outer
wheel would exceed the top speed both wheels are scaled down together, which keeps the curvature.

The reference controller (REFERENCE.md) asks for 1.75 * ||wp2 - wp1|| ~ 2.2 m/s when its waypoints are 1 s apart
at 1.25 m/s, i.e. it holds full throttle: the speed the vehicle then drives is its top-speed setting. Driving at
the paper's 1.25 m/s therefore means a WHILL speed profile of 1.25 m/s (``DriveLimits(v_max=1.25)``, the mock's
``--max-speed 1.25``), which also explains the paper's tiny throttle error.

Each wheel then follows its target with an acceleration limit (motors: ``ACCEL_MAX`` speeding up,
``DECEL_MAX`` braking) and the pose is integrated exactly along the arc of each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

WHEEL_RADIUS_M = 0.15  # the paper's value
TRACK_WIDTH_M = 0.50
V_MAX_MPS = 1.7  # the hardware's top speed: the highest speed setting allowed
SPEED_SETTING_MPS = 1.25  # the default speed setting: throttle 1 drives this fast (the paper's 1.25 m/s)
CURVATURE_MAX = 0.5  # 1/m at |steering| = 1
ACCEL_MAX = 0.8  # m/s^2, per wheel, speeding up
DECEL_MAX = 1.5  # m/s^2, per wheel, slowing down


@dataclass(frozen=True)
class DriveLimits:
    wheel_radius_m: float = WHEEL_RADIUS_M
    track_m: float = TRACK_WIDTH_M
    v_max: float = SPEED_SETTING_MPS
    curvature_max: float = CURVATURE_MAX
    accel: float = ACCEL_MAX
    decel: float = DECEL_MAX


def command_to_wheels(steering: float, throttle: float, lim: DriveLimits = DriveLimits()) -> tuple[float, float]:
    """Target wheel surface speeds (left, right) in m/s of a drive command (inputs clipped to their ranges)."""
    s = min(1.0, max(-1.0, float(steering)))
    t = min(1.0, max(0.0, float(throttle)))
    v = t * lim.v_max
    omega = -s * lim.curvature_max * v
    left, right = v - omega * lim.track_m / 2, v + omega * lim.track_m / 2
    top = max(abs(left), abs(right))
    if top > lim.v_max:
        left, right = left * lim.v_max / top, right * lim.v_max / top
    return left, right


def wheels_to_twist(left: float, right: float, lim: DriveLimits = DriveLimits()) -> tuple[float, float]:
    """(v, omega) of wheel surface speeds in m/s."""
    return (left + right) / 2, (right - left) / lim.track_m


@dataclass
class DiffDrive:
    """The plant's state: pose of the axle midpoint (world frame, yaw counter-clockwise from east) and the wheels'
    surface speeds (m/s)."""

    x: float
    y: float
    yaw: float
    left: float = 0.0
    right: float = 0.0
    limits: DriveLimits = DriveLimits()

    @property
    def v(self) -> float:
        return (self.left + self.right) / 2

    @property
    def omega(self) -> float:
        return (self.right - self.left) / self.limits.track_m

    @property
    def wheel_radps(self) -> tuple[float, float]:
        r = self.limits.wheel_radius_m
        return self.left / r, self.right / r

    def wheels_toward(self, left_target: float, right_target: float, dt: float) -> tuple[float, float]:
        """Wheel speeds after ``dt`` seconds of following the targets within the acceleration limits."""
        lim = self.limits

        def follow(cur: float, target: float) -> float:
            # speeding up (away from zero) is limited by accel, slowing down by decel
            rate = lim.accel if abs(target) > abs(cur) and target * cur >= 0 else lim.decel
            step = rate * dt
            return cur + max(-step, min(step, target - cur))

        return follow(self.left, left_target), follow(self.right, right_target)

    @staticmethod
    def advance(x: float, y: float, yaw: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
        """Pose after moving ``dt`` seconds along the arc of constant (v, omega)."""
        if abs(omega) < 1e-9:
            return x + v * dt * math.cos(yaw), y + v * dt * math.sin(yaw), yaw
        r = v / omega
        yaw2 = yaw + omega * dt
        return x + r * (math.sin(yaw2) - math.sin(yaw)), y - r * (math.cos(yaw2) - math.cos(yaw)), yaw2
