"""Mock RTK-GNSS receiver (a u-blox ZED-F9P's fixes): latitude/longitude of the true pose with RTK noise, 10 Hz.

Position error is what an RTK receiver shows: a slowly wandering part (first-order Gauss-Markov, correlation time
``tau_s``) plus white noise, per axis; with the defaults an RTK-fixed solution scatters by about 1 cm per axis
(1.4 cm horizontal), as the paper's "1 cm" RTK. ``h_acc_m``/``v_acc_m`` report the receiver's own accuracy
estimate, ``fix_quality`` and ``rtk`` follow NMEA GGA / UBX conventions (4 / fixed, 5 / float, 0 / none).

Degradation for tests and robustness studies:

* ``float_fix``: an RTK float solution (quality 5), decimetre-level wandering error;
* ``dropout_per_min`` / ``dropout_s``: outages starting at random (Poisson) and lasting ``dropout_s``; during one
  the receiver reports "no fix" (quality 0, NaN position, ``valid`` false) or, with ``dropout_silent``, publishes
  nothing at all (a cable pulled).

Run it as a process with ``python -m drivers_mock.gnss`` (options: ``--help``).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np

from drivers_mock.cli_args import add_world_args, world_from_args
from drivers_mock.geo import GeoOrigin
from drivers_mock.pose import pose_at
from bus.core import Core, Inputs, Out
from units import NS


@dataclass(frozen=True)
class GnssOptions:
    sigma_wander_m: float = 0.007  # per axis, Gauss-Markov part (RTK fixed)
    sigma_white_m: float = 0.007  # per axis, white part
    tau_s: float = 5.0
    float_fix: bool = False
    float_sigma_m: float = 0.25  # per axis, wandering part of a float solution
    dropout_per_min: float = 0.0
    dropout_s: float = 3.0
    dropout_silent: bool = False
    antenna_forward_m: float = 0.0  # antenna position relative to the vehicle's reference point
    antenna_left_m: float = 0.0
    antenna_height_m: float = 1.3


class MockGnss(Core):
    name = "mock_gnss"
    inputs = {"pose": "sim.pose"}
    outputs = ("gnss.fix",)
    rate_hz = 10.0

    def __init__(self, origin: GeoOrigin, options: GnssOptions = GnssOptions(), seed: int = 0):
        super().__init__()
        self.origin = origin
        self.opt = options
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6255]))
        self.wander = np.zeros(3)  # east, north, up
        self.last_ns: int | None = None
        self.outage_until_ns = -1
        self.num_sv = 22

    def _error(self, dt: float) -> np.ndarray:
        o = self.opt
        sigma = o.float_sigma_m if o.float_fix else o.sigma_wander_m
        tau = 30.0 if o.float_fix else o.tau_s
        a = math.exp(-dt / tau) if dt > 0 else 1.0
        scale = np.array([1.0, 1.0, 1.5]) * sigma  # vertical is worse, as always with GNSS
        self.wander = a * self.wander + math.sqrt(1 - a * a) * scale * self.rng.standard_normal(3)
        white = np.array([1.0, 1.0, 1.5]) * o.sigma_white_m * self.rng.standard_normal(3)
        return self.wander + white

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        o = self.opt
        dt = 0.0 if self.last_ns is None else (now_ns - self.last_ns) / NS
        self.last_ns = now_ns
        err = self._error(dt)
        self.num_sv = int(np.clip(self.num_sv + self.rng.integers(-1, 2) * (self.rng.random() < 0.05), 16, 28))
        if o.dropout_per_min > 0 and now_ns >= self.outage_until_ns and dt > 0:
            if self.rng.random() < 1 - math.exp(-o.dropout_per_min / 60 * dt):
                self.outage_until_ns = now_ns + int(o.dropout_s * NS)
                self.counters["dropouts"] += 1
        pose = inp.latest.get("pose")
        if now_ns < self.outage_until_ns or pose is None:
            self.note = "no fix (outage)" if pose is not None else "no fix (waiting for sim.pose)"
            if pose is not None and o.dropout_silent:
                return []
            return [Out("gnss.fix", {"lat_deg": math.nan, "lon_deg": math.nan, "alt_m": math.nan, "fix_quality": 0,
                                     "rtk": "none", "h_acc_m": math.nan, "v_acc_m": math.nan, "num_sv": 0},
                        valid=False)]
        p = pose_at(pose, inp.wall_ns)
        ca, sa = math.cos(p.yaw), math.sin(p.yaw)
        ax = p.x + o.antenna_forward_m * ca - o.antenna_left_m * sa
        ay = p.y + o.antenna_forward_m * sa + o.antenna_left_m * ca
        lat, lon = self.origin.to_latlon(np.array([ax + err[0], ay + err[1]]))
        per_axis = math.hypot(o.float_sigma_m if o.float_fix else o.sigma_wander_m, o.sigma_white_m)
        h_acc = per_axis * math.sqrt(2) * float(self.rng.uniform(0.9, 1.1))  # the receiver's own estimate
        self.note = f"{'float' if o.float_fix else 'fixed'}, {self.num_sv} SV"
        return [Out("gnss.fix", {
            "lat_deg": float(lat), "lon_deg": float(lon),
            "alt_m": self.origin.alt_m + o.antenna_height_m + float(err[2]),
            "fix_quality": 5 if o.float_fix else 4, "rtk": "float" if o.float_fix else "fixed",
            "h_acc_m": round(h_acc, 4), "v_acc_m": round(1.5 * h_acc, 4), "num_sv": self.num_sv,
            "hdop": round(12.0 / self.num_sv, 2),
        })]


def add_args(p: argparse.ArgumentParser) -> None:
    add_world_args(p, condition=False)
    g = p.add_argument_group("mock GNSS")
    g.add_argument("--float-fix", action="store_true", help="an RTK float solution instead of fixed")
    g.add_argument("--dropout-per-min", type=float, default=0.0, help="outages per minute (default 0)")
    g.add_argument("--dropout-s", type=float, default=3.0, help="length of an outage (default 3 s)")
    g.add_argument("--dropout-silent", action="store_true",
                   help="publish nothing during an outage instead of 'no fix' messages")


def options_from_args(args: argparse.Namespace) -> GnssOptions:
    return GnssOptions(float_fix=args.float_fix, dropout_per_min=args.dropout_per_min, dropout_s=args.dropout_s,
                       dropout_silent=args.dropout_silent)


def build(args: argparse.Namespace) -> MockGnss:
    return MockGnss(world_from_args(args).origin, options_from_args(args), seed=args.run_seed)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(MockGnss.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
