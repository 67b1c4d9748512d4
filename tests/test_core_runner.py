"""CoreRunner and Lockstep: decoding at the input, rejects counted, generations, deterministic scheduling."""

import numpy as np

from bus.codec import decode, encode
from bus.core import Core, CoreRunner, Out
from bus.lockstep import Lockstep, decoded
from bus.messages import example
from units import NS as S


class Echo(Core):
    name = "echo"
    inputs = {"cmd": "control.cmd"}
    outputs = ("whill.state",)
    rate_hz = 20.0
    grace_s = 0.0

    def __init__(self):
        super().__init__()
        self.resets = []

    def step(self, inp, now_ns):
        c = inp.fresh("cmd")
        th = c["throttle"] if c else 0.0
        return [Out("whill.state", dict(left_radps=th, right_radps=th, applied_steering=0.0, applied_throttle=th,
                                        applied_source="cmd" if c else "none", power_on=True, error_code=0),
                    valid=inp.ok())]

    def on_generation_change(self, name, old, new):
        self.resets.append((name, old, new))


class Commander(Core):
    name = "commander"
    inputs = {"state": "whill.state"}
    outputs = ("control.cmd",)
    rate_hz = 0
    wake_on = ("state",)

    def step(self, inp, now_ns):
        n = len(inp.new["state"])
        return [Out("control.cmd", {"steering": 0.0, "throttle": min(1.0, 0.1 * n + 0.3), "plan_seq": -1})]


def _cmd(th, gen=1, seq=0):
    return encode("DriveCommand", {"steering": 0.0, "throttle": th, "plan_seq": -1}, seq=seq, stamp_ns=5,
                  source="t", gen=gen)


def test_runner_rejects_bad_payload_and_marks_input_invalid():
    r = CoreRunner(Echo(), start_ns=0)
    assert r.receive("cmd", b"\x00garbage", None, S) is None
    assert r.rejected["cmd"] == 1 and "malformed" in r.last_reject["cmd"]
    out = r.step(S)
    m = decode(out[0].payload)
    assert not m.valid and m["applied_throttle"] == 0.0
    assert "rejected" in r.status_fields(S)["inputs"]["cmd"]["reason"]
    r.receive("cmd", *_cmd(0.7), S + 1)
    m = decode(r.step(S + 2)[0].payload)
    assert m.valid and m["applied_throttle"] == 0.7


def test_runner_headers_and_seq():
    r = CoreRunner(Echo(), source="echo-1", gen=77, start_ns=0, wall_offset_ns=1000)
    a = decode(r.step(10)[0].payload)
    b = decode(r.step(20)[0].payload)
    assert (a.seq, b.seq) == (0, 1)
    assert a.source == "echo-1" and a.gen == 77 and a.stamp_ns == 1010


def test_generation_change_reaches_the_core():
    core = Echo()
    r = CoreRunner(core, start_ns=0)
    r.receive("cmd", *_cmd(0.1, gen=1), 1)
    r.receive("cmd", *_cmd(0.1, gen=2), 2)
    assert core.resets == [("cmd", 1, 2)]


def test_output_not_declared_is_refused():
    class Bad(Echo):
        def step(self, inp, now_ns):
            return [Out("gnss.fix", example("GnssFix")[0])]

    r = CoreRunner(Bad(), start_ns=0)
    try:
        r.step(0)
    except ValueError as e:
        assert "not among its outputs" in str(e)
    else:
        raise AssertionError("expected a ValueError")


def _run_once():
    ls = Lockstep()
    trace = []
    ls.tap(lambda m, t: trace.append((t, m.key, bytes(m.payload))))
    ls.add(Echo())
    ls.add(Commander())
    ls.run_for(1.0)
    return trace


def test_lockstep_is_deterministic_and_wakes_subscribers():
    a, b = _run_once(), _run_once()
    assert a == b
    cmds = [t for t in a if t[1].endswith("control/cmd")]
    states = [t for t in a if t[1].endswith("whill/state")]
    assert len(states) == 21 and len(cmds) == len(states)  # the commander steps on every state, at once
    assert all(c[0] == s[0] for c, s in zip(cmds, states))
    last = decode(states[-1][2])
    assert last["applied_throttle"] == 0.4  # 0.1 * 1 new state + 0.3
    assert np.isclose(decoded(type("E", (), {"payload": cmds[0][2], "attachment": None})())["throttle"], 0.4)


def test_an_intermittent_input_going_stale_is_logged_as_information(caplog):
    """The joystick override ends by going quiet: a warning would be noise in every safety-driver takeover."""
    import logging

    class Override(Echo):
        inputs = {"cmd": "control.cmd", "manual": "control.manual"}
        intermittent = ("manual",)

    r = CoreRunner(Override(), start_ns=0)
    r.receive("cmd", *_cmd(0.5), S)
    r.receive("manual", *_cmd(0.2), S)
    with caplog.at_level(logging.INFO, logger="bus.core"):
        r.receive("cmd", *_cmd(0.5, seq=1), 2 * S)
        r.step(2 * S)  # manual (last at 1 s) is stale now, cmd has just arrived
    levels = {rec.getMessage().split(" not ok")[0].split("input ")[-1]: rec.levelno for rec in caplog.records
              if "not ok" in rec.getMessage()}
    assert levels.get("manual") == logging.INFO
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="bus.core"):
        r.step(3 * S)  # cmd now stale too: a warning
    assert any("input cmd not ok" in rec.getMessage() and rec.levelno == logging.WARNING for rec in caplog.records)
