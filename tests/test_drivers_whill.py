"""WHILL Model CR / CR2 bridge: frames of the official SDK, the protocol codec, wheel speeds for both counters, the
pure core on a scripted link, and the bridge against a fake WHILL on a pty (real serial I/O, real time)."""

from __future__ import annotations

import math
import random
import time

import pytest

from bus.codec import encode
from bus.core import CoreRunner

pytest.importorskip("serial")  # pyserial: the test extras

from drivers import whill_protocol as W
from drivers.link import LinkStatus, ScriptedLink, SerialLink, chunks_of
from drivers.whill import WhillCore
from procs.drv_fakes import FakeWhill
from units import NS_PER_MS as MS

whill_sdk = pytest.importorskip("whill")


def _cmd(steering, throttle, seq=0, valid=True):
    return encode("DriveCommand", {"steering": steering, "throttle": throttle, "plan_seq": -1}, seq=seq,
                  stamp_ns=seq, source="test", gen=1, valid=valid)


# -- the official SDK's frames ----------------------------------------------------------------------------------


def test_frames_written_by_the_official_sdk_parse_with_our_parser_and_the_sdk_opens_1_stop_bit():
    dev = FakeWhill("cr2").start()
    try:
        sdk = whill_sdk.ComWHILL(port=dev.path, timeout=0.1)
        # The SDK's quirk: pyserial's default of 1 stop bit, where the WHILL specification says 2.
        assert dev.termios()["stopbits"] == 1 and dev.termios()["baud"] == 38400
        sdk.start_data_stream(50, 1, 0)
        sdk.send_joystick(front=73, side=-41)
        sdk.send_velocity(front=1250, side=-600)
        sdk.release_joystick()
        sdk.send_power_off()
        deadline = time.monotonic() + 3
        while len(dev.host_frames) < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        sdk.com.close()
        payloads = [p for _, p in dev.host_frames]
        assert payloads[:5] == [bytes([0x00, 0x01, 0x00, 50, 0x00]), bytes([0x03, 0x00, 73, (-41) & 0xFF]),
                                bytes([0x08, 0x00]) + (1250).to_bytes(2, "big") + (-600 & 0xFFFF).to_bytes(2, "big"),
                                bytes([0x03, 0x01, 0, 0]), bytes([0x02, 0x00])]
        assert dev.parser.bad_checksum == 0 and dev.parser.skipped == 0
        # And the bytes are exactly what our own codec builds.
        own = W.OwnCodec()
        assert bytes(dev.received) == (own.start_data(1, 50) + own.joystick(73, -41) + own.velocity(1250, -600)
                                       + own.joystick(0, 0, user_control=True) + own.power(False))
    finally:
        dev.close()


def test_own_and_sdk_codecs_build_identical_frames():
    own, sdk = W.OwnCodec(), W.SdkCodec()
    rng = random.Random(1)
    for _ in range(200):
        f, s = rng.randint(-100, 100), rng.randint(-100, 100)
        assert own.joystick(f, s) == sdk.joystick(f, s)
        vf, vs = rng.randint(-500, 1500), rng.randint(-750, 750)
        assert own.velocity(vf, vs) == sdk.velocity(vf, vs)
    for iv in (10, 50, 100, 255, 256, 1000, 65535):
        assert own.start_data(1, iv) == sdk.start_data(1, iv)
    assert own.power(True) == sdk.power(True) and own.power(False) == sdk.power(False)
    assert own.stop_data() == sdk.stop_data() == bytes([0xAF, 0x02, 0x01, 0xAF ^ 0x02 ^ 0x01])
    with pytest.raises(KeyError):  # the SDK's own StopSendingData is broken (missing from its length table)
        whill_sdk.ComWHILL(port=None).stop_data_stream()


def test_dataset1_decodes_the_same_as_the_sdk_parser():
    rng = random.Random(2)
    for _ in range(100):
        kw = dict(right_angle_rad=rng.uniform(-3.1, 3.1), left_angle_rad=rng.uniform(-3.1, 3.1),
                  right_speed_kmh=rng.uniform(-6, 6), left_speed_kmh=rng.uniform(-6, 6),
                  joy_front=rng.randint(-100, 100), joy_side=rng.randint(-100, 100),
                  battery_pct=rng.randint(0, 100), battery_current_ma=rng.randint(-5000, 5000) * 2,
                  power_on=rng.random() < 0.5, speed_mode=rng.randint(0, 5), error_code=rng.randint(0, 255),
                  counter=rng.randint(0, 255))
        [fr] = list(W.FrameParser().feed(W.encode_dataset1(**kw)))
        ours, theirs = W.decode_dataset1(fr.payload), W.decode_dataset1_sdk(fr.payload)
        assert ours == theirs
        assert ours.counter == kw["counter"] and ours.error_code == kw["error_code"]
        assert ours.power_on == kw["power_on"] and ours.battery_pct == kw["battery_pct"]
        assert abs(ours.right_angle_rad - kw["right_angle_rad"]) <= 0.0006


def test_parser_resynchronises_on_garbage_bad_checksums_and_split_frames():
    good = [W.encode_dataset1(counter=i, right_angle_rad=i / 10) for i in range(20)]
    bad = bytearray(good[3])
    bad[10] ^= 0x55  # corrupt a payload byte: checksum fails
    stream = b"\x00\xaf\xff" + good[0] + good[1] + b"\xaf\x05junk" + good[2] + bytes(bad) + b"".join(good[4:])
    p = W.FrameParser()
    frames = [f for piece in chunks_of(stream, [1, 7, 3, 33, 2]) for f in p.feed(piece)]
    counters = [W.decode_dataset1(f.payload).counter for f in frames]
    assert counters == [0, 1, 2] + list(range(4, 20))
    assert p.bad_checksum >= 1 and p.bad_length >= 1 and p.skipped > 0


# -- wheel speeds from motor angles ---------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["cr", "cr2"])
def test_wheel_speeds_follow_the_models_counter_across_wraps(model):
    rule = W.COUNTERS[model]
    ws = W.WheelSpeeds(model, 0.05)
    wl, wr = 4.0, -2.5  # rad/s, vehicle convention (+ = forward)
    interval = 0.05
    ang_l = ang_r = 0.0
    results = []
    for k in range(200):  # 10 s: the CR counter wraps every 201 ms, the CR2's every 2.56 s
        t = k * interval
        ang_r += wr * interval
        ang_l -= wl * interval
        d = W.decode_dataset1(list(W.FrameParser().feed(W.encode_dataset1(
            right_angle_rad=ang_r, left_angle_rad=ang_l,
            counter=int(round(t / rule.unit_s)) % rule.modulus)))[0].payload)
        host_ns = int(t * 1e9) + random.Random(k).randint(-8, 8) * MS  # host arrival jitter
        sp = ws.update(d, host_ns)
        if sp is not None:
            results.append(sp)
    assert len(results) == 199
    for left, right in results:
        assert left == pytest.approx(wl, abs=0.03) and right == pytest.approx(wr, abs=0.03)
    assert ws.last_dt_s == pytest.approx(0.05)


def test_counter_rules_differ_and_the_sdk_rule_is_wrong_on_a_cr2():
    cr, cr2 = W.WheelSpeeds("cr"), W.WheelSpeeds("cr2")
    # CR: 195 ms -> 44 ms is a 50 ms step across the wrap at 200.
    assert cr.dt(195, 44, 0.05) == pytest.approx(0.050)
    # CR2: 250 -> 4 (10 ms units) is 10 counts = 100 ms across the wrap at 255.
    assert cr2.dt(250, 4, 0.1) == pytest.approx(0.100)
    from whill import whill_packet

    assert whill_packet.calc_time_diff(195, 44) == 50  # right for a CR ...
    assert whill_packet.calc_time_diff(250, 4) * 0.001 != pytest.approx(0.100)  # ... wrong for a CR2
    # A lost frame: the host's dt picks the number of whole wraps.
    assert cr.dt(100, 150, 0.05 + 0.201) == pytest.approx(0.251)
    assert cr2.dt(10, 10, 0.0) == 0.0
    # A long gap (the chair was silent): the next frame starts afresh instead of averaging over the gap.
    d = W.Dataset1(0, 0, 50, 0, 0.0, 0.0, 0, 0, True, 4, 0, 10)
    assert cr2.update(d, 0) is None and cr2.update(d, 50 * MS) == (0.0, 0.0) and cr2.update(d, 900 * MS) is None


def test_wheel_speed_of_an_angle_wrap_and_an_idle_counter():
    ws = W.WheelSpeeds("cr2")
    d1 = W.Dataset1(0, 0, 50, 0, 3.1, -3.1, 0, 0, True, 4, 0, 10)
    d2 = W.Dataset1(0, 0, 50, 0, -3.1, 3.1, 0, 0, True, 4, 0, 15)  # both motors crossed +-pi
    assert ws.update(d1, 0) is None
    left, right = ws.update(d2, 50 * MS)
    two_pi_minus = 2 * math.pi - 6.2
    assert right == pytest.approx(two_pi_minus / 0.05, rel=1e-6)
    assert left == pytest.approx(two_pi_minus / 0.05, rel=1e-6)  # left angle fell: forward
    assert ws.update(W.Dataset1(0, 0, 50, 0, -3.1, 3.1, 0, 0, True, 4, 0, 15), 100 * MS) == (0.0, 0.0)


def test_drive_mapping():
    m = W.DriveMapping()  # curvature steering, as the mock WHILL
    assert m.values(0.0, 1.0) == (100, 0)
    assert m.values(1.0, 0.0) == (0, 0)  # throttle 0 stands still whatever the steering, as on the mock
    k = m.curvature_max * m.track_m / 2 * m.fwd_kmh / m.turn_kmh
    assert m.values(1.0, 0.5) == (50, round(100 * 0.5 * k)) and m.values(-1.0, 1.0) == (100, -round(100 * k))
    assert m.values(3.0, -1.0) == (0, 0) and m.values(float("nan"), 2.0) == (100, 0)
    j = W.DriveMapping(steering="joystick")
    assert j.values(1.0, 0.5) == (50, 100) and j.values(-0.25, 0.0) == (0, -25)
    v = W.DriveMapping("velocity", steering="joystick", fwd_kmh=6.0, turn_kmh=3.0)
    assert v.values(-1.0, 1.0) == (1500, -750)
    with pytest.raises(ValueError):
        W.DriveMapping("speed")


def test_drive_mapping_gives_the_mock_whills_wheel_speeds():
    """A chair whose joystick mixes linearly (wheel = front% x forward limit +- side% x turning limit) and whose
    speed mode's forward limit is the mock's top speed drives the wheels the mock WHILL would, to within the
    joystick's 1 % steps."""
    from vehicle import whill as V

    fwd = V.SPEED_SETTING_MPS * 3.6
    m = W.DriveMapping(fwd_kmh=fwd, turn_kmh=2.0)
    assert (m.curvature_max, m.track_m) == (V.CURVATURE_MAX, V.TRACK_WIDTH_M)
    rng = random.Random(3)
    for _ in range(200):
        s, t = rng.uniform(-1, 1), rng.uniform(0, 1)
        front, side = m.values(s, t)
        left = (front / 100 * fwd + side / 100 * m.turn_kmh) / 3.6
        right = (front / 100 * fwd - side / 100 * m.turn_kmh) / 3.6
        ml, mr = V.command_to_wheels(s, t)
        if max(abs(ml), abs(mr)) >= V.SPEED_SETTING_MPS * 0.999:
            continue  # the mock scales both wheels down at its top speed; the chair saturates by itself
        assert left == pytest.approx(ml, abs=0.012 * V.SPEED_SETTING_MPS) and right == pytest.approx(mr, abs=0.012 * V.SPEED_SETTING_MPS)


# -- the pure core on a scripted link -------------------------------------------------------------------------


class _Rig:
    def __init__(self, model="cr2", **kw):
        self.link = ScriptedLink("scripted")
        kw.setdefault("mapping", W.DriveMapping(steering="joystick"))  # simple numbers: side = 100 x steering
        self.core = WhillCore(self.link, model=model, codec=W.OwnCodec(), **kw)
        self.runner = CoreRunner(self.core, start_ns=0)
        self.t = 0
        self.seq = 0

    def cmd(self, steering, throttle, key="cmd", valid=True):
        p, a = _cmd(steering, throttle, self.seq, valid)
        self.seq += 1
        self.runner.receive(key, p, a, self.t)

    def step(self, dt_ms=50, tick=True):
        self.t += dt_ms * MS
        self.link.now_ns = self.t
        return self.runner.step(self.t, wall_ns=self.t, tick=tick)

    def sent(self):
        out = []
        for t, b in self.link.written:
            out.extend((t, f.payload) for f in W.FrameParser().feed(b))
        return out

    def joysticks(self):
        return [(t, W._i8(p[2]), W._i8(p[3])) for t, p in self.sent() if p[0] == W.CMD_JOYSTICK]


class _NoIO:
    """A link that fails the test on any use: a core's ``react`` gets the link's status and bytes as arguments."""

    def __getattr__(self, name):
        raise AssertionError(f"the core touched its link: link.{name}")


def test_react_returns_the_setjoystick_bytes_and_does_no_io():
    codec = W.OwnCodec()
    core = WhillCore(_NoIO(), model="cr2", codec=codec, mapping=W.DriveMapping(steering="joystick"))
    runner = CoreRunner(core, start_ns=0)
    status = LinkStatus("scripted", True, 1, 0, None)
    t, writes = 0, []
    for seq in range(30):  # 1.5 s of commands at 20 Hz: the input reaches its rate
        t += 50 * MS
        runner.receive("cmd", *_cmd(0.3, 0.6, seq), t)
        r = core.react(runner.inputs(t), t, status, [])
        writes.append(r.writes)
    assert [next(W.FrameParser().feed(b)).payload[0] for b in writes[0]] == [W.CMD_POWER, W.CMD_JOYSTICK]
    assert writes[-1] == [core.mapping.encode(codec, 0.3, 0.6)]  # the drive command, nothing else
    [frame] = list(W.FrameParser().feed(writes[-1][0]))
    assert frame.payload[0] == W.CMD_JOYSTICK and (W._i8(frame.payload[2]), W._i8(frame.payload[3])) == (60, 30)
    assert [o.key for o in r.outs] == ["whill.state"] and not r.outs[0].valid  # no byte from the WHILL yet


def test_core_start_up_sequence_then_joystick_every_step():
    r = _Rig()
    for _ in range(6):
        r.step()
    [p0, p1] = [(t, p) for t, p in r.sent() if p[0] == W.CMD_POWER]
    assert p0[1] == p1[1] == bytes([2, 1]) and p1[0] - p0[0] == 200 * MS  # again 200 ms later, as the SDK does
    starts = [(t, p) for t, p in r.sent() if p[0] == W.CMD_START]
    assert len(starts) == 1 and starts[0] == (p1[0], bytes([0, 1, 0, 50, 0]))
    assert len(r.joysticks()) == 6 and all(j[1:] == (0, 0) for j in r.joysticks())


def test_core_commands_manual_override_and_stale_stop():
    r = _Rig()
    for _ in range(30):  # 1.5 s of commands at 20 Hz: the input reaches its rate
        r.cmd(0.3, 0.6)
        r.step()
    assert r.joysticks()[-1][1:] == (60, 30)
    for _ in range(3):  # manual overrides while it is live
        r.cmd(0.3, 0.6)
        r.cmd(-1.0, 0.2, key="manual")
        r.step()
    assert r.joysticks()[-1][1:] == (20, -100)
    assert r.core.applied == (-1.0, 0.2, "manual")
    # commands stop: within 200 ms + one step the joystick is zero, and stays zero
    last_cmd_t = r.t
    zero_at = None
    for _ in range(10):
        r.step()
        if zero_at is None and r.joysticks()[-1][1:] == (0, 0):
            zero_at = r.t
    assert zero_at is not None and zero_at - last_cmd_t <= 250 * MS
    assert all(j[1:] == (0, 0) for j in r.joysticks() if j[0] > last_cmd_t + 250 * MS)
    # an invalid command is not driven
    for _ in range(30):
        r.cmd(0.0, 0.9, valid=False)
        r.step()
    assert r.joysticks()[-1][1:] == (0, 0)


def test_a_new_command_goes_to_the_chair_when_it_arrives_not_on_the_next_tick():
    r = _Rig()
    assert set(r.core.wake_on) == {"cmd", "manual"}
    for _ in range(30):
        r.cmd(0.3, 0.6)
        r.step()
    n = len(r.joysticks())
    r.cmd(-0.5, 0.4)
    outs = r.step(10, tick=False)  # woken 10 ms after the tick by the arrival
    assert r.joysticks()[n:] == [(r.t, 40, -50)]
    assert not outs  # no chair frame came in: nothing to publish, and no extra "no chair" state on a wake



def test_a_flood_of_commands_is_written_at_most_every_10_ms_between_ticks():
    # a publisher gone wrong must not queue joystick frames faster than 38400 baud carries them
    r = _Rig()
    for _ in range(30):
        r.cmd(0.3, 0.6)
        r.step()
    n = len(r.joysticks())
    for i in range(10):  # 10 commands 2 ms apart, each waking the bridge
        r.cmd(-0.5, 0.1 * (i + 1))
        r.step(2, tick=False)
    wrote = r.joysticks()[n:]
    assert [t - wrote[0][0] for t, _, _ in wrote] == [0, 10 * MS]  # 10 and 20 ms after the tick; those between skipped
    assert r.core.counters["tx.wake_skipped"] == 8
    r.step(30)  # the tick writes the newest command whatever the gap
    assert r.joysticks()[-1][1:] == (100, -50)


def test_core_publishes_state_per_frame_and_goes_degraded_when_silent():
    from bus.lockstep import decoded

    r = _Rig(model="cr")
    r.step()
    outs = []
    ang = 0.0
    for k in range(20):
        ang += 5.0 * 0.05
        r.link.feed(W.encode_dataset1(right_angle_rad=ang, left_angle_rad=-ang, counter=(k * 50) % 201,
                                      battery_pct=64, error_code=0), r.t)
        outs += [decoded(e) for e in r.step()]
    assert [m.valid for m in outs] == [False] + [True] * 19
    last = outs[-1]
    assert last["left_radps"] == pytest.approx(5.0, abs=0.02) and last["right_radps"] == pytest.approx(5.0, abs=0.02)
    assert last["battery_pct"] == 64 and last["power_on"] and last["error_code"] == 0
    assert not r.core.degraded()
    # silence: after 1 s without bytes, degraded with a reason, invalid states, start re-sent every 2 s
    n_start = len([p for _, p in r.sent() if p[0] == W.CMD_START])
    silent_outs = []
    for _ in range(70):
        silent_outs += [decoded(e) for e in r.step()]
    assert r.core.degraded() and "no bytes" in r.core.note
    assert silent_outs and not silent_outs[-1].valid
    assert len([p for _, p in r.sent() if p[0] == W.CMD_START]) - n_start >= 1
    # a WHILL error code is reported in the state, the note and makes the node degraded
    r.link.feed(W.encode_dataset1(counter=0, error_code=17), r.t)
    [m] = [decoded(e) for e in r.step()]
    assert m["error_code"] == 17 and "error 17" in r.core.note and r.core.degraded()


def test_bytes_without_a_valid_frame_are_silence_for_the_core():
    """A WHILL heard at the wrong baud rate or through a bad cable: bytes, never a checksum-valid frame."""
    from bus.lockstep import decoded

    r = _Rig(model="cr2")
    outs = []
    for k in range(30):  # 1.5 s of noise that never holds a frame start
        r.link.feed(bytes((k + i) % 0xAF for i in range(40)), r.t)
        outs += [decoded(e) for e in r.step()]
    assert r.core.degraded() and "bytes but no valid frame" in r.core.note and "baud or wiring?" in r.core.note
    assert outs and not any(m.valid for m in outs)
    assert len([p for _, p in r.sent() if p[0] == W.CMD_START]) >= 1  # the start command is repeated meanwhile
    r.link.feed(W.encode_dataset1(counter=0) + W.encode_dataset1(counter=5), r.t)
    r.step()
    assert not r.core.degraded(), r.core.note


def test_core_reinitialises_after_the_port_reopens():
    r = _Rig(power_on="at-start")
    for _ in range(6):
        r.step()
    r.link.set_connected(False)
    r.step()
    assert r.core.degraded() and "down" in r.core.note
    r.link.set_connected(True, r.t)
    for _ in range(6):
        r.step()
    starts = [p for _, p in r.sent() if p[0] == W.CMD_START]
    powers = [p for _, p in r.sent() if p[0] == W.CMD_POWER]
    assert len(starts) >= 2 and len(powers) == 2  # power only at the first open (at-start)


# -- the bridge against a fake WHILL on a pty (real port, real time) -------------------------------------------


def _run_live(model, seconds, *, cmd=None, stop_cmd_after=None):
    dev = FakeWhill(model).start()
    link = SerialLink(dev.path, 38400, stopbits=2, name="test").start()
    core = WhillCore(link, model=model, interval_ms=50)
    runner = CoreRunner(core, start_ns=time.monotonic_ns())
    dev.left_radps, dev.right_radps = 3.0, 2.0
    states = []
    t0 = time.monotonic()
    seq = 0
    try:
        next_t = time.monotonic_ns()
        while time.monotonic() - t0 < seconds:
            now = time.monotonic_ns()
            el = time.monotonic() - t0
            if cmd is not None and (stop_cmd_after is None or el < stop_cmd_after):
                p, a = _cmd(*cmd, seq)
                seq += 1
                runner.receive("cmd", p, a, now)
            from bus.lockstep import decoded

            states += [(el, decoded(e)) for e in runner.step(now, time.time_ns())]
            next_t += 50 * MS
            time.sleep(max(0.0, (next_t - time.monotonic_ns()) / 1e9))
        dev.settings = dev.termios()
        return dev, core, states, t0
    finally:
        link.close()
        dev.close()


@pytest.mark.parametrize("model", ["cr", "cr2"])
def test_bridge_with_a_fake_whill_on_a_pty(model):
    dev, core, states, _ = _run_live(model, 2.0)
    assert dev.settings == {"baud": 38400, "stopbits": 2, "bytesize": 8, "parity": "N"}
    valid = [m for _, m in states if m.valid]
    assert len(valid) >= 20, states[-3:]
    # Wheel speeds from motor angles over the model's counter, within 1 %.
    for m in valid[2:]:
        assert m["left_radps"] == pytest.approx(3.0, rel=0.01) and m["right_radps"] == pytest.approx(2.0, rel=0.01)
        assert m["battery_pct"] == 77 and m["power_on"]
    assert dev.power and dev.frames_of(W.CMD_POWER) and dev.frames_of(W.CMD_START)
    assert core.parser.bad_checksum == 0


def test_bridge_sends_joystick_at_20_hz_and_zero_when_the_command_goes_stale():
    dev, core, states, t0 = _run_live("cr2", 3.0, cmd=(0.4, 0.8), stop_cmd_after=2.0)
    joys = [(t, W._i8(p[2]), W._i8(p[3])) for t, p in dev.frames_of(W.CMD_JOYSTICK)]
    t0_ns = int(t0 * 1e9)
    # rate: every 1 s window has >= 10 SetJoystick frames (we send 20 Hz); no gap above 150 ms
    times = [t for t, _, _ in joys]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert len(joys) >= 50 and max(gaps) < 150 * MS, max(gaps) / MS
    driving = [j for j in joys if 1.6e9 < j[0] - t0_ns < 1.95e9]
    expect = core.mapping.values(0.4, 0.8)
    assert expect[0] == 80 and expect[1] > 0  # curvature steering (the default): a gentle right
    assert driving and all(j[1:] == expect for j in driving)
    after = [j for j in joys if j[0] - t0_ns > 2.0e9 + 300 * MS]
    assert after and all(j[1:] == (0, 0) for j in after)
    applied = [m["applied_source"] for _, m in states]
    assert "cmd" in applied and applied[-1] == "none"


# -- the bridge as a process over Zenoh ------------------------------------------------------------------------


def test_missing_port_exits_2(children):
    import sys

    c = children([sys.executable, "-m", "drivers.whill", "--port", "/dev/ttyWHILL-nope"])
    assert c.popen.wait(20) == 2
    c.wait_for(r"cannot start: serial port /dev/ttyWHILL-nope not found")


def test_bridge_process_over_zenoh_drives_the_fake_whill(children, router, session):
    import queue
    import signal
    import sys

    from bus import keys as K
    from bus.codec import decode

    dev = FakeWhill("cr2").start()
    dev.left_radps, dev.right_radps = 1.5, 2.5
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(K.key("whill.state"), lambda s: q.put(s.payload.to_bytes()))
    pub = session.declare_publisher(K.key("control.cmd"))
    try:
        node = children([sys.executable, "-m", "drivers.whill", "--port", dev.path, "--model", "cr2",
                         "-e", router.endpoint])
        node.wait_for(r"^READY whill gen=\d+")
        t_end = time.monotonic() + 1.5
        seq = 0
        while time.monotonic() < t_end:
            pub.put(_cmd(-0.5, 0.25, seq)[0])
            seq += 1
            time.sleep(0.05)
        t_stop = time.monotonic_ns()
        states = []
        while not q.empty():
            states.append(decode(q.get()))
        valid = [m for m in states if m.valid]
        assert len(valid) >= 10 and valid[-1]["applied_source"] == "cmd"
        assert valid[-1]["left_radps"] == pytest.approx(1.5, rel=0.01)
        assert valid[-1]["right_radps"] == pytest.approx(2.5, rel=0.01)
        assert (valid[-1]["applied_steering"], valid[-1]["applied_throttle"]) == (-0.5, 0.25)
        time.sleep(0.5)
        joys = [(t, W._i8(p[2]), W._i8(p[3])) for t, p in dev.frames_of(W.CMD_JOYSTICK)]
        assert W.DriveMapping().values(-0.5, 0.25) in [j[1:] for j in joys]
        assert all(j[1:] == (0, 0) for j in joys if j[0] > t_stop + 300 * MS)  # stale -> stop
        assert dev.termios()["stopbits"] == 2
        node.signal(signal.SIGTERM)
        assert node.popen.wait(10) == 0
        last = dev.frames_of(W.CMD_JOYSTICK)[-1][1]
        assert last == bytes([W.CMD_JOYSTICK, 0, 0, 0])
    finally:
        sub.undeclare()
        pub.undeclare()
        dev.close()


def test_idle_release_hands_the_chair_back_to_its_own_joystick():
    r = _Rig(idle="release")
    r.step()
    [(_, p)] = [(t, p) for t, p in r.sent() if p[0] == W.CMD_JOYSTICK]
    assert p == bytes([W.CMD_JOYSTICK, 1, 0, 0])  # user control enabled
    for _ in range(3):
        r.cmd(0.0, 0.5)
        r.step()
    assert r.sent()[-1][1] == bytes([W.CMD_JOYSTICK, 0, 50, 0])
