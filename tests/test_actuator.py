"""The actuator gate: no motion before fresh inputs, stop within one cycle of staleness, clamps, re-send rate."""

from __future__ import annotations

import pytest

from nodes.actuator import ActuatorConfig, ActuatorCore
from bus import keys as K
from bus.codec import decode, encode
from bus.core import CoreRunner
from bus.lockstep import Lockstep
from bus.messages import example
from units import NS as S, NS_PER_MS as MS


def _plan(steer=0.0, thr=0.5, camera_ns=0):
    f, a = example("Prediction")
    f.update(steering=steer, throttle=thr, camera_stamp_ns=camera_ns)
    return f


def _route(arrived=False):
    f, _ = example("LocalRoute")
    f.update(arrived=arrived)
    return f


class Feed:
    """Feeds the actuator's inputs by hand; the wall clock equals the runner clock."""

    def __init__(self, cfg=None):
        self.r = CoreRunner(ActuatorCore(cfg or ActuatorConfig(engage_at_start=True, grace_s=0.5)), start_ns=0)
        self.seq = 0

    def put(self, name, mtype, fields, t, valid=True):
        self.seq += 1
        self.r.receive(name, *encode(mtype, fields, seq=self.seq, stamp_ns=t, source="t", gen=1, valid=valid), t)

    def plan(self, t, steer=0.0, thr=0.5, camera_ns=None):
        self.put("plan", "Prediction", _plan(steer, thr, t if camera_ns is None else camera_ns), t)

    def sensors(self, t, arrived=False):
        self.put("whill", "WhillState", example("WhillState")[0], t)
        self.put("route", "LocalRoute", _route(arrived), t)

    def step(self, t):
        outs = self.r.step(t)
        cmd = decode(outs[0].payload)
        return cmd, self.r.core


def test_no_motion_before_every_input_is_fresh():
    f = Feed()
    f.plan(1 * S)
    cmd, core = f.step(1 * S)
    assert cmd["throttle"] == 0 and "whill" in core.reason and "route" in core.reason
    f.sensors(1 * S + MS)
    cmd, core = f.step(1 * S + 2 * MS)
    assert cmd["throttle"] == 0.5 and core.engaged and cmd["plan_seq"] >= 0


def test_starts_disengaged_and_engages_on_request():
    f = Feed(ActuatorConfig(grace_s=0.5))
    f.plan(S)
    f.sensors(S)
    cmd, core = f.step(S)
    assert cmd["throttle"] == 0 and core.reason == "disengaged"
    f.put("engage", "EngageRequest", {"engage": True, "requester": "test"}, S + MS)
    cmd, core = f.step(S + 2 * MS)
    assert cmd["throttle"] == 0.5
    f.put("engage", "EngageRequest", {"engage": False, "requester": "test"}, S + 3 * MS)
    cmd, _ = f.step(S + 4 * MS)
    assert cmd["throttle"] == 0


def test_stops_within_one_cycle_when_the_plan_goes_stale():
    f = Feed()
    f.plan(S)
    t = S
    # 20 Hz cycles with fresh sensors but no new plan: the plan's budget is 0.6 s.
    while True:
        t += 50 * MS
        f.sensors(t)
        cmd, core = f.step(t)
        if t - S <= 600 * MS:
            assert cmd["throttle"] == 0.5, (t - S) / MS
        else:
            assert cmd["throttle"] == 0 and "plan: stale" in core.reason
            break


def test_a_plan_from_an_old_camera_frame_is_not_acted_on():
    f = Feed()
    f.sensors(2 * S)
    f.plan(2 * S, camera_ns=1 * S)  # the frame behind it is a second old
    cmd, core = f.step(2 * S)
    assert cmd["throttle"] == 0 and "stale camera frame" in core.reason


def test_clamps_and_steering_rate_limit_with_filter_flag():
    f = Feed(ActuatorConfig(engage_at_start=True, max_throttle=0.4, max_steer_step=0.2, grace_s=0.5))
    f.sensors(S)
    f.plan(S, steer=1.0, thr=0.9)
    outs = f.r.step(S)
    cmd = decode(outs[0].payload)
    state = decode(outs[1].payload)
    assert cmd["throttle"] == 0.4 and cmd["steering"] == pytest.approx(0.2)
    assert state["filter_active"] and state["engaged"]
    steer = [f.step(S + i * 50 * MS)[0]["steering"] for i in range(1, 6)]  # 20 Hz cycles
    assert steer == pytest.approx([0.4, 0.6, 0.8, 1.0, 1.0])


def test_a_new_plan_is_commanded_at_once_between_cycles():
    """A plan that arrives between two 20 Hz cycles wakes the actuator: its command goes out at the arrival, through
    the same gate, without a state message (those keep to the cycles)."""
    ls = Lockstep()
    r = ls.add(ActuatorCore(ActuatorConfig(engage_at_start=True, grace_s=0.5)))
    sent = []
    ls.tap(lambda m, t: sent.append((m.name, t, decode(m.payload))))

    def feed(t, *msgs):
        for name, mtype, fields in msgs:
            payload, att = encode(mtype, fields, seq=t // MS, stamp_ns=t, source="t", gen=1)
            ls.publish([_ext(name, payload, att)], t)

    # 20 ms after every cycle (cycles at 0, 50, 100, ... ms): wheel states at 20 Hz, route and plans at 10 Hz
    for k in range(40):
        t = k * 50 * MS + 20 * MS
        ls.run_until(t)
        feed(t, ("whill.state", "WhillState", example("WhillState")[0]))
        if k % 2 == 0:
            feed(t, ("route.local", "LocalRoute", _route()),
                 ("plan.prediction", "Prediction", _plan(0.0, 0.3 + 0.01 * (k // 2), t)))
    ls.run_until(2 * S)
    on_plan = [(t, c) for n, t, c in sent if n == "control.cmd" and t % (50 * MS)]
    assert len(on_plan) == 20 and r.core.counters["commands_on_plan"] == 20
    assert [t for t, _ in on_plan] == [k * 100 * MS + 20 * MS for k in range(20)]
    assert [c["throttle"] for _, c in on_plan[-15:]] == pytest.approx([0.3 + 0.01 * k for k in range(5, 20)])
    assert all(t % (50 * MS) == 0 for n, t, _ in sent if n == "control.actuator")
    assert ls.counts["control.actuator"] == 21 and ls.counts["control.cmd"] == 41 + 20  # the cycles, unchanged


def test_a_command_on_a_plan_cannot_steer_faster_than_the_cycles():
    """The steering limit is per cycle's worth of time: a plan 10 ms after a cycle may move the steering 1/5 of a
    step, the next cycle the other 4/5; over the two, one step, as without the extra command."""
    f = Feed(ActuatorConfig(engage_at_start=True, max_steer_step=0.2, grace_s=0.5))
    f.sensors(S)
    f.plan(S, steer=0.0)
    assert f.step(S)[0]["steering"] == 0.0
    f.plan(S + 10 * MS, steer=1.0)
    assert f.r.step(S + 10 * MS, tick=False) and f.r.core.steering == pytest.approx(0.04)
    assert f.step(S + 50 * MS)[0]["steering"] == pytest.approx(0.2)
    f.plan(S + 50 * MS, steer=-1.0)  # at the same instant as the cycle: no time has passed, no steering change
    cmd = decode(f.r.step(S + 50 * MS, tick=False)[0].payload)
    assert cmd["steering"] == pytest.approx(0.2) and cmd["plan_seq"] >= 0
    assert f.step(S + 10 * S)[0]["steering"] == pytest.approx(0.0)  # a long pause allows one step, not more


def test_a_command_on_a_plan_keeps_every_stop():
    """The gate is the same for a command on a plan: a plan from an old frame, an invalid plan, a disengage or stale
    sensors stop the vehicle at once, and the cycles still stop it when the plans stop coming."""
    f = Feed()
    f.sensors(S)
    f.plan(S)
    assert f.step(S)[0]["throttle"] == 0.5
    f.plan(S + 10 * MS, camera_ns=0)  # a plan made from a frame a second old
    cmd = decode(f.r.step(S + 10 * MS, tick=False)[0].payload)
    assert cmd["throttle"] == 0 and cmd["plan_seq"] == -1 and "stale camera frame" in f.r.core.reason
    f.put("plan", "Prediction", _plan(0.0, 0.5, S + 20 * MS), S + 20 * MS, valid=False)
    cmd = decode(f.r.step(S + 20 * MS, tick=False)[0].payload)
    assert cmd["throttle"] == 0 and "plan" in f.r.core.reason
    f.plan(S + 30 * MS)
    assert decode(f.r.step(S + 30 * MS, tick=False)[0].payload)["throttle"] == 0.5
    f.put("engage", "EngageRequest", {"engage": False, "requester": "test"}, S + 40 * MS)
    f.plan(S + 40 * MS)
    cmd = decode(f.r.step(S + 40 * MS, tick=False)[0].payload)
    assert cmd["throttle"] == 0 and f.r.core.reason == "disengaged"
    f.put("engage", "EngageRequest", {"engage": True, "requester": "test"}, S + 45 * MS)
    f.plan(S + 700 * MS)  # whill and route last came at 1 s: stale by now
    cmd = decode(f.r.step(S + 700 * MS, tick=False)[0].payload)
    assert cmd["throttle"] == 0 and "whill" in f.r.core.reason


def _ext(name, payload, att):
    """A message from outside the lockstep (what another process would have published)."""
    from bus.core import Encoded

    s = K.spec(name)
    return Encoded(name, s.key("sim"), payload, att, s)


def test_route_completed_stops():
    f = Feed()
    f.plan(S)
    f.sensors(S, arrived=True)
    cmd, core = f.step(S)
    assert cmd["throttle"] == 0 and core.reason == "route completed"


def test_resend_rate_is_20_hz_and_state_10_hz():
    ls = Lockstep()
    ls.add(ActuatorCore(ActuatorConfig(grace_s=0.5)))
    ls.run_for(2.0)
    assert ls.counts["control.cmd"] == 41  # t = 0, 0.05, ..., 2.0
    assert ls.counts["control.actuator"] == 21


@pytest.mark.parametrize("rate_hz", [10.0, 15.0, 35.0, 100.0])
def test_state_rate_never_falls_below_the_key_table(rate_hz):
    """The state goes out every n-th cycle with n rounded down (35 Hz rounded to every 4th would be 8.75 Hz)."""
    ls = Lockstep()
    ls.add(ActuatorCore(ActuatorConfig(rate_hz=rate_hz, grace_s=0.5)))
    ls.run_for(2.0)
    assert ls.counts["control.actuator"] / 2.0 >= K.spec("control.actuator").rate_hz


def test_a_restarted_planner_is_rate_limited_from_the_commanded_steering():
    """A new plan generation does not reset the steering: its first plan is eased into from the steering commanded
    now, like any other plan (a reset to 0 would be the jerk the limit prevents)."""
    f = Feed(ActuatorConfig(engage_at_start=True, max_steer_step=0.2, grace_s=0.5))
    t = S
    for _ in range(5):
        f.sensors(t)
        f.plan(t, steer=1.0)
        cmd, _ = f.step(t)
        t += 50 * MS
    assert cmd["steering"] == pytest.approx(1.0)
    f.sensors(t)
    f.r.receive("plan", *encode("Prediction", _plan(-1.0, 0.5, t), seq=1, stamp_ns=t, source="t", gen=2), t)
    cmd, core = f.step(t)
    assert core.counters["plan_generation_changes"] == 1
    assert core.engaged and cmd["plan_seq"] == 1  # driving on the new generation's plan
    assert cmd["steering"] == pytest.approx(0.8)


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="200 ms"):
        ActuatorConfig(rate_hz=5)
    with pytest.raises(ValueError, match="max_throttle"):
        ActuatorConfig(max_throttle=0)
