"""Witmotion HWT905 bridge: ``python -m drivers.witmotion --port /dev/ttyUSB1 --baud auto``.

Publishes ``imu.raw`` (one message per output cycle of the device: acceleration m/s^2, angular rate rad/s,
magnetic field uT, temperature, and the device's own yaw in ``device_yaw_rad``) and ``imu.heading`` (at most
``--heading-hz``, 50 by default) from a heading filter -- the same keys and messages as the mock IMU.

Frames: ``drivers.witmotion_protocol``. Body frame: x forward, y left, z up; ``--axes`` says which signed device
axis each body axis is (default ``+x,+y,+z``: the device's X arrow forward, Z up; ``+y,-x,+z`` when its Y arrow
points forward). ``device_yaw_rad`` is the device's Euler yaw turned into the body's yaw (counter-clockwise about
body z, zero where the device puts it: magnetic north in its 9-axis algorithm, the power-on heading in 6-axis
mode); it is left out when the device is not mounted level (body z not +-device z).

The heading filter is pluggable (``--heading``): any object with ``update(imu_fields: dict, t_ns: int) ->
dict | None`` returning Heading fields (``bearing_rad``, ``yaw_rate_radps``, ``std_rad``, ``mag_ok``) and
``reset()``. ``kalman`` is the project's filterpy filter, ``sensing.heading_filter.HeadingFilter`` (the one
the mock IMU runs), fed as the mock feeds it (``KalmanHeading``: gyro prediction every sample, magnetometer update
every second sample; ``--declination-deg`` or the ``declination_deg`` of a ``--site-file``, ``--field-uT`` learnt by
default, ``--field-tolerance``);
``device`` uses the HWT905's own fused yaw (``DeviceYawHeading``); ``auto`` (default) takes ``kalman`` when it is
importable, else ``device``. Samples that arrive in one burst get times spread back to the previous sample, so
the filter's dt stays right.

A silent device (no valid frame for 1 s: no byte, or bytes that never parse, as at a wrong baud rate) or a port
that is down: ``degraded`` with the reason, nothing published (the consumers see both keys go stale); the port is
re-opened after 3 s without a valid frame and, with ``--baud auto``, the rates are probed again.
"""

from __future__ import annotations

import argparse
import json
import logging
import math

import numpy as np

from bus.core import Inputs, Out
from bus.shell import node_main

from drivers.common import BridgeCore, Reaction, add_port_args, parse_baud
from drivers.link import Chunk, LinkStatus, SerialLink
from drivers import witmotion_protocol as P
from units import NS

log = logging.getLogger(__name__)


class DeviceYawHeading:
    """Heading from the device's own fused yaw: bearing = wrap(offset - yaw) (bearing is clockwise from north,
    yaw counter-clockwise), yaw rate = body gyro z. ``std_rad`` is the nominal accuracy of the HWT905's fused yaw
    (Witmotion quotes ~1 deg static); ``mag_ok`` says the field magnitude is plausible (10-100 uT)."""

    name = "device"

    def __init__(self, offset_rad: float = 0.0, std_rad: float = math.radians(1.0)):
        self.offset = offset_rad
        self.std = std_rad

    def reset(self) -> None:
        pass

    def update(self, imu: dict, t_ns: int) -> dict | None:
        yaw = imu.get("device_yaw_rad")
        if yaw is None:
            return None
        mag = imu.get("mag_uT") or (0.0, 0.0, 0.0)
        norm = math.sqrt(sum(v * v for v in mag))
        return {"bearing_rad": P.wrap_pi(self.offset - yaw), "yaw_rate_radps": float(imu["gyro_radps"][2]),
                "std_rad": self.std, "mag_ok": 10.0 <= norm <= 100.0}


class KalmanHeading:
    """The project's filterpy heading filter (``sensing.heading_filter.HeadingFilter``, the one the mock IMU
    runs) fed the way the mock IMU feeds it: a gyro prediction at every sample, a magnetometer update (and a
    heading out) at every ``mag_every``-th sample once the filter has initialised from the magnetometer.

    ``field_uT`` is the site's field strength the filter gates magnetometer readings with (a reading more than
    ``field_tolerance`` off it counts as disturbed); None = learn it as the median strength of the first
    ``learn`` readings (a real vehicle's field differs from the map's with its own iron)."""

    name = "kalman"

    def __init__(self, declination_rad: float = 0.0, field_uT: float | None = None, *, field_tolerance: float = 0.15,
                 mag_every: int = 2, learn: int = 25, **filter_kw):
        from sensing.heading_filter import HeadingFilter  # noqa: F401  (fails early when absent)

        self.declination = declination_rad
        self.field = field_uT
        self.field_tolerance = field_tolerance
        self.mag_every = max(1, int(mag_every))
        self.learn = learn
        self.filter_kw = filter_kw
        self.f = None
        self._norms: list[float] = []
        self._last_t: int | None = None
        self._n = 0
        if field_uT is not None:
            self._make(field_uT)

    def _make(self, field: float) -> None:
        from sensing.heading_filter import HeadingFilter

        self.f = HeadingFilter(self.declination, field, field_tolerance=self.field_tolerance, **self.filter_kw)

    def reset(self) -> None:
        if self.f is not None:
            self.f.reset()
        self._last_t = None

    def update(self, imu: dict, t_ns: int) -> dict | None:
        mag = imu.get("mag_uT") or (0.0, 0.0, 0.0)
        if self.f is None:
            norm = math.sqrt(sum(v * v for v in mag))
            if norm > 1.0:
                self._norms.append(norm)
            if len(self._norms) < self.learn:
                return None
            self._norms.sort()
            self._make(self._norms[len(self._norms) // 2])
        f = self.f
        dt = 0.0 if self._last_t is None else (t_ns - self._last_t) / NS
        self._last_t = t_ns
        f.predict(float(imu["gyro_radps"][2]), dt)
        self._n += 1
        if self._n % self.mag_every:
            return None
        f.update_mag(np.asarray(mag, dtype=float))
        if not f.initialised:
            return None
        return {"bearing_rad": f.bearing, "yaw_rate_radps": f.yaw_rate, "std_rad": f.std, "mag_ok": bool(f.mag_ok)}

    @property
    def rejected(self) -> int:
        return 0 if self.f is None else int(self.f.rejected)


def load_heading_filter(kind: str = "auto", *, bearing_offset_rad: float = 0.0, declination_rad: float = 0.0,
                        field_uT: float | None = None, field_tolerance: float = 0.15):
    """``kalman``: the project's filter (``KalmanHeading``); ``device``: ``DeviceYawHeading``; ``auto``: kalman
    when ``sensing.heading_filter`` imports, else device."""
    if kind not in ("auto", "kalman", "device"):
        raise ValueError(f"--heading {kind!r}: auto, kalman or device")
    if kind in ("auto", "kalman"):
        try:
            return KalmanHeading(declination_rad, field_uT, field_tolerance=field_tolerance)
        except ImportError as e:
            if kind == "kalman":
                raise ValueError(f"--heading kalman: the project's heading filter is not importable ({e})") from None
            log.warning("the project's heading filter is not importable (%s); using the device's own yaw", e)
    return DeviceYawHeading(bearing_offset_rad)


class WitmotionCore(BridgeCore):
    name = "imu"
    inputs: dict = {}
    outputs = ("imu.raw", "imu.heading")
    rate_hz = 100.0

    def __init__(self, link, *, axes: str = "+x,+y,+z", mag_scale_uT: float = 0.1, heading=None,
                 heading_hz: float = 50.0, silent_s: float = 1.0):
        self.silent_s = silent_s
        super().__init__(link)
        self.axes = P.AxisMap(axes)
        self.parser = P.FrameParser()
        self.assembler = P.SampleAssembler(mag_scale_uT)
        self.heading = heading if heading is not None else DeviceYawHeading()
        self.heading_period_ns = int(NS / heading_hz) if heading_hz > 0 else 0
        self._last_heading_ns: int | None = None
        self._prev_sample: tuple[int, int] | None = None
        self.samples = 0

    def imu_fields(self, s: P.Sample) -> dict:
        f = {"accel_mps2": self.axes.vec(s.accel_mps2), "gyro_radps": self.axes.vec(s.gyro_radps),
             "mag_uT": self.axes.vec(s.mag_uT) if s.mag_uT is not None else [0.0, 0.0, 0.0]}
        if s.temperature_c is not None:
            f["temperature_c"] = float(s.temperature_c)
        if s.angles_rad is not None:
            yaw = self.axes.yaw(s.angles_rad[2])
            if yaw is not None:
                f["device_yaw_rad"] = yaw
        return f

    def _times(self, n: int, mono_ns: int, wall_ns: int) -> tuple[list[int], list[int]]:
        """Sample times for ``n`` samples completed by one chunk: spread evenly back to the previous sample (a
        burst after a delay keeps its real spacing for the filter's dt) or, after a gap or at the start, at the
        nominal 10 ms apart, the last at the chunk's arrival."""
        if n == 0:
            return [], []
        prev = self._prev_sample
        if prev is not None and 0 < mono_ns - prev[0] <= 0.25 * NS:
            step_m, step_w = (mono_ns - prev[0]) / n, (wall_ns - prev[1]) / n
        else:
            step_m = step_w = 0.01 * NS
        monos = [int(mono_ns - (n - 1 - k) * step_m) for k in range(n)]
        walls = [int(wall_ns - (n - 1 - k) * step_w) for k in range(n)]
        self._prev_sample = (monos[-1], walls[-1])
        return monos, walls

    def react(self, inp: Inputs, now_ns: int, st: LinkStatus, chunks: list[Chunk]) -> Reaction:
        if self.check_link(st, now_ns):
            self.heading.reset()
            self._last_heading_ns = None
        outs: list[Out] = []
        for ch in chunks:
            frames = list(self.parser.feed(ch.data))
            if frames:
                self.frame_seen(ch.mono_ns)
            samples = [x for x in (self.assembler.add(fr) for fr in frames) if x is not None]
            for s, mono, wall in zip(samples, *self._times(len(samples), ch.mono_ns, ch.wall_ns)):
                self.samples += 1
                fields = self.imu_fields(s)
                outs.append(Out("imu.raw", fields, stamp_ns=wall))
                h = self.heading.update(fields, mono)
                if h is not None and (self._last_heading_ns is None or
                                      mono - self._last_heading_ns >= self.heading_period_ns * 0.9):
                    self._last_heading_ns = mono
                    outs.append(Out("imu.heading", h, stamp_ns=wall))
        c = self.counters
        c.update({f"parse.{k}": v for k, v in self.parser.counters().items()})
        c["samples"] = self.samples
        c["incomplete_cycles"] = self.assembler.incomplete
        if getattr(self.heading, "rejected", 0):
            c["heading.mag_rejected"] = self.heading.rejected
        if self.assembler.mag_carried:
            c["mag_carried"] = self.assembler.mag_carried
        baud = f" at {st.baud} baud" if st.baud else ""
        self.note = (self.link_reason or
                     f"HWT905{baud}, {self.samples} samples, heading: {getattr(self.heading, 'name', '?')}")
        return Reaction(outs)  # the HWT905 is only read: nothing to write


def site_declination_deg(path: str) -> float:
    """The ``declination_deg`` of a site file (a JSON object: a site survey's, or the simulated world's from
    ``deepipc world --export-site``); ValueError naming the file and what is wrong with it."""
    try:
        doc = json.loads(open(path, encoding="utf-8").read())
    except OSError as e:
        raise ValueError(f"--site-file {path}: cannot read it: {e.strerror or e}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"--site-file {path}: not JSON: {e}") from None
    d = doc.get("declination_deg") if isinstance(doc, dict) else None
    if isinstance(d, bool) or not isinstance(d, (int, float)) or not -180.0 <= d <= 180.0:
        raise ValueError(f"--site-file {path}: expected a JSON object with declination_deg, degrees east "
                         f"(-180 to 180), got {d!r}")
    return float(d)


def add_args(p: argparse.ArgumentParser) -> None:
    add_port_args(p, default_port="/dev/ttyUSB1", default_baud=9600,
                  baud_help="9600 (factory default), 115200, or auto (probe both at every open)", allow_auto=True)
    g = p.add_argument_group("HWT905")
    g.add_argument("--axes", default="+x,+y,+z",
                   help="body x,y,z (forward, left, up) as signed device axes (default +x,+y,+z)")
    g.add_argument("--mag-scale-uT", type=float, default=0.1, help="uT per magnetometer count (default 0.1 = mG)")
    g.add_argument("--heading", choices=("auto", "kalman", "device"), default="auto",
                   help="heading filter: the project's Kalman filter, the device's own yaw, or auto")
    g.add_argument("--declination-deg", type=float, default=0.0,
                   help="kalman: magnetic declination of the site, east positive (default 0)")
    g.add_argument("--site-file", default=None, metavar="FILE",
                   help="kalman: take the declination from FILE's declination_deg (JSON; the simulated world's: "
                        "deepipc world --export-site) instead of --declination-deg")
    g.add_argument("--field-uT", default="auto",
                   help="kalman: field strength the magnetometer is gated with, uT, or auto (learn it; default)")
    g.add_argument("--field-tolerance", type=float, default=0.15,
                   help="kalman: a reading this far (fraction) off the field strength is a disturbance (0.15)")
    g.add_argument("--bearing-offset-deg", type=float, default=0.0,
                   help="device heading only: bearing when the device yaw reads 0 (declination, mounting)")
    g.add_argument("--heading-hz", type=float, default=50.0, help="imu.heading rate limit (default 50)")


def build(args: argparse.Namespace) -> WitmotionCore:
    bauds = parse_baud(args.baud, allowed=P.BAUDS, auto=(115200, 9600))
    axes = P.AxisMap(args.axes).spec  # validate before opening anything
    field = None if str(args.field_uT).lower() == "auto" else float(args.field_uT)
    declination = site_declination_deg(args.site_file) if args.site_file else args.declination_deg
    heading = load_heading_filter(args.heading, bearing_offset_rad=math.radians(args.bearing_offset_deg),
                                  declination_rad=math.radians(declination), field_uT=field,
                                  field_tolerance=args.field_tolerance)
    link = SerialLink(args.port, bauds if len(bauds) > 1 else bauds[0], probe=P.probe if len(bauds) > 1 else None,
                      reopen_after_s=args.reopen_after_s or None, name="imu").start()
    log.info("HWT905 on %s at %s baud, axes %s, heading %s, declination %.2f deg%s", args.port, link.status().baud,
             axes, getattr(heading, "name", type(heading).__name__), declination,
             f" (from {args.site_file})" if args.site_file else "")
    return WitmotionCore(link, axes=axes, mag_scale_uT=args.mag_scale_uT, heading=heading,
                         heading_hz=args.heading_hz, silent_s=args.silent_s)


def main(argv: list[str] | None = None) -> int:
    return node_main("imu", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
