"""What the node shell and the runner do with input that breaks something: an oversized sample, a decoder bug, a
core that raises on one message (rejected, the node goes on) against a core whose own logic keeps failing (the
process exits for a restart). No Zenoh: the shell gets a stand-in session that records what it publishes."""

from __future__ import annotations

import logging

import pytest

from bus import core as core_mod
from bus import keys as K
from bus import messages as M
from bus.codec import decode, encode
from bus.core import Core, CoreRunner, Out, _RateLimitedLog
from bus.shell import MAX_STEP_ERRORS, NodeShell
from units import NS as S


class Publisher:
    def __init__(self, sent: list):
        self.sent = sent

    def put(self, payload, attachment=None):
        self.sent.append((bytes(payload), attachment))


class Session:
    def __init__(self):
        self.sent: list = []

    def declare_publisher(self, key, **_):
        return Publisher(self.sent)


class Picky(Core):
    """Forwards the throttle of the newest command; its step raises on a throttle of exactly 0.5 (a message that
    passes the schema but that this core cannot take), and on every step once ``broken`` is set (its own bug)."""

    name = "picky"
    inputs = {"cmd": "control.cmd"}
    outputs = ("control.actuator",)
    rate_hz = 20.0
    wake_on = ("cmd",)
    grace_s = 0.0

    def __init__(self):
        super().__init__()
        self.broken = False
        self.gen_changes = 0

    def step(self, inp, now_ns):
        if self.broken:
            raise RuntimeError("own bug")
        for m in inp.new["cmd"]:
            if m["throttle"] == 0.5:
                raise ZeroDivisionError("cannot take 0.5")
        c = inp.latest.get("cmd")
        th = c["throttle"] if c else 0.0
        return [Out("control.actuator", {"engaged": True, "reason": "", "filter_active": False, "steering": 0.0,
                                         "throttle": th, "plan_age_ms": 0.0})]

    def on_generation_change(self, name, old, new):
        self.gen_changes += 1
        if new == 666:
            raise KeyError("cannot reset")


def _cmd(th, seq=0, gen=1):
    return encode("DriveCommand", {"steering": 0.0, "throttle": th, "plan_seq": -1}, seq=seq, stamp_ns=5,
                  source="t", gen=gen)


def _shell():
    session = Session()
    shell = NodeShell(Picky(), session, gen=7)
    return shell, session


def _published_throttle(session) -> float:
    return decode(session.sent[-1][0])["throttle"]


def test_a_step_that_raises_on_one_message_rejects_it_and_the_node_goes_on(caplog):
    shell, session = _shell()
    r = shell.runner
    arrivals = []
    observe = r.fresh["cmd"].observe
    r.fresh["cmd"].observe = lambda *a, **k: arrivals.append(a[0]) or observe(*a, **k)
    r.receive("cmd", *_cmd(0.3, seq=0), S)
    assert shell._step(S) and _published_throttle(session) == 0.3
    r.receive("cmd", *_cmd(0.5, seq=1), 2 * S)
    with caplog.at_level(logging.ERROR):
        assert shell._step(2 * S)  # no exit
    assert "step failed on new input; rejecting it" in caplog.text and "ZeroDivisionError" in caplog.text
    assert shell.step_errors == 0 and shell.step_rejected == 1 and r.rejected["cmd"] == 1
    assert "step raised ZeroDivisionError: cannot take 0.5 (seq 1 from t)" in r.last_reject["cmd"]
    # the retry ran without it: the previous command is the newest again, and the input is invalid
    assert _published_throttle(session) == 0.3 and r.latest["cmd"].seq == 0
    st = r.status_fields(2 * S)["inputs"]["cmd"]
    assert not st["valid"] and "rejected: step raised" in st["reason"]
    # a rejection after acceptance is not a second arrival
    assert arrivals == [S, 2 * S]
    # a good message makes the input valid again
    r.receive("cmd", *_cmd(0.4, seq=2), 3 * S)
    assert shell._step(3 * S) and _published_throttle(session) == 0.4
    assert r.status_fields(3 * S)["inputs"]["cmd"]["valid"]


def test_a_message_that_keeps_coming_never_kills_the_node():
    shell, _ = _shell()
    for k in range(3 * MAX_STEP_ERRORS):
        shell.runner.receive("cmd", *_cmd(0.5, seq=k), (k + 1) * S)
        assert shell._step((k + 1) * S)
    assert shell.step_rejected == 3 * MAX_STEP_ERRORS and shell.step_errors == 0


def test_the_node_s_own_failures_still_end_the_process():
    shell, _ = _shell()
    shell.core.broken = True
    for k in range(MAX_STEP_ERRORS - 1):
        shell.runner.receive("cmd", *_cmd(0.2, seq=k), (k + 1) * S)  # with new input: retried, fails again
        assert shell._step((k + 1) * S)
    assert shell.step_errors == MAX_STEP_ERRORS - 1 and shell.step_rejected == MAX_STEP_ERRORS - 1
    assert not shell._step(MAX_STEP_ERRORS * S)  # no new input: the node's own logic; the limit is reached


def test_an_oversized_sample_is_rejected_before_it_is_copied():
    shell, _ = _shell()
    spec = K.spec("control.cmd")

    class Huge:
        def __len__(self):
            return spec.max_sample_bytes + 1

        def to_bytes(self):
            raise AssertionError("an oversized sample must not be copied")

    class Sample:
        payload, attachment = Huge(), None

    shell._callback("cmd")(Sample())
    assert not shell._drain()
    assert shell.runner.rejected["cmd"] == 1 and "more than the key's limit" in shell.runner.last_reject["cmd"]


def test_a_decoder_bug_is_a_rejection_not_a_crash(monkeypatch):
    r = CoreRunner(Picky(), start_ns=0)

    def broken(*a, **kw):
        raise IndexError("a bug in the decoder")

    monkeypatch.setattr(core_mod, "decode", broken)
    assert r.receive("cmd", *_cmd(0.3), S) is None
    assert r.rejected["cmd"] == 1 and r.last_reject["cmd"] == "decoder failed (IndexError)"


def test_a_generation_change_the_core_cannot_take_rejects_that_message():
    r = CoreRunner(Picky(), start_ns=0)
    assert r.receive("cmd", *_cmd(0.3, gen=1), S) is not None
    assert r.receive("cmd", *_cmd(0.3, gen=666), 2 * S) is None
    assert r.rejected["cmd"] == 1 and "on_generation_change raised KeyError" in r.last_reject["cmd"]
    assert r.latest["cmd"].gen == 1 and r.fresh["cmd"].generation == 1
    assert r.receive("cmd", *_cmd(0.3, gen=2), 3 * S) is not None and r.core.gen_changes == 2


def test_rejection_logs_stay_bounded_whatever_the_reasons(caplog):
    lim = _RateLimitedLog(max_kinds=8)
    with caplog.at_level(logging.WARNING):
        for k in range(1000):
            lim(logging.WARNING, ("reject", "cmd", f"reason {k}"), k, f"rejected {k}")
    assert len(lim._last) <= 9
    assert len(caplog.records) < 20  # the first eight reasons, then one shared entry per period


@pytest.mark.parametrize("n", [1, 3])
def test_a_good_step_after_a_rejection_resets_nothing_it_should_not(n):
    shell, session = _shell()
    for k in range(n):
        shell.runner.receive("cmd", *_cmd(0.5, seq=k), S + k)
    shell.runner.receive("cmd", *_cmd(0.6, seq=n), S + n)
    assert shell._step(2 * S)  # the step saw n bad ones and a good one: all of them are rejected
    assert shell.step_rejected == n + 1 and shell.runner.latest.get("cmd") is None
    assert _published_throttle(session) == 0.0


class Scribbler(Core):
    """Writes into the frame it receives, as a core that forgot the arrays are shared would."""

    name = "scribbler"
    inputs = {"rgbd": "camera.rgbd"}
    outputs = ("control.actuator",)
    rate_hz = 0.0
    wake_on = ("rgbd",)
    grace_s = 0.0

    def step(self, inp, now_ns):
        for m in inp.new["rgbd"]:
            m["rgb"][0, 0, 0] = 255
        return []


def test_a_core_that_writes_into_a_received_frame_gets_a_named_rejection_and_the_node_goes_on():
    shell = NodeShell(Scribbler(), Session(), gen=7)
    fields, arrays = M.example("RGBD")
    payload, att = encode("RGBD", fields, arrays, seq=0, stamp_ns=5, source="cam", gen=1)
    # even from a writable buffer the arrays are read-only views: the buffer stays as it was sent
    buf = bytearray(payload)
    assert shell.runner.receive("rgbd", buf, att, S) is not None
    assert shell._step(S)
    assert shell.step_rejected == 1 and shell.step_errors == 0
    assert "step raised ValueError: assignment destination is read-only" in shell.runner.last_reject["rgbd"]
    assert buf == payload
