"""u-blox ZED-F9P bridge: UBX and NMEA bytes made by pyubx2 / pynmeagps into fixes; stream framing under garbage;
RTCM forwarding; and the bridge end to end as a process over real Zenoh with a fake receiver on a pty."""

from __future__ import annotations

import math
import queue
import sys
import time

import pytest

from bus import keys as K
from bus.codec import decode as decode_msg
from bus.core import CoreRunner
from bus.lockstep import decoded

pytest.importorskip("serial")  # pyserial: the test extras

from drivers import ublox_protocol as U
from drivers.link import ScriptedLink, chunks_of
from drivers.ublox import RtcmForwarder, UbloxCore, configure_message
from procs.drv_fakes import FakeUblox
from units import NS_PER_MS as MS

pyubx2 = pytest.importorskip("pyubx2")
pynmeagps = pytest.importorskip("pynmeagps")
from pyubx2 import GET, UBXMessage, UBXReader  # noqa: E402
from pynmeagps import NMEAMessage  # noqa: E402


def pvt(**kw) -> bytes:
    base = dict(lat=35.6812362, lon=139.7671248, hMSL=40123, height=80456, hAcc=14, vAcc=21, fixType=3,
                gnssFixOk=1, carrSoln=2, numSV=24, pDOP=1.1, iTOW=1000)
    base.update(kw)
    return UBXMessage("NAV", "NAV-PVT", GET, **base).serialize()


def gga(**kw) -> bytes:
    base = dict(lat=-33.8567844, lon=151.2152967, quality=4, numSV=18, HDOP=0.7, alt=12.5, sep=22.1)
    base.update(kw)
    return NMEAMessage("GN", "GGA", GET, **base).serialize()


def fixes_of(data: bytes, t_ns: int = 0, fb: U.FixBuilder | None = None):
    fr, fb = U.StreamFramer(), fb or U.FixBuilder()
    out = []
    for f in fr.feed(data):
        m = U.decode(f)
        if m is not None:
            got = fb.add(m, t_ns)
            if got:
                out.append(got)
    return out, fr, fb


@pytest.mark.parametrize("carr, quality, rtk", [(2, 4, "fixed"), (1, 5, "float"), (0, 1, "none")])
def test_nav_pvt_into_a_fix(carr, quality, rtk):
    [(f, valid)], _, _ = fixes_of(pvt(carrSoln=carr, hAcc=1234, vAcc=2345))
    assert valid and f["fix_quality"] == quality and f["rtk"] == rtk
    assert f["lat_deg"] == pytest.approx(35.6812362, abs=1e-7) and f["lon_deg"] == pytest.approx(139.7671248, abs=1e-7)
    assert f["h_acc_m"] == pytest.approx(1.234) and f["v_acc_m"] == pytest.approx(2.345)
    assert f["alt_m"] == pytest.approx(40.123) and f["num_sv"] == 24


def test_nav_pvt_without_a_fix_is_invalid_with_nan_position():
    [(f, valid)], _, _ = fixes_of(pvt(gnssFixOk=0, fixType=0, carrSoln=0, hAcc=4_000_000))
    assert not valid and f["fix_quality"] == 0 and f["rtk"] == "none" and math.isnan(f["lat_deg"])
    assert math.isnan(f["h_acc_m"]) and f["num_sv"] == 24
    from bus.codec import encode

    encode("GnssFix", f, seq=0, stamp_ns=0, source="t", gen=0, valid=False)  # passes the schema


@pytest.mark.parametrize("quality, rtk", [(4, "fixed"), (5, "float"), (1, "none"), (2, "none")])
def test_gga_into_a_fix_with_gst_accuracy(quality, rtk):
    gst = NMEAMessage("GN", "GST", GET, stdLat=0.012, stdLong=0.016, stdAlt=0.031).serialize()
    [(f, valid)], _, _ = fixes_of(gst + gga(quality=quality))
    assert valid and f["fix_quality"] == quality and f["rtk"] == rtk
    assert f["lat_deg"] == pytest.approx(-33.8567844, abs=1e-7) and f["lon_deg"] == pytest.approx(151.2152967, abs=1e-7)
    assert f["h_acc_m"] == pytest.approx(0.02, abs=1e-6) and f["v_acc_m"] == pytest.approx(0.031)
    assert f["hdop"] == pytest.approx(0.7) and f["alt_m"] == pytest.approx(12.5) and f["num_sv"] == 18


def test_gga_without_gst_has_nan_accuracy_and_no_fix_is_invalid():
    [(f, valid)], _, _ = fixes_of(gga())
    assert valid and math.isnan(f["h_acc_m"]) and math.isnan(f["v_acc_m"])
    [(f, valid)], _, _ = fixes_of(b"$GNGGA,001043.00,,,,,0,00,99.99,,,,,,*7E\r\n")
    assert not valid and f["fix_quality"] == 0 and math.isnan(f["lat_deg"])


def test_nav_pvt_is_preferred_and_gga_is_the_fallback():
    fb = U.FixBuilder(prefer_pvt_s=2.0)
    out, _, _ = fixes_of(pvt() + gga(), 0, fb)
    assert len(out) == 1 and out[0][0]["rtk"] == "fixed" and "hdop" not in out[0][0]
    out, _, _ = fixes_of(pvt() + gga(), 100 * MS, fb)
    assert out[0][0]["hdop"] == pytest.approx(0.7)  # the previous epoch's GGA lends its HDOP
    out, _, _ = fixes_of(gga(quality=5), 1_000 * MS, fb)
    assert out == []  # NAV-PVT is fresh: GGA only lends its HDOP
    out, _, _ = fixes_of(gga(quality=5), 2_500 * MS, fb)
    assert len(out) == 1 and out[0][0]["rtk"] == "float"  # NAV-PVT stopped: GGA takes over
    assert fb.counts["gga_suppressed"] == 3


def test_framer_survives_garbage_partial_frames_and_bad_checksums():
    epoch = pvt() + gga()
    bad_ubx = bytearray(pvt(lat=1.0))
    bad_ubx[20] ^= 0x01
    bad_nmea = gga().replace(b"GGA,", b"GGA,9")
    rtcm = U.rtcm_frame(bytes([0x43, 0x50]) + bytes(30))
    stream = (b"\x00\xb5\x01garbage" + epoch + bytes(bad_ubx) + epoch[:40] + epoch + bad_nmea + b"$GPGG"
              + rtcm + epoch + b"\xb5\x62\x01" + epoch)
    for sizes in ([1], [3, 7], [1000]):
        out, fr, _ = [], U.StreamFramer(), None
        fb = U.FixBuilder(prefer_pvt_s=0.0)  # count every fix, GGA too
        for piece in chunks_of(stream, sizes):
            for f in fr.feed(piece):
                m = U.decode(f)
                if m is not None and (got := fb.add(m, 0)):
                    out.append(got[0])
        assert [f["lat_deg"] for f in out] == pytest.approx([35.6812362, -33.8567844] * 4, abs=1e-7), sizes
        assert fr.counts["RTCM"] == 1 and fr.bad_checksum >= 2 and fr.skipped > 0


def test_rtcm_framer_and_crc():
    frames = [U.rtcm_frame(bytes([0x3E, 0xD0 + i]) + bytes(range(i * 3))) for i in range(5)]
    rf = U.RtcmFramer()
    junk = b"ICY 200 OK\r\n\r\n"
    bad = bytearray(frames[2])
    bad[5] ^= 0xFF
    got = [f for piece in chunks_of(junk + frames[0] + frames[1] + bytes(bad) + frames[3] + frames[4], [5])
           for f in rf.feed(piece)]
    assert got == [frames[0], frames[1], frames[3], frames[4]] and rf.bad >= 1


def test_configure_message_is_a_valid_valset():
    from pyubx2 import SET

    m = UBXReader.parse(configure_message("uart1", 10.0), msgmode=SET)
    assert m.identity == "CFG-VALSET" and m.CFG_RATE_MEAS == 100 and m.CFG_MSGOUT_UBX_NAV_PVT_UART1 == 1


def test_core_on_a_scripted_link():
    link = ScriptedLink()
    core = UbloxCore(link)
    runner = CoreRunner(core, start_ns=0)
    link.feed(pvt()[:50], 10 * MS)
    assert runner.step(20 * MS) == []
    link.feed(pvt()[50:] + gga(), 30 * MS, wall_ns=123_456)
    [e] = runner.step(40 * MS)
    m = decoded(e)
    assert m.valid and m["rtk"] == "fixed" and m.stamp_ns == 123_456 and m["h_acc_m"] == pytest.approx(0.014)
    assert "NAV-PVT" in core.note and not core.degraded()
    assert runner.step(1500 * MS) == [] and core.degraded()


def test_bytes_without_a_valid_frame_are_silence_for_the_core():
    """A receiver at another baud rate: bytes keep coming, none of them a frame."""
    link = ScriptedLink()
    core = UbloxCore(link)
    runner = CoreRunner(core, start_ns=0)
    noise = bytes((k * 37 + 11) % 256 for k in range(64)).replace(b"\xb5", b"\x00").replace(b"$", b"\x00")
    for k in range(1, 16):  # 1.5 s of noise at 10 Hz
        link.feed(noise, k * 100 * MS)
        assert runner.step(k * 100 * MS) == []
    assert core.degraded() and core.note.startswith("bytes but no valid frame for 1.") and "baud or wiring?" in \
        core.note, core.note
    assert link.status().frames_tracked and link.status().last_frame_mono_ns is None  # the link re-opens on it
    link.feed(pvt() + gga(), 1600 * MS)
    [e] = runner.step(1600 * MS)
    assert decoded(e).valid and not core.degraded() and "NAV-PVT" in core.note  # the step that brings frames back


def test_rtcm_file_is_forwarded_as_valid_frames_only(tmp_path):
    frames = [U.rtcm_frame(bytes([0x3E, i]) + bytes(40)) for i in range(10)]
    p = tmp_path / "corr.rtcm3"
    p.write_bytes(b"noise" + b"".join(frames[:5]) + b"\xd3\x00\x05xx" + b"".join(frames[5:]))
    link = ScriptedLink()
    fw = RtcmForwarder(str(p), link, file_bps=0).start()
    assert fw.done.wait(5)
    fw.close()
    assert b"".join(b for _, b in link.written) == b"".join(frames) and fw.frames == 10
    with pytest.raises(FileNotFoundError):
        RtcmForwarder(str(tmp_path / "missing"), link)
    with pytest.raises(ValueError):
        RtcmForwarder("tcp://nohost", link)


def test_rtcm_tcp_stream_is_forwarded():
    import socket
    import threading

    frames = [U.rtcm_frame(bytes([0x3E, i]) + bytes(20)) for i in range(6)]
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def serve():
        c, _ = srv.accept()
        for f in frames:
            c.sendall(f[:7])
            time.sleep(0.01)
            c.sendall(f[7:])
        time.sleep(0.2)
        c.close()

    threading.Thread(target=serve, daemon=True).start()
    link = ScriptedLink()
    fw = RtcmForwarder(f"tcp://127.0.0.1:{srv.getsockname()[1]}", link).start()
    t_end = time.monotonic() + 5
    while fw.frames < 6 and time.monotonic() < t_end:
        time.sleep(0.02)
    fw.close()
    srv.close()
    assert [b for _, b in link.written] == frames


# -- the bridge as a process over Zenoh ------------------------------------------------------------------------


def test_missing_port_exits_2_naming_the_port(children):
    c = children([sys.executable, "-m", "drivers.ublox", "--port", "/dev/ttyNOPE9"])
    assert c.popen.wait(20) == 2
    c.wait_for(r"cannot start: serial port /dev/ttyNOPE9 not found")


def test_bridge_process_end_to_end_over_zenoh(children, router, session, tmp_path):
    dev = FakeUblox(carr_soln=1, h_acc_mm=37, v_acc_mm=52).start()
    rtcm = [U.rtcm_frame(bytes([0x43, 0x50, i]) + bytes(60)) for i in range(8)]
    path = tmp_path / "base.rtcm3"
    path.write_bytes(b"".join(rtcm))
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(K.key("gnss.fix"), lambda s: q.put(s.payload.to_bytes()))
    st_q: queue.Queue = queue.Queue()
    st_sub = session.declare_subscriber(K.key("node.status", node="gnss"), lambda s: st_q.put(s.payload.to_bytes()))
    try:
        node = children([sys.executable, "-m", "drivers.ublox", "--port", dev.path, "-e", router.endpoint,
                         "--rtcm", str(path), "--rtcm-bps", "20000"])
        node.wait_for(r"^READY gnss gen=\d+")
        msgs = [decode_msg(q.get(timeout=10)) for _ in range(5)]
        for m in msgs:
            assert m.type == "GnssFix" and m.valid and m.source == "gnss"
            assert m["lat_deg"] == pytest.approx(35.681236, abs=1e-7) and m["lon_deg"] == pytest.approx(139.767125)
            assert m["fix_quality"] == 5 and m["rtk"] == "float"
            assert m["h_acc_m"] == pytest.approx(0.037) and m["v_acc_m"] == pytest.approx(0.052)
        assert [m.seq for m in msgs] == sorted(m.seq for m in msgs)
        # the corrections reached the receiver's port
        t_end = time.monotonic() + 5
        while b"".join(rtcm) not in bytes(dev.received) and time.monotonic() < t_end:
            time.sleep(0.05)
        assert b"".join(rtcm) in bytes(dev.received)
        # the receiver goes silent: the node reports degraded with the reason, no more fixes
        dev.streaming.clear()
        t_end = time.monotonic() + 10
        while True:
            st = decode_msg(st_q.get(timeout=10)).fields
            if st["state"] == "degraded":
                break
            assert time.monotonic() < t_end, st
        assert "no bytes" in st["note"] and st["counters"]["rtcm.frames_forwarded"] == 8
        while not q.empty():
            q.get()
        time.sleep(0.3)
        assert q.empty()
        # it talks again: fixes again, running
        dev.streaming.set()
        assert decode_msg(q.get(timeout=10)).valid
    finally:
        sub.undeclare()
        st_sub.undeclare()
        dev.close()
