"""Heading (compass bearing) from a 9-axis IMU: a Kalman filter on gyro and magnetometer (filterpy).

State x = [bearing psi (rad, clockwise from true north, wrapped to (-pi, pi]), yaw rate w (rad/s,
counter-clockwise positive, as the body gyro's z)].

* Predict with the gyro at every IMU sample: psi <- psi - dt * g, w <- g (the gyro is the control input; its noise
  and the drift of its bias enter as process noise).
* Update with the magnetometer: the level vehicle's horizontal field in the body frame (x forward, y left) gives
  the magnetic bearing atan2(m_y, m_x); adding the declination gives the true bearing. The innovation is wrapped
  to (-pi, pi] (the filter is handed a measurement unwrapped to within pi of the prediction), so the estimate
  crosses +-180 deg without a jump. A reading whose field strength is far from the expected one (a magnetic
  disturbance), or whose innovation is implausibly large, is rejected and counted (``mag_ok`` false).

The mock IMU (``drivers_mock.imu``) feeds it in the simulation and the Witmotion bridge (``drivers.witmotion``, its
``kalman`` heading) on the device's readings: one filter, imported by both, which import nothing of each other.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from sensing.angles import wrap_pi  # scalar, into (-pi, pi]


class HeadingFilter:
    def __init__(self, declination_rad: float, field_uT: float, *, gyro_noise: float = 0.002,
                 gyro_bias_drift: float = 0.004, mag_noise_rad: float = 0.02, field_tolerance: float = 0.15,
                 gate_sigma: float = 6.0):
        self.declination = declination_rad
        self.field = field_uT
        self.field_tolerance = field_tolerance
        self.gate_sigma = gate_sigma
        self.gyro_noise = gyro_noise
        # an uncorrected gyro bias of this size makes the heading drift; the filter lets the magnetometer pull it
        # back by treating the drift as a random walk of the bearing
        self.gyro_bias_drift = gyro_bias_drift
        kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
        kf.H = np.array([[1.0, 0.0]])
        kf.R = np.array([[mag_noise_rad ** 2]])
        self.kf = kf
        self.initialised = False
        self.mag_ok = False
        self.rejected = 0
        self.rejected_in_row = 0

    @property
    def bearing(self) -> float:
        return wrap_pi(float(self.kf.x[0, 0]))

    @property
    def yaw_rate(self) -> float:
        return float(self.kf.x[1, 0])

    @property
    def std(self) -> float:
        return math.sqrt(max(float(self.kf.P[0, 0]), 0.0))

    def reset(self) -> None:
        self.initialised = False

    def predict(self, gyro_z: float, dt: float) -> None:
        if not self.initialised or dt <= 0:
            return
        kf = self.kf
        kf.F = np.array([[1.0, 0.0], [0.0, 0.0]])
        kf.B = np.array([[-dt], [1.0]])
        s2 = self.gyro_noise ** 2
        kf.Q = np.array([[dt * dt * s2 + dt * self.gyro_bias_drift ** 2, -dt * s2], [-dt * s2, s2]])
        kf.predict(u=np.array([[gyro_z]]))
        kf.x[0, 0] = wrap_pi(kf.x[0, 0])

    def update_mag(self, mag_uT: np.ndarray) -> bool:
        """Corrects the bearing with one magnetometer reading (body frame, level vehicle); returns whether the
        reading was accepted."""
        mx, my = float(mag_uT[0]), float(mag_uT[1])
        strength = float(np.linalg.norm(mag_uT))
        if abs(strength - self.field) > self.field_tolerance * self.field or math.hypot(mx, my) < 1e-6:
            return self._reject()
        z = wrap_pi(math.atan2(my, mx) + self.declination)
        kf = self.kf
        if not self.initialised:
            kf.x = np.array([[z], [0.0]])
            kf.P = np.diag([float(kf.R[0, 0]), 0.05 ** 2])
            self.initialised = True
            self.mag_ok = True
            return True
        innov = wrap_pi(z - kf.x[0, 0])
        s = float(kf.P[0, 0] + kf.R[0, 0])
        if innov * innov > self.gate_sigma ** 2 * s and self.rejected_in_row < 50:
            return self._reject()
        # hand the filter the measurement unwrapped next to the prediction, so its plain subtraction is the
        # wrapped innovation
        kf.update(np.array([[kf.x[0, 0] + innov]]))
        kf.x[0, 0] = wrap_pi(kf.x[0, 0])
        self.rejected_in_row = 0
        self.mag_ok = True
        return True

    def _reject(self) -> bool:
        self.rejected += 1
        self.rejected_in_row += 1
        self.mag_ok = False
        return False
