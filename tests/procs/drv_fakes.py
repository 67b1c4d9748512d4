"""Fake serial devices on a pseudo-terminal, for the real bridges' tests (and for trying a bridge without hardware).

Each fake opens a pty pair, keeps the slave side's path for the bridge (``--port /dev/pts/N``), and talks on the
master side the way the real device does:

* ``FakeWhill``: a WHILL Model CR / CR2 answering like the specification: after StartSendingData(dataset 1) it
  sends dataset-1 frames every interval with motor angles that move at the wheel speeds set by the test (or, with
  ``follow_joystick``, at speeds following the last joystick command), the time counter of the chosen model, and it
  records every frame the host sends (with the host-side time it arrived);
* ``FakeHwt905``: a Witmotion HWT905 streaming 0x51-0x54 frames at a rate, optionally with garbage in between;
* ``FakeUblox``: a ZED-F9P streaming NAV-PVT and GGA at 10 Hz, recording what the host writes (RTCM).

Run as a script to leave one running and print its port: ``python tests/procs/drv_fakes.py whill --model cr2``.
"""

from __future__ import annotations

import math
import os
import select
import sys
import termios
import threading
import time
import tty
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers import whill_protocol as W  # noqa: E402


class PtyDevice:
    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.stop_event = threading.Event()
        self.received = bytearray()
        self.dropped_writes = 0
        self._threads: list[threading.Thread] = []

    def start(self) -> "PtyDevice":
        self._spawn(self._reader)
        return self

    def _spawn(self, fn) -> None:
        t = threading.Thread(target=fn, daemon=True)
        t.start()
        self._threads.append(t)

    def _reader(self) -> None:
        while not self.stop_event.is_set():
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                time.sleep(0.01)  # EIO: nobody has the slave open right now
                continue
            if data:
                self.received += data
                self.on_bytes(data, time.monotonic_ns())

    def on_bytes(self, data: bytes, t_ns: int) -> None:
        pass

    def send(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            self.dropped_writes += 1

    def termios(self) -> dict:
        """The line settings the bridge put on the port: baud and stop bits."""
        iflag, oflag, cflag, lflag, ispeed, ospeed, cc = termios.tcgetattr(self.slave)
        speeds = {getattr(termios, f"B{b}"): b for b in (9600, 19200, 38400, 57600, 115200, 230400)
                  if hasattr(termios, f"B{b}")}
        return {"baud": speeds.get(ospeed, ospeed), "stopbits": 2 if cflag & termios.CSTOPB else 1,
                "bytesize": 8 if (cflag & termios.CSIZE) == termios.CS8 else None,
                "parity": "N" if not cflag & termios.PARENB else "E/O"}

    def close(self) -> None:
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout=1)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class FakeWhill(PtyDevice):
    def __init__(self, model: str = "cr2", *, follow_joystick: bool = False, max_radps: float = 11.0,
                 battery_pct: int = 77, error_code: int = 0, power_on: bool = False, with_counter: bool = True,
                 ack_power: bool = True) -> None:
        super().__init__()
        self.model = model
        self.rule = W.COUNTERS[model]
        self.parser = W.FrameParser()
        self.host_frames: list[tuple[int, bytes]] = []  # (monotonic ns on arrival, payload)
        self.left_radps = 0.0  # vehicle convention: + drives forward
        self.right_radps = 0.0
        self.follow_joystick = follow_joystick
        self.max_radps = max_radps
        self.battery_pct = battery_pct
        self.error_code = error_code
        self.power = power_on
        self.with_counter = with_counter
        self.ack_power = ack_power
        self.interval_s: float | None = None
        self.sent = 0
        self._lock = threading.Lock()
        self._stream = threading.Event()

    def start(self) -> "FakeWhill":
        super().start()
        self._spawn(self._streamer)
        return self

    def on_bytes(self, data: bytes, t_ns: int) -> None:
        for fr in self.parser.feed(data):
            p = fr.payload
            with self._lock:
                self.host_frames.append((t_ns, p))
            if p[0] == W.CMD_START and len(p) == 5 and p[1] == W.DATASET1:
                self.interval_s = ((p[2] << 8) | p[3]) / 1000.0
                self._stream.set()
            elif p[0] == W.CMD_STOP:
                self._stream.clear()
            elif p[0] == W.CMD_POWER and len(p) == 2:
                self.power = bool(p[1])
                if self.power and self.ack_power:
                    self.send(W.frame(bytes([W.RESP_POWER_ON])))
            elif p[0] == W.CMD_JOYSTICK and self.follow_joystick and len(p) == 4:
                front, side = W._i8(p[2]), W._i8(p[3])
                v, w = front / 100 * self.max_radps, side / 100 * self.max_radps * 0.5
                self.left_radps, self.right_radps = v + w, v - w

    def frames_of(self, cmd: int) -> list[tuple[int, bytes]]:
        with self._lock:
            return [(t, p) for t, p in self.host_frames if p[0] == cmd]

    def _streamer(self) -> None:
        """Device time advances in exact interval steps; the counter and the angles both follow it."""
        ang_l = ang_r = 0.0
        t_dev = 0.0
        next_wall = None
        while not self.stop_event.is_set():
            if not self._stream.wait(0.05):
                next_wall = None
                continue
            dt = self.interval_s or 0.05
            now = time.monotonic()
            if next_wall is None:
                next_wall = now
            if now < next_wall:
                time.sleep(min(0.01, next_wall - now))
                continue
            next_wall += dt
            if self.power:
                ang_r += self.right_radps * dt
                ang_l -= self.left_radps * dt  # the left motor is mirrored
            t_dev += dt
            counts = int(round(t_dev / self.rule.unit_s))
            self.send(W.encode_dataset1(
                right_angle_rad=ang_r, left_angle_rad=ang_l, right_speed_kmh=self.right_radps * 0.15 * 3.6,
                left_speed_kmh=-self.left_radps * 0.15 * 3.6, battery_pct=self.battery_pct,
                power_on=self.power, error_code=self.error_code,
                counter=(counts % self.rule.modulus) if self.with_counter else None))
            self.sent += 1


def hwt905_frame(kind: int, values: tuple[int, int, int, int]) -> bytes:
    body = bytes([0x55, kind]) + b"".join(int(v).to_bytes(2, "little", signed=True) for v in values)
    return body + bytes([sum(body) & 0xFF])


def hwt905_group(accel_g=(0.0, 0.0, 1.0), gyro_dps=(0.0, 0.0, 0.0), angle_deg=(0.0, 0.0, 0.0),
                 mag_raw=(200, 0, -400), temperature_c: float = 25.0) -> bytes:
    def q(v, full):
        return int(round(max(-32768, min(32767, v / full * 32768))))

    t = int(round(temperature_c * 100))
    return (hwt905_frame(0x51, (*(q(a, 16.0) for a in accel_g), t))
            + hwt905_frame(0x52, (*(q(g, 2000.0) for g in gyro_dps), 0))
            + hwt905_frame(0x53, (*(q(a, 180.0) for a in angle_deg), 0x3412))
            + hwt905_frame(0x54, (*mag_raw, t)))


class FakeHwt905(PtyDevice):
    def __init__(self, rate_hz: float = 100.0, *, garbage_every: int = 0, yaw_rate_dps: float = 0.0) -> None:
        super().__init__()
        self.rate_hz = rate_hz
        self.garbage_every = garbage_every
        self.yaw_rate_dps = yaw_rate_dps
        self.sent = 0
        self.streaming = threading.Event()
        self.streaming.set()

    def start(self) -> "FakeHwt905":
        super().start()
        self._spawn(self._streamer)
        return self

    def _streamer(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        k = 0
        while not self.stop_event.is_set():
            if not self.streaming.is_set():
                time.sleep(0.01)
                continue
            yaw = (self.yaw_rate_dps * k * period + 180) % 360 - 180
            # the field seen by a level device whose yaw (ccw, zero at magnetic north) is `yaw`: north at -yaw
            psi = math.radians(yaw)
            mag = (round(200 * math.cos(psi)), round(-200 * math.sin(psi)), -400)
            data = hwt905_group(gyro_dps=(0, 0, self.yaw_rate_dps), angle_deg=(0, 0, yaw), mag_raw=mag)
            if self.garbage_every and k % self.garbage_every == 0:
                data = b"\x55\x51\x00garbage" + data
            self.send(data)
            self.sent += 1
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)


class FakeUblox(PtyDevice):
    def __init__(self, lat: float = 35.681236, lon: float = 139.767125, *, carr_soln: int = 2, h_acc_mm: int = 14,
                 v_acc_mm: int = 21, rate_hz: float = 10.0, nav_pvt: bool = True, gga: bool = True) -> None:
        super().__init__()
        self.lat, self.lon = lat, lon
        self.carr_soln, self.h_acc_mm, self.v_acc_mm = carr_soln, h_acc_mm, v_acc_mm
        self.rate_hz = rate_hz
        self.nav_pvt, self.gga = nav_pvt, gga
        self.sent = 0
        self.streaming = threading.Event()
        self.streaming.set()

    def start(self) -> "FakeUblox":
        super().start()
        self._spawn(self._streamer)
        return self

    def epoch(self) -> bytes:
        from pynmeagps import NMEAMessage
        from pyubx2 import GET, UBXMessage

        out = b""
        if self.nav_pvt:
            out += UBXMessage("NAV", "NAV-PVT", GET, lat=self.lat, lon=self.lon, hMSL=40123, height=80456,
                              hAcc=self.h_acc_mm, vAcc=self.v_acc_mm, fixType=3, gnssFixOk=1,
                              carrSoln=self.carr_soln, numSV=24, pDOP=1.1, iTOW=self.sent * 100).serialize()
        if self.gga:
            q = {2: 4, 1: 5}.get(self.carr_soln, 1)
            out += NMEAMessage("GN", "GGA", GET, lat=self.lat, lon=self.lon, quality=q, numSV=24, HDOP=0.6,
                               alt=40.123, sep=40.3).serialize()
        return out

    def _streamer(self) -> None:
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        k = 0
        while not self.stop_event.is_set():
            k += 1
            if self.streaming.is_set():
                self.send(self.epoch())
                self.sent += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(description="a fake serial device on a pty; prints its port, runs until Ctrl-C")
    p.add_argument("device", choices=("whill", "hwt905", "ublox"))
    p.add_argument("--model", default="cr2", choices=("cr", "cr2"))
    a = p.parse_args(argv)
    dev = {"whill": lambda: FakeWhill(a.model, follow_joystick=True), "hwt905": lambda: FakeHwt905(),
           "ublox": lambda: FakeUblox()}[a.device]().start()
    print(f"PTY {dev.path}", flush=True)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
    finally:
        dev.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
