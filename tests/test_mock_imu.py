"""Mock 9-axis IMU: synthesised measurements, and the Kalman heading through the +-180 degree wrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers_mock.geo import bearing_from_yaw, wrap_pi
from drivers_mock.imu import G, ImuOptions, MagneticField, MockImu
from drivers_mock.kinematics import DiffDrive
from drivers_mock.whill import MockWhill
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from sensing.heading_filter import HeadingFilter
from units import NS
from vehicle.whill import DriveLimits

FIELD = MagneticField(declination_deg=-7.6, inclination_deg=48.9, total_uT=46.9)
HEADING_MAX_ERR_DEG = 2.5  # what the filter promises while turning at ~35 deg/s, biases and noise included
HEADING_RMS_ERR_DEG = 1.0


class Cmd(Core):
    name = "cmd"
    inputs: dict = {}
    outputs = ("control.cmd",)
    rate_hz = 20.0

    def __init__(self, steering, throttle):
        super().__init__()
        self.c = (steering, throttle)

    def step(self, inp, now_ns):
        return [Out("control.cmd", {"steering": self.c[0], "throttle": self.c[1], "plan_seq": -1})]


def run(seconds, steering, throttle, start_yaw, seed=0, options=ImuOptions()):
    """The mock WHILL driving a constant command and the mock IMU riding on it."""
    ls = Lockstep()
    poses, raw, heading = [], [], []

    def tap(m, t):
        d = decoded(m)
        {"sim.pose": poses, "imu.raw": raw, "imu.heading": heading}.get(m.name, []).append(d)

    ls.tap(tap)
    ls.add(MockWhill(None, (0.0, 0.0, start_yaw)))
    ls.add(MockImu(FIELD, options, seed=seed))
    ls.add(Cmd(steering, throttle))
    ls.run_for(seconds)
    return poses, raw, heading


def true_bearing_at(poses, stamp_ns):
    """Bearing of the plant at a stamp: the last pose moved along its arc."""
    p = max((q for q in poses if q.stamp_ns <= stamp_ns), key=lambda q: q.stamp_ns)
    f = p.fields
    _, _, yaw = DiffDrive.advance(f["x_m"], f["y_m"], f["yaw_rad"], f["v_mps"], f["omega_radps"],
                                  (stamp_ns - p.stamp_ns) / NS)
    return bearing_from_yaw(yaw)


@pytest.mark.parametrize("steering", [0.8, -0.8])
def test_kalman_heading_tracks_a_turning_vehicle_through_the_wrap(steering):
    # a 2.5 m circle at 1.0 m/s: a turn every 16 s, through +-180 deg each time; start facing south (bearing pi)
    poses, raw, heading = run(40.0, steering, 1.0 / DriveLimits().v_max, start_yaw=-math.pi / 2)
    est = np.array([h["bearing_rad"] for h in heading])
    truth = np.array([true_bearing_at(poses, h.stamp_ns) for h in heading])
    err = np.degrees(wrap_pi(est - truth))
    settled = np.array([h.stamp_ns for h in heading]) > 2 * NS
    assert np.abs(err[settled]).max() < HEADING_MAX_ERR_DEG
    assert math.sqrt(np.mean(err[settled] ** 2)) < HEADING_RMS_ERR_DEG
    crossings = np.sum(np.abs(np.diff(est)) > math.pi)
    assert crossings >= 2, "the estimate went through +-180 deg"
    step = np.abs(wrap_pi(np.diff(est)))
    assert step.max() < 0.05, "no jump at the wrap"
    assert all(-math.pi <= b <= math.pi for b in est)
    rate = np.array([h["yaw_rate_radps"] for h in heading])[settled]
    expected = -np.sign(steering) * 0.8 * 0.5 * 1.0  # omega = -steering * kappa_max * v
    assert np.median(rate) == pytest.approx(expected, abs=0.01)
    assert all(h["mag_ok"] for h in heading[10:])


def test_raw_measurements_follow_the_motion():
    poses, raw, heading = run(8.0, 0.5, 0.6, start_yaw=0.3)
    late = [m for m in raw if m.stamp_ns > 3 * NS]  # after the wheels have spun up
    v = 0.6 * DriveLimits().v_max
    omega = -0.5 * 0.5 * v
    gyro = np.array([m["gyro_radps"] for m in late])
    acc = np.array([m["accel_mps2"] for m in late])
    mag = np.array([m["mag_uT"] for m in late])
    o = ImuOptions()
    assert gyro[:, 2].mean() == pytest.approx(omega, abs=4 * o.gyro_bias_sigma)
    assert acc[:, 2].mean() == pytest.approx(G, abs=4 * o.accel_bias_sigma)
    assert acc[:, 1].mean() == pytest.approx(v * omega, abs=4 * o.accel_bias_sigma)  # centripetal
    assert np.linalg.norm(mag, axis=1).mean() == pytest.approx(FIELD.total_uT, rel=0.03)
    assert len(raw) == pytest.approx(100 * 8, abs=2) and len(heading) == pytest.approx(50 * 8, abs=2)
    # speeding up shows in the forward acceleration
    early = np.array([m["accel_mps2"][0] for m in raw if 0.1 * NS < m.stamp_ns < 0.9 * NS])
    assert early.mean() == pytest.approx(0.8, abs=0.15)


@pytest.mark.parametrize("bearing_deg", [0, 90, 179, -179, -100])
def test_standing_heading_is_the_true_bearing_declination_included(bearing_deg):
    yaw = math.pi / 2 - math.radians(bearing_deg)
    poses, raw, heading = run(3.0, 0.0, 0.0, start_yaw=yaw, seed=bearing_deg + 500)
    err = math.degrees(wrap_pi(heading[-1]["bearing_rad"] - math.radians(bearing_deg)))
    assert abs(err) < 2.0  # the residual hard iron costs up to about a degree


def test_filter_rejects_a_disturbed_magnetometer_and_keeps_the_gyro_heading():
    f = HeadingFilter(0.0, 46.9)
    north = np.array([30.8, 0.0, -35.3])  # a level vehicle facing magnetic north
    assert f.update_mag(north) and abs(f.bearing) < 1e-9
    for _ in range(100):  # a steel car parked alongside: the field is 40 % too strong
        f.predict(0.0, 0.01)
        assert not f.update_mag(north * 1.4 + np.array([0.0, 12.0, 0.0]))
    assert abs(f.bearing) < 1e-3 and not f.mag_ok and f.rejected == 100
