"""A process that speaks the warm-standby protocol (bus/standby.py) without a bus, for launcher tests.

Started as a standby it prints its STANDBY line (after ``--standby-build-s`` of "loading"; ``--fail-standby``
exits 3 instead), waits to be promoted and then runs like a plain start: READY, then waits for SIGTERM."""

import argparse
import signal
import sys
import threading

sys.path.insert(0, __file__.rsplit("/tests/", 1)[0])
from bus.standby import STANDBY_LINE, is_standby, wait_for_promotion  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--standby-build-s", type=float, default=0.0)
ap.add_argument("--fail-standby", action="store_true")
args = ap.parse_args()
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
if is_standby():
    stop.wait(args.standby_build_s)  # the "model load"
    if args.fail_standby:
        print("12:00:00 toy ERROR toy: cannot start: no model", flush=True)
        raise SystemExit(3)
    print(f"{STANDBY_LINE} toy", flush=True)
    if not wait_for_promotion(stop):
        print("standby stopped without having run", flush=True)
        raise SystemExit(0)
    print("promoted", flush=True)
print("READY toy", flush=True)
while not stop.wait(0.1):
    pass
