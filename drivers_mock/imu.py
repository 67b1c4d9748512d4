"""Mock 9-axis IMU (a Witmotion HWT905): acceleration, angular rate and magnetic field from the true motion, and
a Kalman-filtered heading.

Synthesis from ``sim.pose`` (body frame x forward, y left, z up; the vehicle drives on level ground):

* accelerometer: specific force (dv/dt, v * omega, +g), plus a per-run bias and white noise;
* gyroscope: (0, 0, omega) plus a per-run bias that wanders slowly, and white noise;
* magnetometer: the world's geomagnetic field (declination, inclination, strength from the world file) rotated
  into the body frame, plus a residual hard-iron offset (calibration is never perfect: about a degree of heading
  error that depends on the heading) and noise.

Sensor trouble ``mag.disturbance`` (``--mag-disturbance`` or ``--sensor-trouble``): the field of the run's parked
cars, trucks and buses (``drivers_mock.magnetics``) adds to the geomagnetic one, so the reading bends as the
vehicle passes close to one. It is reported as it is: the heading filter sees what a real one would, a bias while
the change in strength stays within its tolerance, rejected readings (``mag_ok`` false, gyro only) beyond it.

``imu.raw`` is published at 100 Hz; ``imu.heading`` at 50 Hz from ``sensing.heading_filter``: the bearing
(clockwise from true north, declination applied) that the localization needs.

Run it as a process with ``python -m drivers_mock.imu`` (options: ``--help``).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from drivers_mock.cli_args import add_world_args, place_from_args, world_from_args
from drivers_mock.magnetics import MetalObjects
from drivers_mock.pose import pose_at
from drivers_mock.trouble import add_trouble_arg, of_device, run_effects
from drivers_mock.world import World
from bus.core import Core, Inputs, Out
from sensing.heading_filter import HeadingFilter
from units import NS

G = 9.80665
HEADING_EVERY = 2  # imu.heading at half the IMU rate


@dataclass(frozen=True)
class MagneticField:
    declination_deg: float
    inclination_deg: float
    total_uT: float

    @classmethod
    def of_world(cls, world: World) -> "MagneticField":
        return cls(world.declination_deg, world.inclination_deg, world.field_uT)

    def world_vector(self) -> np.ndarray:
        """(east, north, up) in uT: horizontal part toward magnetic north, dipping down by the inclination."""
        d, i = math.radians(self.declination_deg), math.radians(self.inclination_deg)
        h = self.total_uT * math.cos(i)
        return np.array([h * math.sin(d), h * math.cos(d), -self.total_uT * math.sin(i)])


@dataclass(frozen=True)
class ImuOptions:
    gyro_noise: float = 0.0015  # rad/s per sample
    gyro_bias_sigma: float = 0.003  # rad/s, drawn per run
    gyro_bias_walk: float = 2e-5  # rad/s per sqrt(s)
    accel_noise: float = 0.03  # m/s^2
    accel_bias_sigma: float = 0.05
    mag_noise: float = 0.25  # uT
    mag_hard_iron_sigma: float = 0.4  # uT, residual after calibration


class MockImu(Core):
    name = "mock_imu"
    inputs = {"pose": "sim.pose"}
    outputs = ("imu.raw", "imu.heading")
    rate_hz = 100.0

    def __init__(self, field: MagneticField, options: ImuOptions = ImuOptions(), seed: int = 0,
                 metal: MetalObjects | None = None):
        """``metal``: large metal objects whose field disturbs the magnetometer (None: an undisturbed field)."""
        super().__init__()
        self.field = field
        self.metal = metal
        self.opt = options
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x1A0]))
        o = options
        self.gyro_bias = self.rng.normal(0, o.gyro_bias_sigma, 3)
        self.accel_bias = self.rng.normal(0, o.accel_bias_sigma, 3)
        self.hard_iron = self.rng.normal(0, o.mag_hard_iron_sigma, 3)
        self.b_world = field.world_vector()
        self.filter = HeadingFilter(math.radians(field.declination_deg), field.total_uT,
                                    gyro_noise=o.gyro_noise, gyro_bias_drift=max(o.gyro_bias_sigma, 1e-4))
        self.last_ns: int | None = None
        self.last_pose_seq: int | None = None
        self.prev_v: tuple[int, float] | None = None  # (stamp, v) of the previous pose, for dv/dt
        self.accel_fwd = 0.0
        self.samples = 0

    def on_generation_change(self, input_name: str, old_gen, new_gen) -> None:
        self.prev_v = None  # a restarted plant: its speed history does not continue ours

    def _motion(self, pose_msg) -> None:
        """Forward acceleration from consecutive poses (the plant's speed is piecewise linear in time)."""
        if pose_msg.seq == self.last_pose_seq:
            return
        self.last_pose_seq = pose_msg.seq
        v, t = float(pose_msg["v_mps"]), pose_msg.stamp_ns
        if self.prev_v is not None and t > self.prev_v[0]:
            self.accel_fwd = (v - self.prev_v[1]) / ((t - self.prev_v[0]) / NS)
        self.prev_v = (t, v)

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        o = self.opt
        dt = 0.0 if self.last_ns is None else (now_ns - self.last_ns) / NS
        self.last_ns = now_ns
        pose_msg = inp.latest.get("pose")
        if pose_msg is None:
            self.note = "waiting for sim.pose"
            return []
        self._motion(pose_msg)
        p = pose_at(pose_msg, inp.wall_ns)
        if dt > 0:
            self.gyro_bias += o.gyro_bias_walk * math.sqrt(dt) * self.rng.standard_normal(3)
        gyro = np.array([0.0, 0.0, p.omega]) + self.gyro_bias + o.gyro_noise * self.rng.standard_normal(3)
        accel = np.array([self.accel_fwd, p.v * p.omega, G]) + self.accel_bias + \
            o.accel_noise * self.rng.standard_normal(3)
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        be, bn, bu = self.b_world if self.metal is None else self.b_world + self.metal.field_at(p.x, p.y)
        mag = np.array([be * c + bn * s, -be * s + bn * c, bu]) + self.hard_iron + \
            o.mag_noise * self.rng.standard_normal(3)
        out = [Out("imu.raw", {"accel_mps2": accel.tolist(), "gyro_radps": gyro.tolist(), "mag_uT": mag.tolist(),
                               "temperature_c": 28.0})]
        f = self.filter
        f.predict(float(gyro[2]), dt)
        self.samples += 1
        if self.samples % HEADING_EVERY == 0:
            f.update_mag(mag)
            if f.initialised:
                out.append(Out("imu.heading", {"bearing_rad": f.bearing, "yaw_rate_radps": f.yaw_rate,
                                               "std_rad": f.std, "mag_ok": bool(f.mag_ok)}))
            self.counters["mag_rejected"] = f.rejected
        self.note = f"bearing {math.degrees(f.bearing):.1f} deg" if f.initialised else "heading not initialised"
        return out


def add_args(p: argparse.ArgumentParser) -> None:
    add_world_args(p, condition=False)
    g = p.add_argument_group("mock IMU")
    g.add_argument("--gyro-bias", type=float, default=ImuOptions.gyro_bias_sigma,
                   help="standard deviation of the per-run gyro bias, rad/s")
    g.add_argument("--mag-noise", type=float, default=ImuOptions.mag_noise, help="magnetometer noise, uT")
    g.add_argument("--mag-disturbance", action="store_true",
                   help="parked cars and other large vehicles bend the magnetometer's reading")
    add_trouble_arg(g)


def metal_of_scene(scene, field: MagneticField, seed: int) -> MetalObjects:
    """The large metal objects of a run: the world's own vehicles and the run's parked ones."""
    return MetalObjects(list(scene.world.objects) + list(scene.placed), field.world_vector(), seed)


def build(args: argparse.Namespace) -> MockImu:
    opt = ImuOptions(gyro_bias_sigma=args.gyro_bias, mag_noise=args.mag_noise)
    world = world_from_args(args)
    field = MagneticField.of_world(world)
    own = frozenset({"mag.disturbance"}) if args.mag_disturbance else frozenset()
    metal = None
    if "disturbance" in of_device(run_effects(args, world, own), "mag"):
        # the scene only when needed: the parked cars are where every mock of the run places them
        metal = metal_of_scene(place_from_args(args).scene, field, args.run_seed)
    return MockImu(field, opt, seed=args.run_seed, metal=metal)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(MockImu.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
