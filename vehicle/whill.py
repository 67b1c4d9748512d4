"""The WHILL Model CR / CR2 base: geometry, speed setting, command hold, and what a drive command means.

A drive command (``control.cmd`` and ``control.manual`` on the bus; the mock WHILL and the real bridge alike) is
steering in [-1, 1], **positive = turn right** (the WHILL joystick's side axis), and throttle in [0, 1]; there is no
brake (throttle 0 stops). The model steers positive = left; ``deepipc.control`` converts between the two.

What a command means (the mock WHILL drives it, the expert inverts it, the real bridge encodes it as a joystick
or velocity command with the same curvature, ``drivers.whill_protocol.DriveMapping``):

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

Each wheel follows its target with an acceleration limit (motors: ``ACCEL_MAX`` speeding up, ``DECEL_MAX``
braking); the mock's plant (``drivers_mock.kinematics.DiffDrive``) integrates that.

The WHILL applies a drive command for ``COMMAND_HOLD_S`` (200 ms) after it arrived and then stops; a live
``control.manual`` (a joystick: a person, the expert or the safety driver) overrides ``control.cmd``
(:func:`live_command`, the rule of both the mock and the real WHILL). The key table's staleness budget of both
command keys is this hold (``bus.keys``).

Only the standard library here: this module is imported by every layer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

WHEEL_RADIUS_M = 0.15  # the paper's value
TRACK_WIDTH_M = 0.50
V_MAX_MPS = 1.7  # the hardware's top speed: the highest speed setting allowed
SPEED_SETTING_MPS = 1.25  # the default speed setting: throttle 1 drives this fast (the paper's 1.25 m/s)
CURVATURE_MAX = 0.5  # 1/m at |steering| = 1
ACCEL_MAX = 0.8  # m/s^2, per wheel, speeding up
DECEL_MAX = 1.5  # m/s^2, per wheel, slowing down
COMMAND_HOLD_S = 0.2  # the WHILL drops a drive command this long after it arrived

# The body's outline relative to the reference point (the middle of the drive-wheel axle), and where the ZED sits
# on it: the mock's collisions and drivable-ground checks (drivers_mock.scene.Footprint), its camera
# (drivers_mock.render.CameraModel) and the yield guard's corridor (deepipc.yield_guard) all read these.
BODY_FRONT_M = 0.78  # the front edge, ahead of the axle
BODY_REAR_M = 0.22  # the rear edge, behind it
BODY_HALF_WIDTH_M = 0.31
CAMERA_FORWARD_M = 0.40  # the camera's optical centre, ahead of the axle
CAMERA_HEIGHT_M = 1.10  # and above the ground

# The inputs a WHILL drives from, highest priority first: a live joystick overrides the actuator's command.
COMMAND_INPUTS = ("manual", "cmd")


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


def live_command(latest: Mapping[str, Any], status: Mapping[str, Any],
                 hold_s: float = COMMAND_HOLD_S) -> tuple[float, float, str]:
    """(steering, throttle, source) a WHILL applies now: ``manual`` while it is live, else ``cmd`` while live, else
    stop (0, 0, "none"). Live: the latest message of that input was valid and arrived at most ``hold_s`` ago.

    ``latest`` maps an input name to its newest message (``msg["steering"]``, ``msg["throttle"]``), ``status`` to its
    freshness (``.valid``, ``.age_s``): a core's ``Inputs.latest`` and ``Inputs.status``."""
    for name in COMMAND_INPUTS:
        msg = latest.get(name)
        st = status.get(name)
        if msg is None or st is None or not st.valid or st.age_s is None or st.age_s > hold_s:
            continue
        return float(msg["steering"]), float(msg["throttle"]), name
    return 0.0, 0.0, "none"
