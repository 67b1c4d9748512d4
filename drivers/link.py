"""Byte links between a bridge's pure core and its device: a serial port read on its own thread, or a script.

A bridge core never touches the port. It is given a *link*, and at each ``step`` ``drivers.common.BridgeCore``
hands its pure ``react`` the link's status and the byte chunks that arrived (each stamped with the monotonic and
wall-clock time it was read), then writes the bytes ``react`` returned. The link interface is small on purpose, so
tests and lockstep runs hand the core a ``ScriptedLink`` instead:

    link.poll()        -> list[Chunk]   bytes that arrived since the last poll, oldest first
    link.write(data)   -> bool          queue bytes to the device (False when the port is down)
    link.status()      -> LinkStatus    connected, open generation, last byte and frame times, counters, last error
    link.note_frames(mono_ns | None)    the core's word on when the last *valid* frame arrived (None: none yet)
    link.close()

``SerialLink`` is the real one. Everything about the port lives on its reader thread:

* A device path is opened with an exclusive lock (``flock``): a second process on the same port (two WHILL
  bridges fighting over one chair) fails at start with ``PortError`` instead of reading half the bytes.
* ``--port`` takes a device path (``/dev/ttyUSB0``, a pty such as ``/dev/pts/5``) or any pyserial URL
  (``socket://host:port``, ``rfc2217://...``, ``loop://``). A missing device path or a URL that cannot be opened
  fails at construction with ``PortError`` (a ``ValueError``), which ``bus.shell.node_main`` turns into exit
  code 2 with the message naming the port.
* Reads block for at most ``read_timeout_s`` so the thread notices ``close()``; each read is one ``Chunk``.
* A read or write error (the USB adapter was unplugged, the pty's other side closed) closes the port and the
  thread re-opens it with back-off (``REOPEN_FIRST_S`` doubling to ``REOPEN_MAX_S``: 0.25 s to 1 s), counting
  ``reopen_attempts``.
* A port that stays open but goes silent for ``reopen_after_s`` is closed and re-opened too (cheap, and it clears
  a wedged USB-serial adapter); the core decides separately when silence makes the device ``degraded``. Once the
  core reports frames (``note_frames``), silence means *no valid frame*, not no byte: bytes that never parse (a
  baud mismatch, swapped wires, a device in another output mode) re-open the port too, which re-probes the baud.
* Each successful open increments ``generation``; a core re-sends its start-up commands when it changes.
* ``baud`` may be a list: the port is then *probed* at every (re)open, each rate for ``probe_s``, and the first one
  whose bytes satisfy ``probe(bytes) -> bool`` (e.g. "holds two checksum-valid frames") is kept. Bytes read while
  probing are handed on, stamped with the time they were read.
* Writes take a lock: the core's thread and, for the GNSS bridge, the RTCM forwarder share the port.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable, Iterable, Sequence

from units import NS

log = logging.getLogger(__name__)

# Re-opening a port that went away: trying a missing device path costs one failed open(), so the wait between tries
# only bounds the log and the CPU, not the device. It is kept short because it is what the vehicle waits for after
# a cable is plugged back in: a 4 s unplug with 0.5 s doubling to 5 s had the bridge back 3.5 s after the port
# returned (bench/wire_faults.py); with 0.25 s doubling to 1 s it is back within 1 s.
REOPEN_FIRST_S = 0.25
REOPEN_MAX_S = 1.0


class PortError(ValueError):
    """The port named on the command line cannot be opened at start."""


@dataclass(frozen=True)
class Chunk:
    mono_ns: int  # local monotonic clock when the bytes were read (freshness)
    wall_ns: int  # wall clock when the bytes were read (capture stamp)
    data: bytes


@dataclass(frozen=True)
class LinkStatus:
    port: str
    connected: bool
    generation: int  # successful opens so far (1 after the first)
    opened_mono_ns: int | None  # when the first open succeeded
    last_rx_mono_ns: int | None  # when the last byte arrived (None: never); kept across re-opens
    baud: int | None = None
    rx_bytes: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0  # writes refused while the port was down or timed out
    reopen_attempts: int = 0
    error: str = ""  # the last error, "" when none
    frames_tracked: bool = False  # the core reports valid frames (note_frames): silence counts frames, not bytes
    last_frame_mono_ns: int | None = None  # the last valid frame the core found (None: none yet)

    def silent_s(self, now_ns: int) -> float | None:
        """Seconds without a byte (since the last byte, or since the port first opened); None when never opened.
        A re-open does not reset it: a device that stays silent through re-opens stays silent."""
        ref = self.last_rx_mono_ns if self.last_rx_mono_ns is not None else self.opened_mono_ns
        return None if ref is None else (now_ns - ref) / NS

    def frame_silent_s(self, now_ns: int) -> float | None:
        """Seconds without a valid frame (since the last one, or since the port first opened) when the core
        tracks frames, else ``silent_s``: bytes that never parse are silence too."""
        if not self.frames_tracked:
            return self.silent_s(now_ns)
        ref = self.last_frame_mono_ns if self.last_frame_mono_ns is not None else self.opened_mono_ns
        return None if ref is None else (now_ns - ref) / NS


def is_url(port: str) -> bool:
    return "://" in port


def describe_port_error(port: str, e: BaseException) -> str:
    return f"cannot open serial port {port}: {e}"


def open_serial(port: str, baud: int, *, bytesize: int = 8, parity: str = "N", stopbits: float = 1,
                timeout: float = 0.05, write_timeout: float = 0.2):
    """Opens a device path or pyserial URL; raises ``PortError`` naming the port when it cannot."""
    import serial

    if not is_url(port) and not os.path.exists(port):
        raise PortError(f"serial port {port} not found (is the device plugged in? see drivers/README.md)")
    try:
        s = serial.serial_for_url(port, baudrate=baud, bytesize=bytesize, parity=parity, stopbits=stopbits,
                                  timeout=timeout, write_timeout=write_timeout, do_not_open=True)
        if not is_url(port):
            # flock: a second bridge on the same device fails at once instead of stealing half the bytes
            s.exclusive = True
        s.open()
    except (serial.SerialException, OSError, ValueError) as e:
        raise PortError(describe_port_error(port, e)) from None
    return s


class SerialLink:
    def __init__(self, port: str, baud: int | Sequence[int], *, bytesize: int = 8, parity: str = "N",
                 stopbits: float = 1, probe: Callable[[bytes], bool] | None = None, probe_s: float = 1.0,
                 reopen_after_s: float | None = 3.0, read_timeout_s: float = 0.05, write_timeout_s: float = 0.2,
                 max_chunks: int = 4096, opener: Callable | None = None, name: str = "link"):
        self.port = port
        self.bauds = [int(baud)] if isinstance(baud, int) else [int(b) for b in baud]
        if not self.bauds:
            raise ValueError("no baud rate given")
        if len(self.bauds) > 1 and probe is None:
            raise ValueError("probing several baud rates needs a probe function")
        self.serial_kw = dict(bytesize=bytesize, parity=parity, stopbits=stopbits, timeout=read_timeout_s,
                              write_timeout=write_timeout_s)
        self.probe = probe
        self.probe_s = probe_s
        self.reopen_after_s = reopen_after_s
        self.name = name
        self._opener = opener or open_serial
        self._chunks: deque[Chunk] = deque(maxlen=max_chunks)
        self._wlock = threading.Lock()
        self._slock = threading.Lock()
        self._stop = threading.Event()
        self._ser = None
        self._status = LinkStatus(port, False, 0, None, None)
        self._thread: threading.Thread | None = None
        self._last_open_ns = 0

    # -- start / stop ------------------------------------------------------------------------------------------
    def start(self) -> "SerialLink":
        """Opens the port (raising ``PortError`` if it cannot) and starts the reader thread."""
        self._open(first=True)
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self._close_port("closed")

    # -- the core's side ---------------------------------------------------------------------------------------
    def poll(self) -> list[Chunk]:
        out = []
        q = self._chunks
        while q:
            out.append(q.popleft())
        return out

    def write(self, data: bytes) -> bool:
        import serial

        failed = None
        with self._wlock:
            ser = self._ser
            if ser is None:
                self._update(tx_dropped=self._status.tx_dropped + 1)
                return False
            try:
                ser.write(data)
            except serial.SerialTimeoutException:
                self._update(tx_dropped=self._status.tx_dropped + 1, error="write timed out")
                return False
            except (serial.SerialException, OSError) as e:
                self._update(tx_dropped=self._status.tx_dropped + 1, error=f"write failed: {e}")
                failed = f"write failed: {e}"
            else:
                self._update(tx_bytes=self._status.tx_bytes + len(data))
                return True
        # Closed after the lock is released: _close_port takes it, and it is not re-entrant. Closing inside it
        # deadlocked the core's thread on a failed write, and the reader thread behind it when its read failed too:
        # the bridge went silent instead of reporting its port down (a cable pulled mid-write).
        self._close_port(failed)
        return False

    def status(self) -> LinkStatus:
        return self._status

    def note_frames(self, last_frame_mono_ns: int | None) -> None:
        """The core's parser found its last valid frame in bytes read at ``last_frame_mono_ns`` (None: none yet);
        from the first call on, the port is re-opened (and re-probed) after ``reopen_after_s`` without one."""
        st = self._status
        if not st.frames_tracked or st.last_frame_mono_ns != last_frame_mono_ns:
            self._update(frames_tracked=True, last_frame_mono_ns=last_frame_mono_ns)

    # -- internals ---------------------------------------------------------------------------------------------
    def _update(self, **kw) -> None:
        with self._slock:
            self._status = replace(self._status, **kw)

    def _push(self, data: bytes) -> None:
        now = time.monotonic_ns()
        self._chunks.append(Chunk(now, time.time_ns(), bytes(data)))
        self._update(last_rx_mono_ns=now, rx_bytes=self._status.rx_bytes + len(data))

    def _open(self, first: bool = False) -> bool:
        """Opens the port at the configured rate, or probes the rates. On the first open a failure raises."""
        last_err: Exception | None = None
        for baud in self.bauds:
            try:
                ser = self._opener(self.port, baud, **self.serial_kw)
            except PortError as e:
                if first:
                    raise
                last_err = e
                break  # the port itself is gone; trying other rates will not help
            if len(self.bauds) > 1:
                got = self._probe(ser)
                if got is None:
                    try:
                        ser.close()
                    except Exception:
                        pass
                    continue
            with self._wlock:
                self._ser = ser
            now = time.monotonic_ns()
            self._last_open_ns = now
            self._update(connected=True, generation=self._status.generation + 1,
                         opened_mono_ns=self._status.opened_mono_ns or now, baud=baud, error="")
            if len(self.bauds) > 1:
                log.info("%s: %s answers at %d baud", self.name, self.port, baud)
                self._push(got)
            return True
        if first and last_err is None:
            # Probing found no rate with valid data: keep the first rate and let the core report silence.
            ser = self._opener(self.port, self.bauds[0], **self.serial_kw)
            with self._wlock:
                self._ser = ser
            self._last_open_ns = time.monotonic_ns()
            self._update(connected=True, generation=self._status.generation + 1,
                         opened_mono_ns=self._last_open_ns, baud=self.bauds[0],
                         error=f"no valid data at {', '.join(map(str, self.bauds))} baud")
            log.warning("%s: no valid data from %s at %s baud; listening at %d", self.name, self.port,
                        ", ".join(map(str, self.bauds)), self.bauds[0])
            return True
        self._update(error=str(last_err) if last_err else "no valid data at any baud rate")
        return False

    def _probe(self, ser) -> bytes | None:
        buf = bytearray()
        t_end = time.monotonic() + self.probe_s
        try:
            ser.reset_input_buffer()
        except Exception:
            pass
        while time.monotonic() < t_end and not self._stop.is_set():
            try:
                b = ser.read(max(1, getattr(ser, "in_waiting", 0) or 1))
            except Exception:
                return None
            if b:
                buf += b
                if self.probe(bytes(buf)):
                    return bytes(buf)
        return None

    def _close_port(self, why: str) -> None:
        with self._wlock:
            ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
            self._update(connected=False, error=why if why != "closed" else self._status.error)

    def _run(self) -> None:
        import serial

        backoff = REOPEN_FIRST_S
        quiet = False  # after the first complaint, repeats of the same trouble are logged at DEBUG
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                self._update(reopen_attempts=self._status.reopen_attempts + 1)
                if self._open():
                    backoff = REOPEN_FIRST_S
                    log.log(logging.DEBUG if quiet else logging.INFO, "%s: %s re-opened", self.name, self.port)
                else:
                    log.log(logging.DEBUG if quiet else logging.WARNING, "%s: cannot re-open %s (%s); retrying "
                            f"with back-off up to {REOPEN_MAX_S:g} s", self.name, self.port, self._status.error)
                    quiet = True
                    self._stop.wait(backoff)
                    backoff = min(REOPEN_MAX_S, backoff * 2)
                continue
            try:
                data = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                # TypeError/AttributeError: pyserial's posix port raises them when closed under its feet.
                if self._stop.is_set():
                    break
                log.warning("%s: read from %s failed: %s; re-opening", self.name, self.port, e)
                self._close_port(f"read failed: {e}")
                continue
            if data:
                self._push(data)
            st = self._status
            if quiet and data and (not st.frames_tracked or (st.last_frame_mono_ns or 0) > self._last_open_ns):
                log.info("%s: %s is talking again", self.name, self.port)
                quiet = False
            if self.reopen_after_s is not None:
                # Checked while bytes flow too: once frames are tracked, bytes that never parse are silence.
                now = time.monotonic_ns()
                silent = st.frame_silent_s(now)
                if (silent is not None and silent > self.reopen_after_s
                        and (now - self._last_open_ns) / NS > self.reopen_after_s):
                    byte_silent = st.silent_s(now) or 0.0
                    what = ("bytes but no valid frame" if st.frames_tracked and byte_silent <= self.reopen_after_s
                            else "no bytes")
                    log.log(logging.DEBUG if quiet else logging.WARNING,
                            "%s: %s from %s for %.1f s; re-opening the port every %.1f s%s", self.name, what,
                            self.port, silent, self.reopen_after_s,
                            " and probing the baud rates again" if len(self.bauds) > 1 else "")
                    quiet = True
                    self._close_port(f"{what} for {silent:.1f} s")


class ScriptedLink:
    """A link for tests and lockstep: the test feeds bytes (with times) and reads back what the core wrote."""

    def __init__(self, port: str = "scripted", connected: bool = True):
        self.port = port
        self._pending: list[Chunk] = []
        self.written: list[tuple[int, bytes]] = []  # (index of the write, bytes)
        self._status = LinkStatus(port, connected, 1 if connected else 0, 0 if connected else None, None)
        self.now_ns = 0  # the test's clock, used to stamp writes

    def feed(self, data: bytes, mono_ns: int, wall_ns: int | None = None) -> None:
        self._pending.append(Chunk(mono_ns, mono_ns if wall_ns is None else wall_ns, bytes(data)))
        self._status = replace(self._status, last_rx_mono_ns=mono_ns,
                               rx_bytes=self._status.rx_bytes + len(data))

    def poll(self) -> list[Chunk]:
        out, self._pending = self._pending, []
        return out

    def write(self, data: bytes) -> bool:
        if not self._status.connected:
            self._status = replace(self._status, tx_dropped=self._status.tx_dropped + 1)
            return False
        self.written.append((self.now_ns, bytes(data)))
        self._status = replace(self._status, tx_bytes=self._status.tx_bytes + len(data))
        return True

    def set_connected(self, connected: bool, now_ns: int = 0) -> None:
        gen = self._status.generation + (1 if connected and not self._status.connected else 0)
        self._status = replace(self._status, connected=connected, generation=gen)

    def status(self) -> LinkStatus:
        return self._status

    def note_frames(self, last_frame_mono_ns: int | None) -> None:
        self._status = replace(self._status, frames_tracked=True, last_frame_mono_ns=last_frame_mono_ns)

    def close(self) -> None:
        pass


def chunks_of(data: bytes, sizes: Iterable[int]) -> list[bytes]:
    """Splits ``data`` into pieces of the given sizes (cycled), for tests of parsers fed partial frames."""
    sizes = list(sizes)
    out, i, k = [], 0, 0
    while i < len(data):
        n = max(1, sizes[k % len(sizes)])
        out.append(data[i:i + n])
        i += n
        k += 1
    return out


@dataclass
class Silence:
    """The silence rule every serial bridge shares: a device that sent no byte for ``limit_s`` is silent, and so
    is one whose bytes held no valid frame for ``limit_s`` (when the core tracks frames: a baud mismatch, crossed
    wires, a device in another output mode all send bytes that never parse)."""

    limit_s: float = 1.0

    def check(self, st: LinkStatus, now_ns: int) -> str:
        """'' when fine, else the reason (port down, silent, or talking without a valid frame, for how long)."""
        if not st.connected:
            return f"port {st.port} down ({st.error or 'closed'}), re-opening"
        s = st.silent_s(now_ns)
        if s is not None and s > self.limit_s:
            return f"no bytes from {st.port} for {s:.1f} s"
        f = st.frame_silent_s(now_ns)
        if f is not None and f > self.limit_s:
            baud = f" at {st.baud} baud" if st.baud else ""
            return f"bytes but no valid frame for {f:.1f} s: baud or wiring? ({st.port}{baud})"
        return ""
