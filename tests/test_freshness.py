"""Freshness tracker: waiting in the grace period, alive/stale, rate, validity, generation changes."""

from bus import keys as K
from bus.freshness import InputMonitor
from units import NS as S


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


def _feed(m, t0, period_ns, n, gen=1):
    t = t0
    for _ in range(n):
        m.observe(t, True, gen=gen)
        t += period_ns
    return t - period_ns


def test_restarted_publisher_is_judged_on_its_own_arrivals():
    # A 4 Hz plan (min 2.4 Hz, 2 s window) whose publisher is killed and restarted 5 s later: its rate is judged
    # on its own arrivals after 1 s, not on a window with the gap in it (0.5 Hz, for a whole window).
    m = InputMonitor(K.spec("plan.prediction"), start_ns=0)
    t = _feed(m, S, S // 4, 20, gen=1)
    assert m.status(t).ok
    t0 = t + 5 * S
    assert m.observe(t0, True, gen=2) is True
    assert m.status(t0).ok and m.status(t0).rate_hz is None  # one arrival: nothing to judge yet
    t = _feed(m, t0, S // 4, 4, gen=2)
    assert m.status(t).ok and m.status(t).rate_hz is None
    t = _feed(m, t + S // 4, S // 4, 1, gen=2)
    st = m.status(t)
    assert st.ok and st.rate_ok and st.rate_hz >= 4.0, st


def test_gap_without_a_new_generation_starts_a_new_run():
    # A restarted router: the same publisher, silent for 3 s, then at full rate again.
    m = InputMonitor(K.spec("camera.rgbd"), start_ns=0)
    t = _feed(m, S, S // 10, 30)
    t0 = t + 3 * S
    t = _feed(m, t0, S // 10, 4)
    assert m.status(t).ok, m.status(t)


def test_restarted_publisher_that_stays_slow_is_caught():
    # The camera comes back at 4.8 Hz (alive: 0.21 s < 0.35 s, but below its 6 Hz minimum).
    m = InputMonitor(K.spec("camera.rgbd"), start_ns=0)
    t = _feed(m, S, S // 10, 30, gen=1)
    t0 = t + 4 * S
    period = int(S / 4.8)
    t = t0
    for k in range(20):
        m.observe(t, True, gen=2)
        if t - t0 >= 1.2 * S:
            st = m.status(t)  # right at an arrival, where the estimate is highest
            assert st.alive and not st.rate_ok and "rate" in st.reason, (k, st)
        t += period


def test_a_publisher_not_valid_yet_is_waiting_in_the_grace_period_only():
    """The localization publishes route points marked invalid until its first fix: still coming up during the
    grace period (not ok, not logged), a failure after it or once it has been valid; a rejected message never waits."""
    m = InputMonitor(K.spec("gnss.fix"), start_ns=0, grace_s=2.0)
    m.observe(S // 2, False, gen=1)
    st = m.status(S)
    assert st.waiting and not st.ok and "publisher marked it invalid" in st.reason
    m.observe(2 * S + S // 2, False, gen=1)
    assert not m.status(2 * S + S // 2).waiting  # the grace is over
    m = InputMonitor(K.spec("gnss.fix"), start_ns=0, grace_s=2.0)
    m.observe(S // 10, True, gen=1)
    m.observe(2 * S // 10, False, gen=1)
    assert not m.status(3 * S // 10).waiting  # it was valid: invalid now is news
    m = InputMonitor(K.spec("gnss.fix"), start_ns=0, grace_s=2.0)
    m.observe(S // 10, False, gen=1, error="bad field")
    assert not m.status(2 * S // 10).waiting
