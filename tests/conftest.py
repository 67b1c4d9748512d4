"""Shared fixtures: free ports, a real Zenoh router process on 127.0.0.1, child processes whose output lines can
be waited for (readiness is a READY line or an event, never a sleep)."""

from __future__ import annotations

import atexit
import os
import queue
import re
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PROCS = Path(__file__).resolve().parent / "procs"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Every Child still running. A child runs in its own session (so a test can signal its whole process group), which
# also means pytest's own end does not reach it: a pytest killed by SIGTERM (a CI timeout, a Ctrl-C'd wrapper)
# would leave a launched pipeline behind, holding ports and CPU. So the session's end and SIGTERM stop them.
_LIVE: "weakref.WeakSet[Child]" = weakref.WeakSet()


def stop_live_children(timeout: float = 5.0) -> None:
    """SIGTERM every live child's process group (a launcher then stops its own children), SIGKILL what is left."""
    live = [c for c in list(_LIVE) if c.popen.poll() is None]
    for c in live:
        c.signal(signal.SIGTERM)
    t_end = time.monotonic() + timeout
    for c in live:
        try:
            c.popen.wait(max(0.0, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.signal(signal.SIGKILL)


atexit.register(stop_live_children)


def pytest_configure(config):
    if threading.current_thread() is not threading.main_thread():
        return

    def on_sigterm(signum, frame):
        stop_live_children()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.kill(os.getpid(), signal.SIGTERM)  # then die of it, as without this handler

    signal.signal(signal.SIGTERM, on_sigterm)


class Child:
    """A child process whose merged output is read line by line on a thread."""

    def __init__(self, argv: list[str], env: dict | None = None):
        self.argv = argv
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self.popen = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                                      start_new_session=True)
        _LIVE.add(self)
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for raw in iter(self.popen.stdout.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def wait_for(self, pattern: str, timeout: float = 20.0) -> re.Match:
        rx = re.compile(pattern)
        t_end = time.monotonic() + timeout
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                break
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                raise AssertionError(f"{self.argv} exited ({self.popen.wait()}) before printing /{pattern}/:\n"
                                     + "\n".join(self.lines[-30:]))
            m = rx.search(line)
            if m:
                return m
        raise AssertionError(f"no /{pattern}/ from {self.argv} within {timeout} s:\n" + "\n".join(self.lines[-30:]))

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, timeout: float = 5.0) -> int:
        if self.popen.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.popen.wait()
        self._t.join(timeout=2)
        return self.popen.returncode


class WakeProbe:
    """How late this host wakes a sleeping thread, measured while a timing test runs: a thread sleeps 2 ms again and
    again and records each oversleep. A wall-clock timing test on a shared 2-core box measures the host's scheduler
    as well as the code; this puts a number on the host's share, so that the test's bound can be the code's budget
    plus what the host added at that moment, and a failure says which of the two it was."""

    SLEEP_S = 0.002

    def __init__(self):
        self.late_ms: list[float] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(self.SLEEP_S)
            self.late_ms.append((time.monotonic() - t - self.SLEEP_S) * 1e3)

    def __enter__(self) -> "WakeProbe":
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()

    def mean(self) -> float:
        return statistics.fmean(self.late_ms) if self.late_ms else 0.0

    def quantile(self, q: float) -> float:
        late = sorted(self.late_ms)
        return late[min(len(late) - 1, int(q * len(late)))] if late else 0.0


@pytest.fixture
def children():
    made: list[Child] = []

    def spawn(argv: list[str], env: dict | None = None) -> Child:
        c = Child(argv, env)
        made.append(c)
        return c

    yield spawn
    for c in made:
        c.signal(signal.SIGCONT)
        c.stop()


def start_router(spawn, port: int) -> Child:
    r = spawn([sys.executable, "-m", "nodes", "router", "-l", f"tcp/127.0.0.1:{port}", "--log-level", "WARNING"])
    r.wait_for(r"^READY router")
    return r


@pytest.fixture
def router(children):
    port = free_port()
    r = start_router(children, port)
    r.port = port
    r.endpoint = f"tcp/127.0.0.1:{port}"
    return r


@pytest.fixture
def session(router):
    from bus.session import BusArgs, open_session

    s = open_session(BusArgs(connect=[router.endpoint], connect_timeout_s=5))
    yield s
    s.close()


@pytest.fixture(scope="module")
def single_torch_thread():
    """One torch thread for small models: with two, torch's busy-waiting OpenMP threads made the model tests
    several times slower whenever another process used a core (116 s against 19 s). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("single_torch_thread")``."""
    import torch

    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)
