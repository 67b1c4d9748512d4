"""Freshness tracker: waiting in the grace period, alive/stale, rate, validity, generation changes."""

from nodes import keys as K
from nodes.freshness import FreshnessSet, InputMonitor

S = 1_000_000_000


def test_waiting_then_never_received():
    m = InputMonitor(K.spec("gnss.fix"), start_ns=0, grace_s=2.0)
    st = m.status(1 * S)
    assert st.waiting and not st.ok and "waiting" in st.reason
    st = m.status(3 * S)
    assert not st.waiting and not st.ok and st.reason == "never received"


def test_alive_then_stale():
    m = InputMonitor(K.spec("control.cmd"), start_ns=0)  # stale after 0.2 s
    m.observe(S, True, gen=1)
    assert m.status(S + S // 10).alive
    st = m.status(S + S // 2)
    assert not st.alive and not st.ok and "stale" in st.reason


def test_rate_ok_and_low():
    spec = K.spec("gnss.fix")  # 10 Hz, min 6 Hz
    m = InputMonitor(spec, start_ns=0)
    t = 0
    for _ in range(40):
        t += S // 10
        m.observe(t, True, gen=1)
    st = m.status(t)
    assert st.ok and st.rate_ok and abs(st.rate_hz - 10) < 1.5
    for _ in range(20):  # drops to 4 Hz: still alive (0.25 s < 0.5 s budget) but too slow
        t += S // 4
        m.observe(t, True, gen=1)
    st = m.status(t)
    assert st.alive and not st.rate_ok and not st.ok and "rate" in st.reason


def test_invalid_and_rejected_and_recovery():
    m = InputMonitor(K.spec("imu.heading"), start_ns=0)
    m.observe(S, False, gen=1)
    st = m.status(S)
    assert not st.ok and "marked it invalid" in st.reason
    m.observe(S + 1, True, error="field 'x' missing")
    assert "rejected: field 'x' missing" in m.status(S + 1).reason
    m.observe(S + 2, True, gen=1)
    assert m.status(S + 2).valid


def test_generation_change_is_reported_once():
    m = InputMonitor(K.spec("whill.state"), start_ns=0)
    assert m.observe(1, True, gen=5) is False  # the first message is not a change
    assert m.observe(2, True, gen=5) is False
    assert m.observe(3, True, gen=6) is True
    assert m.observe(4, True, gen=6) is False


def test_set_failures_name_the_input():
    fs = FreshnessSet({"gnss": K.spec("gnss.fix"), "imu": K.spec("imu.heading")}, start_ns=0, grace_s=0.0)
    fs["gnss"].observe(S, True, gen=1)
    assert fs.failures(S) == ["imu: never received"]
    assert not fs.all_ok(S)
