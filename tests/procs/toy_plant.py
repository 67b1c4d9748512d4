"""A tiny node for bus tests: echoes the throttle of the latest fresh control.cmd as wheel speeds at 20 Hz."""

from bus.core import Core, Out
from bus.shell import node_main


class ToyPlant(Core):
    name = "toyplant"
    inputs = {"cmd": "control.cmd"}
    outputs = ("whill.state",)
    rate_hz = 20.0
    grace_s = 0.5

    def step(self, inp, now_ns):
        c = inp.fresh("cmd")
        th = c["throttle"] if c else 0.0
        self.note = "driving" if c else "no command"
        return [Out("whill.state", dict(left_radps=th, right_radps=th, applied_steering=0.0, applied_throttle=th,
                                        applied_source="cmd" if c else "none", power_on=True, error_code=0))]


if __name__ == "__main__":
    raise SystemExit(node_main("toyplant", lambda args: ToyPlant()))
