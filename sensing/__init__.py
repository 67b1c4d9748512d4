"""Sensor processing shared by the simulated devices (``drivers_mock``) and the real bridges (``drivers``): both
import it, neither imports the other.

- ``angles``: angle wrapping (standard library only);
- ``heading_filter``: the Kalman heading filter on gyro and magnetometer (filterpy) that the mock IMU runs and the
  Witmotion bridge runs on the device's raw readings.

This package imports nothing of the project's other packages.
"""
