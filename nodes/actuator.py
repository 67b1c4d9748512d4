"""The actuator: the last line of defence between the plan and the wheels.

It turns the latest plan (4 Hz) into drive commands for the WHILL driver: one as soon as a new plan arrives (the
plan does not wait for the next cycle), and one every 20 Hz cycle, because the WHILL drops a command after 200 ms
and must hear from us at >= 10 Hz. Every command, on a plan or on a cycle, passes the same gate. It

* refuses to move until every required input (plan, wheel state, local route) is fresh, valid and at rate,
  and until autonomy is engaged (``control.engage``; disengaged at start unless ``--engage``);
* stops (throttle 0, steering 0) on the first 50 ms cycle in which an input goes stale, a plan is computed from
  a camera frame older than ``max_frame_age_s``, or the route is done; it drives again once all is fresh (the
  reason it stopped is in its state);
* clamps steering to [-1, 1] and throttle to [0, max_throttle], and limits the steering change to
  ``max_steer_step`` per cycle's worth of time since the previous command, so a jumpy plan cannot jerk the vehicle
  and the extra commands on plans cannot steer faster than the cycles alone would; ``filter_active`` says when a
  clamp or limit changed the command;
* publishes its state (engaged, the reason when not, the command, the plan's age) on its cycles, at least at the
  key table's rate for ``control.actuator`` (10 Hz).

Pure core; ``main`` is its process.
"""

from __future__ import annotations

import argparse
import logging
import math
from dataclasses import dataclass

from bus import keys as K
from bus.core import Core, Inputs, Out
from units import NS

log = logging.getLogger(__name__)


@dataclass
class ActuatorConfig:
    rate_hz: float = 20.0
    max_throttle: float = 1.0
    # Largest steering change per cycle's worth of time (20 Hz: per 50 ms): full lock to lock in 0.5 s.
    max_steer_step: float = 0.2
    # A plan made from a camera frame older than this (wall clock, capture to now) is not acted on.
    max_frame_age_s: float = 0.8
    engage_at_start: bool = False
    grace_s: float = 5.0
    # Who the bus lets send control.engage (bus.security.engage_authority), for the engage log line.
    engage_authority: str = "unauthenticated bus: any client could have sent it"

    def __post_init__(self) -> None:
        if not 10.0 <= self.rate_hz <= 100.0:
            raise ValueError(f"actuator rate must be within 10..100 Hz (the WHILL drops commands after 200 ms), "
                             f"got {self.rate_hz}")
        if not 0.0 < self.max_throttle <= 1.0:
            raise ValueError(f"max_throttle must be in (0, 1], got {self.max_throttle}")
        if not 0.0 < self.max_steer_step <= 2.0:
            raise ValueError(f"max_steer_step must be in (0, 2], got {self.max_steer_step}")


class ActuatorCore(Core):
    name = "actuator"
    inputs = {"plan": "plan.prediction", "whill": "whill.state", "route": "route.local", "engage": "control.engage"}
    outputs = ("control.cmd", "control.actuator")
    # A new plan is acted on when it arrives, not up to a cycle later; the cycles keep the watchdog and the resend.
    wake_on = ("plan",)
    rate_hz = ActuatorConfig.rate_hz  # the default; an instance takes its config's
    REQUIRED = ("plan", "whill", "route")

    def __init__(self, config: ActuatorConfig | None = None):
        super().__init__()
        self.cfg = config or ActuatorConfig()
        self.rate_hz = self.cfg.rate_hz
        self.grace_s = self.cfg.grace_s
        self.requested = self.cfg.engage_at_start
        self.steering = 0.0
        self.throttle = 0.0
        self.ticks = 0
        self.period_ns = NS / self.rate_hz
        self.last_cmd_ns: int | None = None
        self.reason = "disengaged"
        self.engaged = False
        # The state goes out every n-th cycle, n rounded down so its rate never falls below the table's.
        self.state_every = max(1, int(self.rate_hz // K.spec("control.actuator").rate_hz))

    # -- the gate ----------------------------------------------------------------------------------------------
    def _hold_reason(self, inp: Inputs) -> str:
        """Why the vehicle must not move now ("" when it may)."""
        if not self.requested:
            return "disengaged"
        bad = inp.failures(*self.REQUIRED)
        if bad:
            return "inputs not ok: " + "; ".join(bad)
        plan = inp.latest["plan"]
        frame_age = (inp.wall_ns - plan["camera_stamp_ns"]) / NS
        if frame_age > self.cfg.max_frame_age_s:
            return f"plan from a stale camera frame ({frame_age:.2f} s old > {self.cfg.max_frame_age_s:g} s)"
        if inp.latest["route"]["arrived"]:
            return "route completed"
        return ""

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        for req in inp.new["engage"]:
            self.requested = bool(req["engage"])
            self.counters["engage_requests"] += 1
            log.warning("%s", engage_log_line(req, self.cfg.engage_authority))
        reason = self._hold_reason(inp)
        plan = inp.latest.get("plan")
        if reason:
            steer_target, throttle_target = 0.0, 0.0
        else:
            steer_target, throttle_target = float(plan["steering"]), float(plan["throttle"])
        # Clamp, then rate-limit steering. A stop is never rate limited: throttle 0 at once, steering eased.
        st = min(1.0, max(-1.0, steer_target))
        th = min(self.cfg.max_throttle, max(0.0, throttle_target))
        if not (math.isfinite(st) and math.isfinite(th)):  # decode rejects NaN; this is belt and braces
            st, th, reason = 0.0, 0.0, reason or "non-finite plan"
        filter_active = st != steer_target or th != throttle_target
        # The steering budget is time, not steps: a command on a plan between two cycles gets the part of a cycle
        # that has passed, the next cycle the rest. Capped at one cycle, so a pause never allows a jump.
        since = self.period_ns if self.last_cmd_ns is None else min(self.period_ns, now_ns - self.last_cmd_ns)
        max_step = self.cfg.max_steer_step * max(0.0, since) / self.period_ns
        d = st - self.steering
        if abs(d) > max_step:
            st = self.steering + math.copysign(max_step, d)
            filter_active = True
        self.last_cmd_ns = now_ns
        self.steering, self.throttle = st, th
        if reason != self.reason:
            self.counters["state_changes"] += 1
        self.reason = reason
        self.engaged = not reason
        self.note = "driving" if self.engaged else reason[:200]
        if reason and reason != "disengaged" and inp.tick:
            self.counters["held_cycles"] += 1
        plan_seq = plan.seq if plan is not None and not reason else -1
        cmd = {"steering": st, "throttle": th, "plan_seq": plan_seq}
        if plan is not None and not reason:
            cmd["plan_stamp_ns"] = int(plan["camera_stamp_ns"])
        outs = [Out("control.cmd", cmd, valid=True)]
        if not inp.tick:  # a command on a new plan, between cycles: the state keeps to the cycles' cadence
            self.counters["commands_on_plan"] += 1
            return outs
        self.ticks += 1
        if (self.ticks - 1) % self.state_every == 0:  # the first cycle, then every n-th
            plan_age = (inp.wall_ns - plan.stamp_ns) / 1e6 if plan is not None else math.nan
            outs.append(Out("control.actuator", {"engaged": self.engaged, "reason": reason,
                                                 "filter_active": filter_active, "steering": st, "throttle": th,
                                                 "plan_age_ms": max(0.0, plan_age) if math.isfinite(plan_age)
                                                 else math.nan}))
        return outs

    def on_generation_change(self, input_name: str, old_gen, new_gen) -> None:
        # Only counted. The steering is deliberately carried over: a restarted planner's first plan is
        # rate limited from the steering the vehicle is commanded now (eased towards 0 while the plan was
        # stale), as any other plan is; resetting it to 0 would make the very jerk the limit prevents.
        if input_name == "plan":
            self.counters["plan_generation_changes"] += 1


def engage_log_line(req, authority: str) -> str:
    """One line per engage/disengage request: what, who says they sent it (header source, generation,
    requester) and who the bus allows to send it (the transport identity, enforced by the router)."""
    what = "ENGAGE" if bool(req["engage"]) else "DISENGAGE"
    return (f"{what} request seq {req.seq}: source {req.source!r} gen {req.gen} requester "
            f"{req.get('requester', '')!r}; sender identity: {authority}")


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("actuator")
    g.add_argument("--engage", action="store_true", help="engage autonomy at start (default: wait for a request)")
    g.add_argument("--max-throttle", type=float, default=1.0)
    g.add_argument("--max-steer-step", type=float, default=0.2,
                   help="largest steering change per 50 ms cycle's worth of time")
    g.add_argument("--max-frame-age", type=float, default=0.8, help="seconds; older camera frames are not acted on")


def build(args: argparse.Namespace) -> ActuatorCore:
    from bus.security import engage_authority

    return ActuatorCore(ActuatorConfig(max_throttle=args.max_throttle, max_steer_step=args.max_steer_step,
                                       max_frame_age_s=args.max_frame_age, engage_at_start=args.engage,
                                       engage_authority=engage_authority(getattr(args, "secure", None))))


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main("actuator", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
