"""The shell's heartbeat on a change of state: a core that turns ``degraded`` (a bridge whose device went silent)
or back sends its ``node.status`` at once, with the note that says why, not at the next 1 Hz heartbeat. The
heartbeat's period is set far beyond the test's deadline, so only the change can send it; the session is a
stand-in (no Zenoh) and the test waits on what it was handed, never on sleeps."""

from __future__ import annotations

import queue
import threading

from bus.codec import decode
from bus.core import Core
from bus.shell import NodeShell

WAIT_S = 20.0  # generous for a loaded machine; the heartbeat's own period is longer still
PERIOD_S = 600.0


class _Publisher:
    def __init__(self, sent: queue.Queue):
        self.sent = sent

    def put(self, payload, **_):
        self.sent.put(decode(bytes(payload)).fields)

    def undeclare(self):
        pass


class _Session:
    def __init__(self):
        self.status: queue.Queue = queue.Queue()

    def liveliness(self):
        return self

    def declare_token(self, _key):
        return _Publisher(queue.Queue())

    def declare_publisher(self, key, **_):
        assert key.endswith("/status"), key  # this core publishes nothing else
        return _Publisher(self.status)


class Flaky(Core):
    """Degraded while the test says so, with a reason in its note."""

    name = "flaky"
    inputs = {}
    outputs = ()
    rate_hz = 50.0

    def __init__(self):
        super().__init__()
        self.bad = threading.Event()

    def step(self, inp, now_ns):
        self.note = "device silent" if self.bad.is_set() else "ok"
        return []

    def degraded(self):
        return self.bad.is_set()


def _next_state(session: _Session, state: str) -> dict:
    while True:
        st = session.status.get(timeout=WAIT_S)  # queue.Empty: the change was never sent
        if st["state"] == state:
            return st


def test_turning_degraded_and_back_sends_the_heartbeat_at_once():
    core, session = Flaky(), _Session()
    shell = NodeShell(core, session, gen=1, shm=False)
    shell.status_period_s = PERIOD_S
    shell.start()
    loop = threading.Thread(target=shell.run, daemon=True)
    loop.start()
    try:
        core.bad.set()
        st = _next_state(session, "degraded")
        assert st["note"] == "device silent" and st["node"] == "flaky"
        core.bad.clear()
        st = _next_state(session, "running")
        assert st["note"] == "ok"
    finally:
        shell.stop_event.set()
        loop.join(timeout=WAIT_S)
        shell.close()
    assert not loop.is_alive() and not shell._hb_thread.is_alive()
