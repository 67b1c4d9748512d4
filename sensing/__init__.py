"""Sensor processing shared by the simulated devices (``drivers_mock``) and the real bridges (``drivers``): both
import it, neither imports the other.

- ``angles``: angle wrapping (standard library only);
- ``heading_filter``: the Kalman heading filter on gyro and magnetometer (filterpy) that the mock IMU runs and the
  Witmotion bridge runs on the device's raw readings;
- ``ublox_wire``: the u-blox receiver's byte stream framed (UBX, NMEA, RTCM3), read by the GNSS bridge and by the
  emulated receiver.

This package imports nothing of the project's other packages.
"""
