"""The shell's wake on arrival: a ``wake_on`` input steps the core at once (not at its next tick), and what arrives
while a step runs is handed to one next step, the newest last, with nothing left queued behind it. The shell's own
loop runs in a thread; the session is a stand-in (no Zenoh), and the test synchronises on what the core records,
never on sleeps."""

from __future__ import annotations

import queue
import threading

from bus.codec import encode
from bus import keys as K
from bus.core import Core, CoreRunner, Encoded
from bus.lockstep import Lockstep
from bus.shell import NodeShell

WAIT_S = 20.0  # generous: a loaded machine must not fail the test, and a passing run never waits this long


class _Session:
    def declare_publisher(self, key, **_):
        raise AssertionError("this core publishes nothing")


class _Bytes:
    def __init__(self, b: bytes):
        self.b = b

    def __len__(self):
        return len(self.b)

    def to_bytes(self):
        return self.b


class _Sample:
    def __init__(self, payload, attachment):
        self.payload = _Bytes(payload)
        self.attachment = None if attachment is None else _Bytes(attachment)


class Waker(Core):
    """Records every step (tick or arrival, the seqs that arrived, the newest); can hold a step until released."""

    name = "waker"
    inputs = {"cmd": "control.cmd"}
    outputs = ()
    rate_hz = 0.01  # a tick at start, the next one 100 s later: every other step of the test is an arrival's
    wake_on = ("cmd",)
    grace_s = 0.0

    def __init__(self):
        super().__init__()
        self.steps: queue.Queue = queue.Queue()
        self.hold = False
        self.held = threading.Event()
        self.release = threading.Event()

    def step(self, inp, now_ns):
        latest = inp.latest.get("cmd")
        self.steps.put((inp.tick, [m.seq for m in inp.new["cmd"]], None if latest is None else latest.seq))
        if self.hold:
            self.hold = False
            self.held.set()
            self.release.wait(WAIT_S)
        return []


def _send(shell, seq):
    payload, att = encode("DriveCommand", {"steering": 0.0, "throttle": 0.1, "plan_seq": -1}, seq=seq,
                          stamp_ns=5, source="t", gen=1)
    shell._callback("cmd")(_Sample(payload, att))


def test_an_arrival_steps_the_core_at_once_and_a_burst_is_one_step_on_the_newest():
    core = Waker()
    shell = NodeShell(core, _Session(), gen=1)
    loop = threading.Thread(target=shell.run, daemon=True)
    loop.start()
    try:
        assert core.steps.get(timeout=WAIT_S) == (True, [], None)  # the first tick, at start
        _send(shell, 0)
        assert core.steps.get(timeout=WAIT_S) == (False, [0], 0)  # woken by the arrival, 100 s before the tick
        core.hold = True
        _send(shell, 1)
        assert core.steps.get(timeout=WAIT_S) == (False, [1], 1)
        assert core.held.wait(WAIT_S)
        for seq in range(2, 8):  # six arrive while the step runs; the queue keeps the newest four
            _send(shell, seq)
        core.release.set()
        assert core.steps.get(timeout=WAIT_S) == (False, [4, 5, 6, 7], 7)  # one step, on the newest
    finally:
        shell.stop_event.set()
        shell.wake.set()
        loop.join(WAIT_S)
    assert not loop.is_alive()
    assert core.steps.empty() and shell.steps == 4  # nothing was left behind to step on
    assert shell.dropped["cmd"] == 2


def test_lockstep_tells_ticks_from_arrivals():
    """In lockstep an arrival steps the core at its instant (tick False), a tick at the tick's (tick True); two
    arrivals at one instant are one step."""
    core = Waker()
    core.rate_hz = 10.0
    ls = Lockstep()
    r: CoreRunner = ls.add(core)
    ls.run_until(130_000_000)
    payload, att = encode("DriveCommand", {"steering": 0.0, "throttle": 0.1, "plan_seq": -1}, seq=3,
                          stamp_ns=5, source="t", gen=1)
    spec = K.spec("control.cmd")
    ls.publish([Encoded(spec.name, spec.key("sim"), payload, att, spec)], 130_000_000)
    ls.run_until(200_000_000)
    # a message at the instant of a tick, after the tick ran: the arrival still gets its own step at that instant
    payload, att = encode("DriveCommand", {"steering": 0.0, "throttle": 0.1, "plan_seq": -1}, seq=4,
                          stamp_ns=5, source="t", gen=1)
    ls.publish([Encoded(spec.name, spec.key("sim"), payload, att, spec), Encoded(spec.name, spec.key("sim"),
                *encode("DriveCommand", {"steering": 0.0, "throttle": 0.1, "plan_seq": -1}, seq=5, stamp_ns=5,
                        source="t", gen=1), spec)], 200_000_000)
    ls.run_until(250_000_000)
    steps = [core.steps.get_nowait() for _ in range(core.steps.qsize())]
    assert steps == [(True, [], None), (True, [], None), (False, [3], 3), (True, [], 3), (False, [4, 5], 5)]
    assert r.last_step_ns == 200_000_000
