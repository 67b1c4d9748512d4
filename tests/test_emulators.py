"""Device emulators: their bytes parsed by the vendors' parsers (pyubx2, pynmeagps, the WHILL SDK) and the bridges'
own decoders back to the simulated values; each emulator on a pty read by its real bridge's core (real port, real
time, no Zenoh) giving the messages the mock publishes; faults on the wire."""

from __future__ import annotations

import argparse
import math
import os
import threading
import time

import numpy as np
import pytest

pytest.importorskip("serial")
pyubx2 = pytest.importorskip("pyubx2")
pynmeagps = pytest.importorskip("pynmeagps")
whill_sdk = pytest.importorskip("whill")

from pynmeagps import NMEAReader  # noqa: E402
from pyubx2 import UBXReader  # noqa: E402

from bus.core import Core, Out  # noqa: E402
from bus.lockstep import Lockstep, decoded  # noqa: E402
from drivers import ublox as bridge_ublox, whill as bridge_whill, witmotion as bridge_witmotion  # noqa: E402
from drivers import ublox_protocol as U, whill_protocol as W, witmotion_protocol as H  # noqa: E402
from drivers_mock.geo import GeoOrigin  # noqa: E402
from drivers_mock.gnss import GnssOptions, MockGnss  # noqa: E402
from drivers_mock.imu import MagneticField, MockImu  # noqa: E402
from drivers_mock.whill import MockWhill  # noqa: E402
from emulators import ublox as EU, whill as EW, witmotion as EH  # noqa: E402
from emulators.faults import FaultSchedule, parse_fault  # noqa: E402
from emulators.pty_port import PtyPort  # noqa: E402
from units import NS  # noqa: E402

ORIGIN = GeoOrigin(34.7, 137.4, 30.0)
FIELD = MagneticField(-7.6, 48.9, 46.9)
FIX = {"lat_deg": 34.70123456, "lon_deg": 137.40098765, "alt_m": 31.337, "fix_quality": 4, "rtk": "fixed",
       "h_acc_m": 0.0141, "v_acc_m": 0.0212, "num_sv": 22, "hdop": 0.55}


# -- bytes into the vendors' parsers -------------------------------------------------------------------------------


def _frames(data: bytes):
    return [U.decode(f) for f in U.StreamFramer().feed(data)]


@pytest.mark.parametrize("rtk, carr, quality", [("fixed", 2, 4), ("float", 1, 5)])
def test_a_fix_is_nav_pvt_gga_and_gst_for_pyubx2_and_pynmeagps(rtk, carr, quality):
    wall = 1_766_000_000 * NS + 250_000_000
    data = EU.encode_epoch({**FIX, "rtk": rtk}, True, wall, v_mps=1.0, yaw_rad=math.pi / 2)
    dop, pvt, gga, gst = _frames(data)
    assert dop.identity == "NAV-DOP" and dop.hDOP == pytest.approx(0.55)
    assert pvt.identity == "NAV-PVT" and pvt.fixType == 3 and pvt.gnssFixOk == 1 and pvt.carrSoln == carr
    assert pvt.lat == pytest.approx(FIX["lat_deg"], abs=1e-7) and pvt.lon == pytest.approx(FIX["lon_deg"], abs=1e-7)
    assert pvt.hMSL == 31337 and pvt.hAcc == 14 and pvt.vAcc == 21 and pvt.numSV == 22
    assert pvt.velN == 1000 and abs(pvt.velE) <= 1 and pvt.headMot == pytest.approx(0.0, abs=1e-3)  # north
    assert pvt.iTOW == EU.gps_itow_ms(wall) and pvt.nano == 250_000_000
    assert gga.msgID == "GGA" and gga.quality == quality and gga.numSV == 22 and gga.HDOP == pytest.approx(0.55)
    assert gga.lat == pytest.approx(FIX["lat_deg"], abs=1e-6) and gga.alt == pytest.approx(31.337)
    assert gst.msgID == "GST" and math.hypot(gst.stdLat, gst.stdLong) == pytest.approx(0.0141, abs=1e-3)
    # and the bridge's fix builder gets the mock's fields back
    fb, got = U.FixBuilder(), []
    for m in _frames(data):
        got.append(fb.add(m, 0))
    assert got[0] is None  # NAV-DOP: no fix, its HDOP kept for the NAV-PVT after it
    fields, valid = got[1]
    assert fields["hdop"] == pytest.approx(0.55) and valid and fields["rtk"] == rtk and fields["fix_quality"] == quality
    for k, tol in (("lat_deg", 1e-7), ("lon_deg", 1e-7), ("alt_m", 1e-3), ("h_acc_m", 1e-3), ("v_acc_m", 1e-3)):
        assert fields[k] == pytest.approx(FIX[k], abs=tol), k


def test_no_fix_is_a_no_fix_for_the_parsers():
    data = EU.encode_epoch({"num_sv": 3}, False, 1_766_000_000 * NS)
    pvt, gga = _frames(data)
    assert pvt.fixType == 0 and pvt.gnssFixOk == 0 and UBXReader.parse(data[:100]).identity == "NAV-PVT"
    assert gga.quality == 0 and NMEAReader.parse(data[100:]).msgID == "GGA"
    fields, valid = U.FixBuilder().add(pvt, 0)
    assert not valid and fields["fix_quality"] == 0 and math.isnan(fields["lat_deg"])


def test_rtcm_from_the_host_is_framed_by_its_crc():
    from pyrtcm import calc_crc24q

    from sensing.ublox_wire import RtcmFramer

    head = bytes([0xD3, 0, 40]) + bytes(range(40))
    good = head + calc_crc24q(head).to_bytes(3, "big")  # made by pyrtcm: a check of the framer's own CRC-24Q
    assert good == U.rtcm_frame(bytes(range(40)))
    c = RtcmFramer()
    assert list(c.feed(b"junk" + good[:10])) == []
    assert list(c.feed(good[10:] + good[:-1] + b"\x00" + good)) == [good, good]  # whole, bad CRC, whole
    assert c.frames == 2 and c.bad == 1 and c.skipped > 0


def test_hwt905_cycle_parses_back_to_the_samples():
    acc, gyr, mag = (0.31, -0.12, 9.79), (0.01, -0.02, 0.5), (20.3, -4.1, -35.2)
    data = EH.encode_cycle(acc, gyr, mag, math.radians(-123.4), 28.0)
    p, a = H.FrameParser(), H.SampleAssembler(mag_scale_uT=0.1)
    samples = [s for s in (a.add(f) for f in p.feed(data + EH.encode_cycle(acc, gyr, mag, 0.0))) if s]
    s = samples[0]
    assert p.bad_checksum == 0 and s.kinds == (0x51, 0x52, 0x53, 0x54)
    assert np.allclose(s.accel_mps2, acc, atol=16 * 9.80665 / 32768)
    assert np.allclose(s.gyro_radps, gyr, atol=math.radians(2000 / 32768))
    assert np.allclose(s.mag_uT, mag, atol=0.05) and s.temperature_c == pytest.approx(28.0)
    assert s.angles_rad[2] == pytest.approx(math.radians(-123.4), abs=math.pi / 32768)
    big = EH.encode_cycle((0, 0, 1e4), (0, 0, 1e3), (0, 0, 1e5), 0.0)  # beyond full scale: saturates
    s = next(x for x in (a.add(f) for f in H.FrameParser().feed(big + big)) if x)
    assert s.accel_mps2[2] == pytest.approx(16 * 9.80665, rel=1e-3) and s.mag_uT[2] == pytest.approx(3276.7)


def test_dataset1_parses_with_the_whill_sdk():
    data = EW.encode_dataset1(right_angle_rad=3.5, left_angle_rad=-1.234, right_speed_kmh=4.5, left_speed_kmh=-4.2,
                              joy_front=55, joy_side=-12, battery_pct=81.7, power_on=True, counter=201)
    [fr] = W.FrameParser().feed(data)
    d = W.decode_dataset1_sdk(fr.payload)
    assert d.right_angle_rad == pytest.approx(3.5 - 2 * math.pi, abs=1e-3) and d.left_angle_rad == pytest.approx(-1.234)
    assert d.right_speed_kmh == pytest.approx(4.5) and d.left_speed_kmh == pytest.approx(-4.2)
    assert (d.joy_front, d.joy_side, d.battery_pct, d.power_on, d.counter, d.speed_mode) == (55, -12, 81, True, 201, 4)


def _whill_emulator(**kw) -> EW.WhillEmulator:
    return EW.WhillEmulator(EW.JoystickPlant(None, (0.0, 0.0, 0.0)), PtyPort(baud=38400), **kw)


def test_the_whill_emulator_obeys_sdk_frames_and_drops_a_command_after_200_ms():
    codec = W.SdkCodec()
    emu = _whill_emulator()
    try:
        t = 1_000 * NS
        host = codec.power(True) + codec.start_data(1, 50) + codec.joystick(80, -30)
        assert emu._obey_all(host, t) == W.frame(bytes([W.RESP_POWER_ON]))
        assert emu.power and emu.interval_ns == 50_000_000
        v, half = emu.command[:2]
        assert v == pytest.approx(0.8 * 1.25) and half == pytest.approx(-0.3 * 3.5 / 3.6)
        # what the bridge's curvature mapping sends means to the plant what the drive command means to the mock
        mapping = W.DriveMapping(fwd_kmh=4.5, turn_kmh=3.5)
        for steering, throttle in ((0.3, 0.6), (-0.8, 1.0), (0.0, 0.25)):
            emu._obey_all(mapping.encode(codec, steering, throttle), t)
            emu.plant.drive_cmd = emu.command[:2]
            want = MockWhill(None, (0, 0, 0)).wheel_targets(steering, throttle)
            assert np.allclose(emu.plant.wheel_targets(0, 0), want, atol=0.02), (steering, throttle)
        emu._obey_all(codec.joystick(100, 0), t)
        assert emu._live(t + 200_000_000) and not emu._live(t + 200_000_001)
        emu._obey_all(codec.joystick(0, 0, user_control=True), t)
        assert not emu._live(t)
    finally:
        emu.close()


# -- the wire: pty, baud, faults -----------------------------------------------------------------------------------


def test_pty_link_baud_mismatch_and_unplug(tmp_path):
    import serial

    link = tmp_path / "dev"
    port = PtyPort(link, baud=115200)
    try:
        assert os.readlink(link) == port.path
        frame = EH.encode_cycle((0, 0, 9.8), (0, 0, 0), (20, 0, -30), 0.0)
        with serial.Serial(str(link), 9600, timeout=0.5) as s:
            port.write(frame)
            assert s.read(len(frame)) != frame and port.counters["garbled_bytes"] == len(frame)
        with serial.Serial(str(link), 115200, timeout=0.5) as s:
            port.write(frame)
            assert s.read(len(frame)) == frame
        old = port.path
        port.unplug()
        assert not link.exists() and port.read() == b"" and port.write(frame) == 0
        port.plug()
        assert os.readlink(link) == port.path and port.counters["plugs"] == 2 and old
    finally:
        port.close()


def test_bad_wire_options_are_refused_with_what_was_wrong(tmp_path):
    with pytest.raises(ValueError, match="needs 4400 bytes/s; 9600 baud carries 960"):
        EH.WitmotionEmulator(MockImu(FIELD), PtyPort(baud=9600))
    with pytest.raises(ValueError, match="baud 1234"):
        PtyPort(baud=1234)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="cannot make its folder"):
        PtyPort(tmp_path / "file" / "dev", baud=9600)
    for bad, what in (("unplug@3", "KIND@START"), ("melt@1+2", "unknown kind 'melt'"), ("silence@1+0", "> 0")):
        with pytest.raises(ValueError, match=what):
            parse_fault(bad)
    assert parse_fault("unplug@20+3.5").duration_s == 3.5
    with pytest.raises(ValueError, match="KIND@file:PATH"):
        parse_fault("unplug@file:+3")


def test_a_fault_on_a_file_trigger_starts_when_the_file_appears_and_runs_its_duration(tmp_path):
    trigger = tmp_path / "pull"
    sched = FaultSchedule([parse_fault(f"unplug@file:{trigger}+2"), parse_fault("garbage@1+1")])
    assert sched.active(0) == set()
    assert sched.active(int(1.5 * NS)) == {"garbage"}  # the timed fault runs from the first step
    assert sched.active(100 * NS) == set()  # the file is not there: no unplug, however long it waits
    trigger.touch()
    assert sched.active(101 * NS) == {"unplug"}  # seen on this step: 2 s from here
    assert sched.active(int(102.9 * NS)) == {"unplug"}
    trigger.unlink()  # once started, it runs its course
    assert sched.active(103 * NS) == set()
    trigger.touch()
    assert sched.active(200 * NS) == set()  # and fires once


# -- closed: emulator on a pty, the real bridge's core reading it (real time, no Zenoh) ---------------------------


class Circle(Core):
    """The plant reduced to what GNSS and IMU read: a vehicle on a 6 m circle at 1 m/s."""

    name = "pose"
    inputs: dict = {}
    outputs = ("sim.pose",)
    rate_hz = 50.0

    def __init__(self, t0_ns: int):
        super().__init__()
        self.t0 = t0_ns

    def step(self, inp, now_ns):
        t = (now_ns - self.t0) / NS
        w = 1.0 / 6.0
        return [Out("sim.pose", {"x_m": 6 * math.sin(w * t), "y_m": 6 - 6 * math.cos(w * t), "yaw_rad": w * t,
                                 "v_mps": 1.0, "omega_radps": w, "collision": False, "off_road": False,
                                 "sim_time_ns": now_ns - self.t0})]


class Commands(Core):
    name = "driver"
    inputs: dict = {}
    outputs = ("control.cmd",)
    rate_hz = 20.0

    def __init__(self, steering: float, throttle: float):
        super().__init__()
        self.cmd = (steering, throttle)
        self.seq = 0

    def step(self, inp, now_ns):
        if self.cmd is None:
            return []
        self.seq += 1
        return [Out("control.cmd", {"steering": self.cmd[0], "throttle": self.cmd[1], "plan_seq": self.seq})]


def _bridge(module, argv):
    p = argparse.ArgumentParser()
    module.add_args(p)
    return module.build(p.parse_args(argv))


class Live:
    """A lockstep on the real clock: emulator and bridge cores meet real bytes on a real pty."""

    def __init__(self):
        self.t0 = time.monotonic_ns()
        self.ls = Lockstep(self.t0, wall_offset_ns=time.time_ns() - self.t0)
        self.got: dict[str, list] = {}
        self.ls.tap(lambda m, t: self.got.setdefault(f"{m.name}@{m.key}", []).append((t, decoded(m))))
        self.cores = []

    def add(self, core):
        self.cores.append(core)
        return self.ls.add(core)

    def of(self, name: str, who: str | None = None) -> list:
        return [m for k, v in self.got.items() if k.split("@")[0] == name and (who is None or who in k)
                for _, m in v]

    def run(self, seconds: float, until=None) -> float:
        end = time.monotonic_ns() + int(seconds * NS)
        while time.monotonic_ns() < end:
            self.ls.run_until(time.monotonic_ns())
            if until is not None and until():
                break
            time.sleep(0.004)  # pacing the real-time loop: what it waits for is checked, not assumed
        return (time.monotonic_ns() - self.t0) / NS

    def add_bridge(self, module, argv):
        """Builds a bridge (it opens and probes its port) while the emulators keep running, then adds it."""
        box = {}
        th = threading.Thread(target=lambda: box.setdefault("core", _bridge(module, argv)), daemon=True)
        th.start()
        self.run(10.0, until=lambda: not th.is_alive())
        th.join()
        return self.add(box["core"]).core

    def close(self):
        for c in reversed(self.cores):  # the bridges before the devices they read
            c.close()


class Shadow(Core):
    """A mock core run on the same inputs as an emulator's own copy, keeping what it would publish."""

    def __init__(self, mock: Core):
        super().__init__()
        self.mock, self.name, self.inputs, self.rate_hz = mock, f"shadow_{mock.name}", mock.inputs, mock.rate_hz
        self.outs: list[Out] = []
        self.outputs = ()

    def step(self, inp, now_ns):
        self.outs += self.mock.step(inp, now_ns)
        return []


def test_gnss_emulator_read_by_the_ublox_bridge_gives_the_mocks_fixes(tmp_path):
    live = Live()
    emu = EU.UbloxEmulator(MockGnss(ORIGIN, GnssOptions(), seed=5), PtyPort(tmp_path / "gnss", baud=38400))
    ref = Shadow(MockGnss(ORIGIN, GnssOptions(), seed=5))
    try:
        live.add(Circle(live.t0))
        live.add(ref)
        live.add(emu)
        core = live.add_bridge(bridge_ublox, ["--port", str(tmp_path / "gnss")])
        live.run(5.0, until=lambda: len(live.of("gnss.fix")) >= 20)
    finally:
        live.close()
    fixes = live.of("gnss.fix")
    assert len(fixes) >= 20, dict(core.counters)
    assert core.counters["parse.bad_checksum"] == 0 and not core.degraded(), dict(core.counters)
    want = [o for o in ref.outs if o.key == "gnss.fix"]
    # each fix the bridge publishes is one the mock computed (the pty drops what came before the bridge opened it)
    for m in fixes:
        o = min(want, key=lambda o: abs(o.fields["lat_deg"] - m["lat_deg"]) + abs(o.fields["lon_deg"] - m["lon_deg"]))
        assert m.valid and m["rtk"] == "fixed" and m["fix_quality"] == 4 and m["num_sv"] == o.fields["num_sv"]
        for k, tol in (("lat_deg", 1.1e-7), ("lon_deg", 1.1e-7), ("alt_m", 1e-3), ("h_acc_m", 1e-3),
                       ("v_acc_m", 1e-3)):
            assert m[k] == pytest.approx(o.fields[k], abs=tol), k
    assert all(m["hdop"] == pytest.approx(12 / m["num_sv"], abs=0.01) for m in fixes[1:])


def test_imu_emulator_read_by_the_witmotion_bridge_gives_the_mocks_samples_and_heading(tmp_path):
    live = Live()
    emu = EH.WitmotionEmulator(MockImu(FIELD, seed=2), PtyPort(tmp_path / "imu", baud=115200))
    ref = Shadow(MockImu(FIELD, seed=2))
    try:
        live.add(Circle(live.t0))
        live.add(ref)
        live.add(emu)
        # --baud auto: the bridge probes 115200 and 9600 as on the vehicle
        core = live.add_bridge(bridge_witmotion, ["--port", str(tmp_path / "imu"), "--baud", "auto",
                                                  "--declination-deg", str(FIELD.declination_deg),
                                                  "--field-uT", str(FIELD.total_uT)])
        live.run(10.0, until=lambda: len(live.of("imu.raw")) >= 500)
    finally:
        live.close()
    raw, heading = live.of("imu.raw"), live.of("imu.heading")
    assert len(raw) >= 500 and core.link.status().baud == 115200, dict(core.counters)
    want = [o.fields for o in ref.outs if o.key == "imu.raw"]
    for m in raw:
        w = min(want, key=lambda w: sum(np.abs(np.subtract(w[k], m[k])).sum() for k in ("accel_mps2", "gyro_radps")))
        assert np.allclose(m["accel_mps2"], w["accel_mps2"], atol=0.005)
        assert np.allclose(m["gyro_radps"], w["gyro_radps"], atol=0.0011)
        assert np.allclose(m["mag_uT"], w["mag_uT"], atol=0.051)
    ref_heading = [o.fields for o in ref.outs if o.key == "imu.heading"]
    # the bridge runs the same filter on the quantised samples, started later: the same bearing once it settled
    err = math.remainder(heading[-1]["bearing_rad"] - ref_heading[-1]["bearing_rad"], 2 * math.pi)
    assert abs(err) < math.radians(2.5), math.degrees(err)
    assert core.counters["parse.bad_checksum"] == 0


def test_whill_emulator_driven_by_the_whill_bridge_moves_like_the_mock(tmp_path):
    live = Live()
    emu = EW.WhillEmulator(EW.JoystickPlant(None, (0.0, 0.0, 0.0), seed=1), PtyPort(tmp_path / "whill", baud=38400),
                           model="cr2")
    ref = Shadow(MockWhill(None, (0.0, 0.0, 0.0), seed=1))
    cmd = Commands(0.4, 0.6)
    try:
        live.add(cmd)
        live.add(emu)
        live.add(ref)
        core = live.add_bridge(bridge_whill, ["--port", str(tmp_path / "whill"), "--model", "cr2",
                                              "--fwd-kmh", "4.5", "--turn-kmh", "3.5"])
        live.run(6.0, until=lambda: emu.plant.drive.x > 2.0)
        moving = len(live.of("whill.state"))
        cmd.cmd = None  # the driver stops commanding: the chair stops 200 ms after the last command
        live.run(3.0, until=lambda: emu.plant.drive.v == 0.0 and len(live.of("whill.state")) > moving + 10)
    finally:
        live.close()
    assert emu.plant.drive.v == 0.0 and emu.counters["datasets"] >= 40, dict(emu.counters)
    states = [m for m in live.of("whill.state") if m.valid]
    fast = [m for m in states if m["left_radps"] > 3.0]
    assert fast and not core.degraded()
    # same command, same plant: the wheels the bridge reports are the mock's (curvature 0.4 * 0.5 / m)
    v = 0.6 * 1.25
    left, right = MockWhill(None, (0, 0, 0)).wheel_targets(0.4, 0.6)
    top = max(m["left_radps"] for m in states)
    assert top * 0.15 == pytest.approx(left, rel=0.03)
    m = max(states, key=lambda m: m["left_radps"])
    assert m["right_radps"] * 0.15 == pytest.approx(right, rel=0.05) and (left + right) / 2 == pytest.approx(v)
    assert emu.plant.drive.yaw < 0  # steering + is right: clockwise


# -- the launcher: --emulate ---------------------------------------------------------------------------------------


def test_emulated_devices_start_their_emulator_then_the_real_bridge_on_its_link(tmp_path):
    from nodes.supervisor import ProcessListError, load_process_list

    from pathlib import Path

    toml = Path(__file__).resolve().parent.parent / "deploy" / "processes.toml"
    specs = load_process_list(toml, devices={d: "emulate" for d in ("whill", "gnss", "imu")},
                              variables={"emu_dir": "/tmp/e"}, python="py", run_dir=tmp_path)
    names = [s.name for s in specs]
    for dev, emu_mod, bridge_mod in (("whill", "emulators.whill", "drivers.whill"),
                                     ("gnss", "emulators.ublox", "drivers.ublox"),
                                     ("imu", "emulators.witmotion", "drivers.witmotion")):
        emu, bridge = specs[names.index(f"{dev}_emu")], specs[names.index(dev)]
        assert names.index(f"{dev}_emu") == names.index(dev) - 1 and emu.ready and emu.restart == "always"
        assert emu.command[:3] == ["py", "-m", emu_mod] and bridge.command[:3] == ["py", "-m", bridge_mod]
        link = emu.command[emu.command.index("--link") + 1]
        assert link == f"/tmp/e/{dev}" == bridge.command[bridge.command.index("--port") + 1]
        assert bridge.variant == "emulate" and not bridge.standby and emu.device is None
    assert specs[names.index("camera")].variant == "mock"
    with pytest.raises(ProcessListError, match="no \\[process.emulate\\] table"):
        load_process_list(toml, devices={"camera": "emulate"}, run_dir=tmp_path)
    with pytest.raises(ProcessListError, match="mock, real or emulate, got 'fake'"):
        load_process_list(toml, devices={"gnss": "fake"}, run_dir=tmp_path)


def test_emulated_devices_count_as_real_for_the_secure_mode():
    from bus.security import LaunchBus, SecurityError
    from nodes.supervisor import ProcessSpec

    args = argparse.Namespace(secure=None, port=7447, listen=None, connect=None, config=None, mode=None,
                              insecure_loopback=False)
    specs = [ProcessSpec("gnss_emu", ["x"]), ProcessSpec("gnss", ["y"], device="gnss", variant="emulate")]
    with pytest.raises(SecurityError):
        LaunchBus(args, specs)
    args.insecure_loopback = True
    assert LaunchBus(args, specs).real == ["gnss"]


def test_the_emulated_imus_bridge_takes_the_worlds_declination(tmp_path, capsys):
    import dataclasses
    import json

    from pathlib import Path

    from drivers_mock.world import world_for_seed
    from drivers_mock.world_cmd import export_site, main as world_main
    from nodes.supervisor import load_process_list

    # the launch: the "routes" step exports the site facts that the emulated IMU's bridge reads
    toml = Path(__file__).resolve().parent.parent / "deploy" / "processes.toml"
    specs = {s.name: s for s in load_process_list(toml, devices={"imu": "emulate"}, python="py", run_dir=tmp_path)}
    site = str(tmp_path / "site.json")
    routes = specs["routes"].command
    assert routes[routes.index("--export-site") + 1] == site
    bridge = specs["imu"].command
    assert bridge[bridge.index("--site-file") + 1] == site and "--declination-deg" not in bridge
    assert world_main(["--export-site", site]) == 0 and capsys.readouterr().out.strip() == site
    town = world_for_seed()
    doc = json.loads(Path(site).read_text())
    assert doc["declination_deg"] == town.declination_deg and doc["world_seed"] == town.seed
    # a world of another declination: the bridge's heading filter follows it, not the town's -7.6
    other = export_site(dataclasses.replace(town, declination_deg=12.5), tmp_path / "other.json", "other.json")
    port = PtyPort(tmp_path / "imu", baud=115200)
    try:
        core = _bridge(bridge_witmotion, ["--port", str(tmp_path / "imu"), "--baud", "115200", "--heading", "kalman",
                                          "--site-file", str(other)])
        assert core.heading.declination == pytest.approx(math.radians(12.5))
        core.close()
    finally:
        port.close()
    (tmp_path / "bad.json").write_text('{"declination_deg": "east"}')
    for path, reason in ((tmp_path / "none.json", "cannot read it"), (tmp_path / "bad.json", "declination_deg")):
        with pytest.raises(ValueError, match=f"--site-file {path}: .*{reason}"):
            bridge_witmotion.site_declination_deg(str(path))


def test_faults_for_a_launched_run_come_from_the_environment():
    from emulators.device import faults_from_env

    assert faults_from_env("whill", "whill=unplug@20+3, gnss=garbage@1+2,whill=silence@40+1") == \
        ["unplug@20+3", "silence@40+1"]
    assert faults_from_env("imu", None) == []
    with pytest.raises(ValueError, match="DEVICE=KIND@START"):
        faults_from_env("imu", "unplug@20+3")


def test_garbage_silence_and_a_baud_change_on_the_wire_degrade_the_bridge_and_it_recovers(tmp_path):
    live = Live()
    faults = FaultSchedule([parse_fault("garbage@0.5+1"), parse_fault("silence@2+1.5"), parse_fault("baud@4.5+1.5")])
    emu = EH.WitmotionEmulator(MockImu(FIELD, seed=3), PtyPort(tmp_path / "imu", baud=115200), faults)
    seen: list[tuple[float, bool, str]] = []
    try:
        live.add(Circle(live.t0))
        live.add(emu)
        core = live.add_bridge(bridge_witmotion, ["--port", str(tmp_path / "imu"), "--baud", "115200"])
        t_on = (time.monotonic_ns() - faults.t0_ns) / NS

        def watch():
            seen.append(((time.monotonic_ns() - faults.t0_ns) / NS, core.degraded(), core.note))
            return seen[-1][0] > 7.5 and not core.degraded()

        live.run(12.0, until=watch)
    finally:
        live.close()
    c = core.counters
    assert c["parse.skipped_bytes"] > 0 or c["parse.bad_checksum"] > 0, dict(c)
    assert emu.counters["wire.garbled_bytes"] > 0  # the baud fault: the bridge's 115200 is not the device's now
    silent = [t for t, d, note in seen if d]
    assert silent and min(silent) > 2.0 and "no bytes" in next(n for t, d, n in seen if d), seen[-3:]
    # at the wrong baud the bytes keep coming, none of them a frame: silence all the same
    assert any(d and "bytes but no valid frame" in n for t, d, n in seen if 4.5 < t < 6.2), seen
    assert not seen[-1][1] and seen[-1][0] < 9.0 and t_on < 2.0, (t_on, seen[-1])


def test_a_baud_change_degrades_the_auto_baud_bridge_and_it_probes_the_rates_again(tmp_path):
    live = Live()
    faults = FaultSchedule([parse_fault("baud@1.5+4")])  # the HWT905 at 9600 from 1.5 s to 5.5 s, then 115200
    emu = EH.WitmotionEmulator(MockImu(FIELD, seed=4), PtyPort(tmp_path / "imu", baud=115200), faults)
    seen: list[tuple[float, bool, str, int | None, int]] = []
    try:
        live.add(Circle(live.t0))
        live.add(emu)
        core = live.add_bridge(bridge_witmotion, ["--port", str(tmp_path / "imu"), "--baud", "auto",
                                                  "--silent-s", "0.5", "--reopen-after-s", "1"])
        t_on = (time.monotonic_ns() - faults.t0_ns) / NS

        def watch():
            t = (time.monotonic_ns() - faults.t0_ns) / NS
            seen.append((t, core.degraded(), core.note, core.link.status().baud, core.samples))
            return t > 5.5 and not core.degraded() and seen[-1][3] == 115200

        live.run(14.0, until=watch)
    finally:
        live.close()
    assert t_on < 1.5 and seen[0][3] == 115200 and not seen[0][1], (t_on, seen[0])
    during = [s for s in seen if 1.5 < s[0] < 5.5]
    degraded = [s for s in during if s[1]]
    assert degraded and "bytes but no valid frame" in degraded[0][2] and "baud or wiring?" in degraded[0][2], \
        degraded[:1]
    assert all("bytes but no valid frame" in s[2] or "down" in s[2] for s in degraded), degraded  # or probing
    # re-probed: the bridge found the device at 9600 and published again before the fault ended
    at_9600 = [s for s in during if s[0] > degraded[0][0] and not s[1] and s[3] == 9600]
    assert at_9600 and at_9600[-1][4] > at_9600[0][4], (degraded[:1], during[-1])
    # and back: 115200 again after the device returned to it
    assert seen[-1][3] == 115200 and not seen[-1][1] and seen[-1][0] < 9.0, seen[-1]
    assert any(s[1] for s in seen if s[0] > 5.5), seen[-5:]
