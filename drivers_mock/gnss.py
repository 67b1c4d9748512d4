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

Sensor trouble (``drivers_mock.trouble``: ``--gnss-trouble float,dropout,multipath`` or ``--sensor-trouble``), each
more likely where buildings hide the sky (``drivers_mock.sky``: the fraction ``b`` of the sky they block), drawn
from its own noise stream of the run seed (so a run without it is the run of before):

* ``float``: float episodes (quality 5) of 3-10 s, starting ``float_rate_per_s + float_rate_blocked * b`` times a
  second: RTK loses its fix when too few satellites are seen;
* ``dropout``: outages of 1-4 s, ``dropout_rate_per_s + dropout_rate_blocked * b`` a second, half of them "no fix"
  messages and half no message at all;
* ``multipath``: a reflected signal pulls the position 1-4 m aside for 0.5-3 s, starting
  ``multipath_rate_blocked * (b - open_sky)`` times a second, never under an open sky (``b <= open_sky``). The
  receiver says so: the fix drops to float and ``h_acc_m`` covers the jump.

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
from drivers_mock.sky import SkyView
from drivers_mock.trouble import (EFFECTS, add_trouble_arg, check_device_effects, device_option_type, of_device,
                                  run_effects)
from drivers_mock.world import World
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
    trouble: frozenset[str] = frozenset()  # of "float", "dropout", "multipath"
    float_rate_per_s: float = 0.005
    float_rate_blocked: float = 0.5
    dropout_rate_per_s: float = 0.003
    dropout_rate_blocked: float = 0.1
    open_sky: float = 0.03  # the blocked fraction of the sky below which no multipath jump happens
    multipath_rate_blocked: float = 2.0

    def __post_init__(self) -> None:
        check_device_effects("gnss", self.trouble, "GNSS")


class MockGnss(Core):
    name = "mock_gnss"
    inputs = {"pose": "sim.pose"}
    outputs = ("gnss.fix",)
    rate_hz = 10.0

    def __init__(self, origin: GeoOrigin, options: GnssOptions = GnssOptions(), seed: int = 0,
                 sky: SkyView | None = None):
        super().__init__()
        if options.trouble and sky is None:
            raise ValueError("GNSS trouble needs the world's buildings (a SkyView)")
        self.origin = origin
        self.opt = options
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6255]))
        # trouble draws from a stream of its own: the noise of a run without trouble stays what it was
        self.trouble_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7B0B]))
        self.sky = sky
        self.float_until_ns = -1
        self.trouble_outage_until_ns = -1
        self.trouble_outage_silent = False
        self.jump = np.zeros(2)
        self.jump_until_ns = -1
        self.wander = np.zeros(3)  # east, north, up
        self.last_ns: int | None = None
        self.outage_until_ns = -1
        self.num_sv = 22

    def _error(self, dt: float, floating: bool) -> np.ndarray:
        o = self.opt
        sigma = o.float_sigma_m if floating else o.sigma_wander_m
        tau = 30.0 if floating else o.tau_s
        a = math.exp(-dt / tau) if dt > 0 else 1.0
        scale = np.array([1.0, 1.0, 1.5]) * sigma  # vertical is worse, as always with GNSS
        self.wander = a * self.wander + math.sqrt(1 - a * a) * scale * self.rng.standard_normal(3)
        white = np.array([1.0, 1.0, 1.5]) * o.sigma_white_m * self.rng.standard_normal(3)
        return self.wander + white

    def _trouble(self, x: float, y: float, dt: float, now_ns: int) -> float:
        """Starts and ends this instant's trouble episodes at (x, y); returns the blocked fraction of the sky."""
        o, r = self.opt, self.trouble_rng
        b = self.sky.blocked(x, y)
        # one fixed set of draws per step, whatever happens: the episodes of a run depend only on where it drove
        u_float, u_drop, u_jump, length, angle, size = r.random(6)
        if "float" in o.trouble and now_ns >= self.float_until_ns and \
                _starts(u_float, o.float_rate_per_s + o.float_rate_blocked * b, dt):
            self.float_until_ns = now_ns + int((3 + 7 * length) * NS)
            self.counters["float_episodes"] += 1
        if "dropout" in o.trouble and now_ns >= self.trouble_outage_until_ns and \
                _starts(u_drop, o.dropout_rate_per_s + o.dropout_rate_blocked * b, dt):
            self.trouble_outage_until_ns = now_ns + int((1 + 3 * length) * NS)
            self.trouble_outage_silent = angle < 0.5
            self.counters["dropouts"] += 1
        if "multipath" in o.trouble and now_ns >= self.jump_until_ns and b > o.open_sky and \
                _starts(u_jump, o.multipath_rate_blocked * (b - o.open_sky), dt):
            m = 1 + 3 * size
            self.jump = m * np.array([math.cos(2 * math.pi * angle), math.sin(2 * math.pi * angle)])
            self.jump_until_ns = now_ns + int((0.5 + 2.5 * length) * NS)
            self.counters["multipath_jumps"] += 1
        return b

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        o = self.opt
        dt = 0.0 if self.last_ns is None else (now_ns - self.last_ns) / NS
        self.last_ns = now_ns
        pose = inp.latest.get("pose")
        p = pose_at(pose, inp.wall_ns) if pose is not None else None
        blocked = self._trouble(p.x, p.y, dt, now_ns) if o.trouble and p is not None else 0.0
        jumping = now_ns < self.jump_until_ns
        floating = o.float_fix or now_ns < self.float_until_ns or jumping
        err = self._error(dt, floating)
        self.num_sv = int(np.clip(self.num_sv + self.rng.integers(-1, 2) * (self.rng.random() < 0.05), 16, 28))
        if o.dropout_per_min > 0 and now_ns >= self.outage_until_ns and dt > 0:
            if self.rng.random() < 1 - math.exp(-o.dropout_per_min / 60 * dt):
                self.outage_until_ns = now_ns + int(o.dropout_s * NS)
                self.counters["dropouts"] += 1
        trouble_outage = now_ns < self.trouble_outage_until_ns
        if now_ns < self.outage_until_ns or trouble_outage or pose is None:
            self.note = "no fix (outage)" if pose is not None else "no fix (waiting for sim.pose)"
            if pose is not None and (self.trouble_outage_silent if trouble_outage else o.dropout_silent):
                return []
            return [Out("gnss.fix", {"lat_deg": math.nan, "lon_deg": math.nan, "alt_m": math.nan, "fix_quality": 0,
                                     "rtk": "none", "h_acc_m": math.nan, "v_acc_m": math.nan, "num_sv": 0},
                        valid=False)]
        ca, sa = math.cos(p.yaw), math.sin(p.yaw)
        ax = p.x + o.antenna_forward_m * ca - o.antenna_left_m * sa
        ay = p.y + o.antenna_forward_m * sa + o.antenna_left_m * ca
        if jumping:
            ax, ay = ax + self.jump[0], ay + self.jump[1]
        lat, lon = self.origin.to_latlon(np.array([ax + err[0], ay + err[1]]))
        per_axis = math.hypot(o.float_sigma_m if floating else o.sigma_wander_m, o.sigma_white_m)
        h_acc = per_axis * math.sqrt(2) * float(self.rng.uniform(0.9, 1.1))  # the receiver's own estimate
        if jumping:  # the receiver sees the reflection's inconsistency: its accuracy estimate covers the jump
            h_acc += float(np.hypot(*self.jump))
        sv = max(4, round(self.num_sv * (1 - blocked)))  # the satellites the buildings hide are not tracked
        self.note = f"{'float' if floating else 'fixed'}, {sv} SV" + (
            f", sky {100 * blocked:.0f}% blocked" if o.trouble else "")
        return [Out("gnss.fix", {
            "lat_deg": float(lat), "lon_deg": float(lon),
            "alt_m": self.origin.alt_m + o.antenna_height_m + float(err[2]),
            "fix_quality": 5 if floating else 4, "rtk": "float" if floating else "fixed",
            "h_acc_m": round(h_acc, 4), "v_acc_m": round(1.5 * h_acc, 4), "num_sv": sv,
            "hdop": round(12.0 / sv, 2),
        })]


def _starts(u: float, rate_per_s: float, dt: float) -> bool:
    """Whether a Poisson process of this rate has an event within dt, given a uniform draw u."""
    return dt > 0 and u < 1 - math.exp(-rate_per_s * dt)


def add_args(p: argparse.ArgumentParser) -> None:
    add_world_args(p, condition=False)
    g = p.add_argument_group("mock GNSS")
    g.add_argument("--float-fix", action="store_true", help="an RTK float solution instead of fixed")
    g.add_argument("--dropout-per-min", type=float, default=0.0, help="outages per minute (default 0)")
    g.add_argument("--dropout-s", type=float, default=3.0, help="length of an outage (default 3 s)")
    g.add_argument("--dropout-silent", action="store_true",
                   help="publish nothing during an outage instead of 'no fix' messages")
    g.add_argument("--gnss-trouble", metavar="EFFECTS", type=device_option_type("gnss"), default="",
                   help=f"trouble near buildings, comma-separated: {', '.join(EFFECTS['gnss'])} or all "
                        "(default: none)")
    add_trouble_arg(g)


def options_from_args(args: argparse.Namespace, world: World) -> GnssOptions:
    """The options of ``args``; the trouble is the run's (the options', and the world's scenario)."""
    trouble = of_device(run_effects(args, world, args.gnss_trouble), "gnss")
    return GnssOptions(float_fix=args.float_fix, dropout_per_min=args.dropout_per_min, dropout_s=args.dropout_s,
                       dropout_silent=args.dropout_silent, trouble=trouble)


def build(args: argparse.Namespace) -> MockGnss:
    world = world_from_args(args)
    opt = options_from_args(args, world)
    return MockGnss(world.origin, opt, seed=args.run_seed, sky=SkyView(world) if opt.trouble else None)


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main(MockGnss.name, build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
