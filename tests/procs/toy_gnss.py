"""A tiny GNSS device for launcher and swap tests: a valid RTK fix at 10 Hz."""

from bus.core import Core, Out
from bus.messages import example
from bus.shell import node_main


class ToyGnss(Core):
    name = "gnss"
    outputs = ("gnss.fix",)
    rate_hz = 10.0

    def __init__(self, label: str):
        super().__init__()
        self.label = label

    def step(self, inp, now_ns):
        f, _ = example("GnssFix")
        f.update(lat_deg=34.0, lon_deg=135.0)
        self.note = self.label
        return [Out("gnss.fix", f)]


if __name__ == "__main__":
    raise SystemExit(node_main("gnss", lambda a: ToyGnss(a.label),
                               add_args=lambda p: p.add_argument("--label", default="mock")))
