"""Watches the vehicle host for the multi-host test: prints a line when the actuator starts or stops driving on
plans (control.cmd with plan_seq >= 0, or < 0), when the inference process's liveliness token comes or goes, and
each whole metre the simulated vehicle has travelled, each with the monotonic time in ns (the same clock in every
network namespace of the machine).

    python tests/procs/mh_probe.py [zenoh flags]
    ->  READY probe / DRIVING <ns> / STOPPED <ns> / DRIVEN <commands on plans so far> <ns> (every 40) /
        INFERENCE up|down <ns> / MOVED <metres> <ns>
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bus import keys as K  # noqa: E402
from bus.session import BusArgs, add_bus_args, init_logging, open_session  # noqa: E402
from bus.codec import decode  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(allow_abbrev=False)
    add_bus_args(p)
    a = p.parse_args()
    init_logging("error")
    s = open_session(BusArgs.from_namespace(a))
    state = {"driving": None, "xy": None, "dist": 0.0, "metres": 0, "driven": 0}
    lock = threading.Lock()

    def on_cmd(sample):
        driving = decode(sample.payload.to_bytes())["plan_seq"] >= 0
        with lock:
            if driving != state["driving"]:
                state["driving"] = driving
                print(f"{'DRIVING' if driving else 'STOPPED'} {time.monotonic_ns()}", flush=True)
            if driving:
                state["driven"] += 1
                if state["driven"] % 40 == 0:
                    print(f"DRIVEN {state['driven']} {time.monotonic_ns()}", flush=True)

    def on_token(sample):
        if K.parse_liveliness(str(sample.key_expr)) and "/alive/inference/" in str(sample.key_expr):
            up = str(sample.kind).endswith("PUT")
            print(f"INFERENCE {'up' if up else 'down'} {time.monotonic_ns()}", flush=True)

    def on_pose(sample):
        m = decode(sample.payload.to_bytes())
        xy = (m["x_m"], m["y_m"])
        with lock:
            if state["xy"] is not None:
                state["dist"] += math.dist(xy, state["xy"])
            state["xy"] = xy
            if int(state["dist"]) > state["metres"]:
                state["metres"] = int(state["dist"])
                print(f"MOVED {state['metres']} {time.monotonic_ns()}", flush=True)

    sub = s.declare_subscriber(K.key("control.cmd"), on_cmd)
    psub = s.declare_subscriber(K.key("sim.pose"), on_pose)
    lsub = s.liveliness().declare_subscriber(K.liveliness_pattern(), on_token, history=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print("READY probe", flush=True)
    stop.wait()
    sub.undeclare()
    psub.undeclare()
    lsub.undeclare()
    s.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
