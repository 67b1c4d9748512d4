"""The mock WHILL's plant: differential-drive kinematics of the base.

What a drive command means (its wheel speed targets) and the base's geometry and limits are the vehicle's facts
(``vehicle.whill``: ``command_to_wheels``, ``DriveLimits``). Here each wheel follows its target within its
acceleration limits (``DriveLimits.accel`` speeding up, ``decel`` braking) and the pose is integrated exactly along
the arc of each step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.whill import DriveLimits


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
