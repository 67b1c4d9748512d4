"""The serial link every bridge uses: device paths and pyserial URLs, clear errors for absent ports, re-opening
after the device drops away or falls silent."""

from __future__ import annotations

import socket
import threading
import time

import pytest

pytest.importorskip("serial")  # pyserial: the test extras

from drivers.link import PortError, SerialLink, Silence, open_serial
from drivers import witmotion_protocol as H
from procs.drv_fakes import PtyDevice, hwt905_group


def _wait(pred, timeout=5.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_absent_ports_fail_with_a_message_naming_them():
    with pytest.raises(PortError, match="serial port /dev/ttyUSB-nope not found"):
        open_serial("/dev/ttyUSB-nope", 9600)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(PortError, match=f"cannot open serial port socket://127.0.0.1:{port}"):
        SerialLink(f"socket://127.0.0.1:{port}", 9600).start()
    assert issubclass(PortError, ValueError)  # node_main turns it into exit code 2


def test_loop_url_reads_back_what_it_writes():
    link = SerialLink("loop://", 115200, name="t").start()
    try:
        assert link.write(b"hello")
        assert _wait(lambda: link.status().rx_bytes >= 5)
        chunks = link.poll()
        assert b"".join(c.data for c in chunks) == b"hello"
        assert all(c.mono_ns > 0 and c.wall_ns > 1e18 for c in chunks)
        st = link.status()
        assert st.connected and st.generation == 1 and st.tx_bytes == 5
    finally:
        link.close()


class _Server:
    """A TCP 'device' for socket:// ports: streams a byte pattern to whoever connects; can drop the client."""

    def __init__(self):
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(4)
        self.port = self.srv.getsockname()[1]
        self.client = None
        self.accepts = 0
        self.talk = threading.Event()
        self.talk.set()
        self.stop = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        self.srv.settimeout(0.1)
        while not self.stop.is_set():
            try:
                c, _ = self.srv.accept()
            except socket.timeout:
                continue
            except OSError:  # closed by close()
                return
            self.accepts += 1
            self.client = c
            try:
                while not self.stop.is_set() and self.client is c:
                    if self.talk.is_set():
                        c.sendall(b"$abc\r\n")
                    time.sleep(0.02)
            except OSError:
                pass

    def drop(self):
        c, self.client = self.client, None
        if c is not None:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    def close(self):
        self.stop.set()
        self.drop()
        self.srv.close()


def test_socket_url_reconnects_after_the_device_drops():
    srv = _Server()
    link = SerialLink(f"socket://127.0.0.1:{srv.port}", 115200, reopen_after_s=None, name="t").start()
    try:
        assert _wait(lambda: link.status().rx_bytes > 20)
        srv.drop()
        assert _wait(lambda: link.status().generation >= 2, timeout=8), link.status()
        st = link.status()
        assert st.reopen_attempts >= 1 and st.connected
        n = st.rx_bytes
        assert _wait(lambda: link.status().rx_bytes > n)
    finally:
        link.close()
        srv.close()


def test_a_silent_port_is_reopened_and_reported():
    srv = _Server()
    link = SerialLink(f"socket://127.0.0.1:{srv.port}", 115200, reopen_after_s=0.3, name="t").start()
    sil = Silence(0.2)
    try:
        assert _wait(lambda: link.status().rx_bytes > 0)
        assert sil.check(link.status(), time.monotonic_ns()) == ""
        srv.talk.clear()
        assert _wait(lambda: "no bytes" in sil.check(link.status(), time.monotonic_ns()), timeout=3)
        assert _wait(lambda: link.status().generation >= 3, timeout=5)  # re-opened because silent, repeatedly
        assert "no bytes" in sil.check(link.status(), time.monotonic_ns())  # a re-open does not hide the silence
        srv.talk.set()
        assert _wait(lambda: sil.check(link.status(), time.monotonic_ns()) == "")
    finally:
        link.close()
        srv.close()


def test_bytes_that_never_make_a_frame_are_silence_and_the_baud_is_probed_again():
    dev = PtyDevice().start()
    # --baud auto as the HWT905 bridge has it; nothing valid on the line yet, so it listens at the first rate
    link = SerialLink(dev.path, [115200, 9600], probe=H.probe, probe_s=0.1, reopen_after_s=0.4, name="t").start()
    sil = Silence(0.2)

    def talking(data, pred):
        """The device keeps writing ``data`` while we wait for ``pred``."""
        def check():
            dev.send(data)
            return pred(link.status())
        return check

    try:
        link.note_frames(None)  # what a bridge core does every step: it parses frames, and has found none
        noise = b"\x00\xf0 a line read at the wrong baud \xff\r\n"
        assert _wait(talking(noise, lambda st: st.rx_bytes > 0 and "bytes but no valid frame for" in
                             sil.check(st, time.monotonic_ns())), timeout=3), link.status()
        st = link.status()
        assert "baud or wiring?" in sil.check(st, time.monotonic_ns()) and st.silent_s(time.monotonic_ns()) < 0.2
        # bytes flow, yet the port is closed and every rate probed again, over and over
        assert _wait(talking(noise, lambda st: st.reopen_attempts >= 2), timeout=5), link.status()
        frames = b"".join(hwt905_group(gyro_dps=(0, 0, k)) for k in range(3))
        assert _wait(talking(frames, lambda st: st.connected and st.generation >= 2 and st.error == ""),
                     timeout=5), link.status()
        link.note_frames(time.monotonic_ns())  # the core found a frame again
        assert sil.check(link.status(), time.monotonic_ns()) == ""
    finally:
        link.close()
        dev.close()


def test_a_pty_that_goes_away_is_reported_down_and_writes_are_refused():
    dev = PtyDevice().start()
    link = SerialLink(dev.path, 9600, reopen_after_s=None, name="t").start()
    try:
        assert link.write(b"x") and _wait(lambda: bytes(dev.received) == b"x")
        dev.close()  # the device node disappears (like unplugging a USB adapter)
        assert _wait(lambda: not link.status().connected, timeout=5), link.status()
        assert "down" in Silence().check(link.status(), time.monotonic_ns())
        assert not link.write(b"y") and link.status().tx_dropped >= 1
    finally:
        link.close()


def test_a_failed_write_closes_the_port_without_locking_up_the_link():
    """A cable pulled while a command is being written: the write fails, the port is reported down, and the link
    goes on (the next write is refused at once; the reader re-opens). It once closed the port under its own
    non-re-entrant write lock and hung the bridge, so nothing reported the WHILL gone."""
    import serial

    class Port:
        in_waiting = 0

        def __init__(self):
            self.closed = False

        def write(self, data):
            raise serial.SerialException("write failed: [Errno 5] Input/output error")

        def read(self, n):
            time.sleep(0.01)
            return b""

        def close(self):
            self.closed = True

    ports = []

    def opener(port, baud, **kw):
        ports.append(Port())
        return ports[-1]

    link = SerialLink("fake", 9600, reopen_after_s=None, opener=opener, name="t").start()
    done = threading.Event()
    try:
        result = []
        threading.Thread(target=lambda: (result.append(link.write(b"x")), done.set()), daemon=True).start()
        assert done.wait(5), "the failed write never returned: the link locked itself up"
        assert result == [False] and ports[0].closed
        assert link.status().tx_dropped == 1 and "write failed" in link.status().error
        assert _wait(lambda: len(ports) >= 2 and link.status().connected), "the reader did not re-open the port"
    finally:
        if done.is_set():  # a locked-up link would hang close() too: fail, do not hang the suite
            link.close()


def test_a_device_path_is_opened_exclusively():
    dev = PtyDevice().start()
    a = SerialLink(dev.path, 9600, name="a").start()
    try:
        with pytest.raises(PortError, match=f"cannot open serial port {dev.path}"):
            SerialLink(dev.path, 9600, name="b").start()
    finally:
        a.close()
        dev.close()
