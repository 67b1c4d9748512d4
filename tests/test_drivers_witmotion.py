"""Witmotion HWT905 bridge: the frame parser under garbage, partial frames and bad sums; units and axes; cycles
into samples; baud probing; the core on a scripted link and on a fake HWT905 on a pty."""

from __future__ import annotations

import math
import random
import time

import pytest

from bus.core import CoreRunner
from bus.lockstep import decoded

pytest.importorskip("serial")  # pyserial: the test extras

from drivers import witmotion_protocol as P
from drivers.link import ScriptedLink, SerialLink, chunks_of
from drivers.witmotion import DeviceYawHeading, KalmanHeading, WitmotionCore, load_heading_filter
from procs.drv_fakes import FakeHwt905, hwt905_group
from units import NS_PER_MS as MS


def _group(k: int) -> bytes:
    return hwt905_group(accel_g=(0.1 * (k % 5), -0.2, 0.98), gyro_dps=(1.0, -2.0, 10.0 + k),
                        angle_deg=(1.5, -2.5, (k * 3.0) % 360 - 180), mag_raw=(300 + k, -100, -450),
                        temperature_c=31.25)


def test_values_and_units_of_one_cycle():
    p, a = P.FrameParser(), P.SampleAssembler(mag_scale_uT=0.1)
    samples = [s for fr in p.feed(_group(0) + _group(1) + _group(2)) for s in [a.add(fr)] if s]
    s = samples[0]
    assert s.accel_mps2[0] == pytest.approx(0.0, abs=0.01) and s.accel_mps2[2] == pytest.approx(0.98 * 9.80665, 1e-3)
    assert s.gyro_radps[2] == pytest.approx(math.radians(10.0), abs=1e-3)
    assert s.angles_rad[0] == pytest.approx(math.radians(1.5), abs=1e-4)
    assert s.angles_rad[2] == pytest.approx(math.radians(-180.0), abs=1e-4)
    assert s.mag_uT == pytest.approx((30.0, -10.0, -45.0))
    assert s.temperature_c == pytest.approx(31.25)
    assert s.kinds == (0x51, 0x52, 0x53, 0x54)
    # After the first repeat the cycle's last type is known: samples come out as soon as it arrives.
    assert len(samples) == 3 and a.last_kind == 0x54 and p.bad_checksum == 0


def test_parser_recovers_from_garbage_partial_frames_and_bad_sums():
    rng = random.Random(5)
    good = [_group(k) for k in range(200)]
    stream = bytearray()
    corrupted = 0
    for k, g in enumerate(good):
        g = bytearray(g)
        if k % 17 == 3:
            g[11 + 5] ^= 0xFF  # a bad sum in the gyro frame
            corrupted += 1
        if k % 13 == 5:
            stream += bytes(rng.randrange(256) for _ in range(rng.randint(1, 30)))  # line noise
        if k % 29 == 7:
            stream += g[:7]  # a partial frame: the device restarted mid-frame
            stream += b"\x55\x55\x53"
        stream += g
    p, a = P.FrameParser(), P.SampleAssembler()
    samples = []
    for piece in chunks_of(bytes(stream), [1, 2, 3, 5, 8, 13, 64]):
        for fr in p.feed(piece):
            s = a.add(fr)
            if s is not None:
                samples.append(s)
    assert p.bad_checksum >= corrupted and p.resyncs > 10 and p.skipped > 0
    # Every cycle whose accel and gyro survived is there, values exact.
    assert len(samples) >= 200 - corrupted - 15
    for s in samples:
        assert -1.0 < s.accel_mps2[1] / 9.80665 + 0.2 < 1.0
        assert s.temperature_c == pytest.approx(31.25)
    yaws = sorted({round(math.degrees(s.angles_rad[2])) for s in samples if s.angles_rad})
    assert len(yaws) > 100


def test_a_0x55_inside_data_does_not_fake_a_frame_after_garbage():
    # values chosen so that the data bytes hold 0x55 0x51 ... with a consistent sum inside the frame
    inner = P.make_frame(0x51, (0x5155, 0x0000, 0x0000, 0x0000))
    stream = b"\x01\x02" + inner + _group(0) + _group(1)
    p = P.FrameParser()
    kinds = [fr.kind for fr in p.feed(stream)]
    assert kinds[0] == 0x51 and len(kinds) == 9


def test_axis_mapping_and_yaw():
    ident = P.AxisMap("+x,+y,+z")
    assert ident.vec([1, 2, 3]) == [1, 2, 3] and ident.yaw(0.3) == pytest.approx(0.3)
    ymount = P.AxisMap("+y,-x,+z")  # the device's Y arrow points forward, its X to the right
    assert ymount.vec([1, 2, 3]) == [2, -1, 3]
    assert ymount.yaw(0.0) == pytest.approx(math.pi / 2)  # body x is the device's y: 90 deg ccw of device x
    flipped = P.AxisMap("+x,-y,-z")  # upside down
    assert flipped.vec([1, 2, 3]) == [1, -2, -3] and flipped.yaw(0.2) == pytest.approx(0.2)
    assert P.AxisMap("+z,+y,-x").yaw(0.1) is None  # not level: no yaw
    for bad in ("+x,+x,+z", "x,y,z", "+x,+y", "+x,+y,-z"):
        with pytest.raises(ValueError):
            P.AxisMap(bad)


def test_baud_probe():
    assert P.probe(_group(0) + _group(1))
    assert not P.probe(bytes(random.Random(1).randrange(256) for _ in range(500)))


def test_baud_auto_picks_the_rate_that_gives_valid_frames():
    class FakePort:
        def __init__(self, baud):
            self.baud = baud
            self.in_waiting = 0
            self.k = 0

        def read(self, n):
            time.sleep(0.002)
            self.k += 1
            if self.baud == 115200:
                return _group(self.k)
            return bytes([0xFF, 0x00, 0x55, 0x13] * 8)  # what a wrong rate looks like: no valid frame

        def reset_input_buffer(self):
            pass

        def write(self, b):
            return len(b)

        def close(self):
            pass

    opened = []

    def opener(port, baud, **kw):
        opened.append(baud)
        return FakePort(baud)

    link = SerialLink("fake", [9600, 115200], probe=P.probe, probe_s=0.2, opener=opener, name="t").start()
    try:
        assert link.status().baud == 115200 and opened[:2] == [9600, 115200]
        time.sleep(0.05)
        assert link.poll()
    finally:
        link.close()


def _rig(**kw):
    link = ScriptedLink()
    core = WitmotionCore(link, heading=DeviceYawHeading(), **kw)
    return link, core, CoreRunner(core, start_ns=0)


def test_core_publishes_imu_raw_per_cycle_and_heading_at_50_hz():
    link, core, runner = _rig(axes="+y,-x,+z")
    t = 0
    raws, heads = [], []
    for k in range(100):  # 100 Hz device, core stepping at 100 Hz
        t += 10 * MS
        link.feed(_group(k), t)
        for e in runner.step(t, wall_ns=t):
            m = decoded(e)
            (raws if m.type == "Imu" else heads).append(m)
    assert len(raws) == 100  # the first cycle completes when the second begins, the others at once
    m = raws[10]
    # body = (+y, -x, +z) of the device
    assert m["gyro_radps"][0] == pytest.approx(math.radians(-2.0), abs=1e-3)
    assert m["gyro_radps"][1] == pytest.approx(math.radians(-1.0), abs=1e-3)
    assert m["gyro_radps"][2] == pytest.approx(math.radians(20.0), abs=1e-3)
    assert m["mag_uT"] == pytest.approx([-10.0, -31.0, -45.0])
    dev_yaw = math.radians((10 * 3.0) % 360 - 180)
    assert m["device_yaw_rad"] == pytest.approx(P.wrap_pi(dev_yaw + math.pi / 2), abs=1e-3)
    assert m["temperature_c"] == pytest.approx(31.25)
    assert 45 <= len(heads) <= 51  # rate limited to 50 Hz
    h = heads[5]
    assert -math.pi <= h["bearing_rad"] <= math.pi and h["mag_ok"]
    assert not core.degraded() and core.counters["parse.bad_checksum"] == 0


def test_core_degraded_when_silent_and_nothing_published():
    link, core, runner = _rig()
    link.feed(_group(0) + _group(1), 10 * MS)
    assert runner.step(10 * MS)
    out = runner.step(1200 * MS)
    assert out == [] and core.degraded() and "no bytes" in core.note


def test_heading_filter_loader():
    f = load_heading_filter("device")
    assert isinstance(f, DeviceYawHeading)
    h = f.update({"device_yaw_rad": math.pi / 2, "gyro_radps": [0, 0, 0.1], "mag_uT": [20, 0, -40]}, 0)
    assert h["bearing_rad"] == pytest.approx(-math.pi / 2) and h["yaw_rate_radps"] == 0.1 and h["mag_ok"]
    auto = load_heading_filter("auto")
    assert isinstance(auto, KalmanHeading)  # the project's filter, imported from drivers_mock
    from sensing.heading_filter import HeadingFilter

    assert auto.f is None  # built once the field strength is learnt
    assert type(KalmanHeading(0.0, 48.0).f) is HeadingFilter


def test_kalman_heading_tracks_a_turning_vehicle():
    """The project's filter, fed by the bridge: a vehicle turning left at 20 deg/s with a biased gyro; the field
    strength is learnt; the bearing follows the truth within 2 deg, the yaw rate within 0.01 rad/s."""
    decl = math.radians(-7.0)
    kf = KalmanHeading(decl, None)
    rate = math.radians(20.0)
    rng = random.Random(0)
    errs = []
    out = None
    for k in range(1000):  # 10 s at 100 Hz
        t = k * 10 * MS
        bearing_true = P.wrap_pi(math.radians(30.0) - rate * t / 1e9)  # turning left: bearing falls
        mag_bearing = bearing_true - decl
        h = 46.0 * math.cos(math.radians(50))
        mag = [h * math.cos(mag_bearing) + rng.gauss(0, 0.25), h * math.sin(mag_bearing) + rng.gauss(0, 0.25),
               -46.0 * math.sin(math.radians(50))]
        out = kf.update({"gyro_radps": [0.0, 0.0, rate + 0.003 + rng.gauss(0, 0.0015)], "mag_uT": mag}, t) or out
        if out is not None and k > 300:
            errs.append(abs(P.wrap_pi(out["bearing_rad"] - bearing_true)))
    assert kf.f.field == pytest.approx(46.0, rel=0.02)
    assert max(errs) < math.radians(2.0)
    assert out["yaw_rate_radps"] == pytest.approx(rate, abs=0.01) and out["mag_ok"] and out["std_rad"] > 0


def test_bridge_on_a_fake_hwt905_on_a_pty_with_garbage():
    dev = FakeHwt905(rate_hz=100, garbage_every=10, yaw_rate_dps=20.0).start()
    link = SerialLink(dev.path, 9600, name="t").start()
    core = WitmotionCore(link, heading=DeviceYawHeading())
    runner = CoreRunner(core, start_ns=time.monotonic_ns())
    raws = []
    try:
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            raws += [decoded(e) for e in runner.step(time.monotonic_ns(), time.time_ns()) if e.name == "imu.raw"]
            time.sleep(0.01)
    finally:
        link.close()
        dev.close()
    assert len(raws) >= 60
    assert all(m["gyro_radps"][2] == pytest.approx(math.radians(20.0), abs=1e-3) for m in raws)
    assert core.counters["parse.skipped_bytes"] > 0 and core.counters["parse.frames"] >= 4 * len(raws)


def test_bridge_process_over_zenoh_with_baud_auto(children, router, session):
    import queue
    import sys

    from bus import keys as K
    from bus.codec import decode

    dev = FakeHwt905(rate_hz=100, yaw_rate_dps=-15.0).start()
    q: queue.Queue = queue.Queue()
    subs = [session.declare_subscriber(K.key(k), lambda s: q.put(s.payload.to_bytes()))
            for k in ("imu.raw", "imu.heading")]
    try:
        node = children([sys.executable, "-m", "drivers.witmotion", "--port", dev.path, "--baud", "auto",
                         "-e", router.endpoint])  # heading: the project's Kalman filter
        node.wait_for(r"^READY imu gen=\d+")
        first = decode(q.get(timeout=10))
        t_end = time.monotonic() + 1.0
        got = [first]
        while time.monotonic() < t_end:
            try:
                got.append(decode(q.get(timeout=1)))
            except queue.Empty:
                break
        raws = [m for m in got if m.type == "Imu"]
        heads = [m for m in got if m.type == "Heading"]
        assert len(raws) >= 60 and len(heads) >= 30
        assert raws[-1]["gyro_radps"][2] == pytest.approx(math.radians(-15.0), abs=1e-3)
        assert heads[-1]["yaw_rate_radps"] == pytest.approx(math.radians(-15.0), abs=0.01)
        assert "device_yaw_rad" in raws[-1].fields and raws[-1].source == "imu"
        # the fake's field follows its yaw (zero at magnetic north): bearing = -yaw
        last_raw = [m for m in raws if m.stamp_ns <= heads[-1].stamp_ns][-1]
        assert abs(P.wrap_pi(heads[-1]["bearing_rad"] + last_raw["device_yaw_rad"])) < math.radians(3.0)
    finally:
        for s in subs:
            s.undeclare()
        dev.close()
