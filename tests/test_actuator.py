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


def _plan(steer, thr, camera_ns):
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
    steer = [f.step(S + i * MS)[0]["steering"] for i in range(1, 6)]
    assert steer == pytest.approx([0.4, 0.6, 0.8, 1.0, 1.0])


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
