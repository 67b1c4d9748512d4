"""A route driven through the real bridges: ``deepipc launch --emulate gnss,imu,whill`` with the expert driving
test_01 (the WHILL, GNSS and IMU are emulators on ptys read by ``drivers.whill``, ``drivers.ublox`` and
``drivers.witmotion``), and the WHILL's cable pulled mid-drive (``$DEEPIPC_WIRE_FAULTS``, triggered by a file
the test makes once the chair is moving, so no start-up time is guessed): the vehicle stops, the bridge re-opens its port when it comes
back, and driving resumes without a human.

One launch for both tests (no camera, no monitor: the expert drives from the map; about 45 s on 2 cores)."""

from __future__ import annotations

import math
import queue
import sys
import time

import pytest

from conftest import Child, free_port

pytest.importorskip("serial")
pytest.importorskip("pyubx2")

UNPLUG_FOR_S = 3.0  # seconds from the step that sees the trigger file
PROCESSES = "router,whill_emu,whill,gnss_emu,gnss,imu_emu,imu,localization,expert"
# The launch's --duration counts from its start, so it must outlast every wait below added up (90 s to be ready,
# then 40 + 40 + 20 + 5 + 20 + 10), or a slow machine could end it mid-test. The fixture stops it when done.
# ("The cable was never pulled" in CI was the bridge, not the launch: a write failing as the cable came out
# closed the port under the link's own lock and hung the bridge; tests/test_drivers_link.py keeps that.)
LAUNCH_S = 300


class Watch:
    """sim.pose and whill.state as they arrive: (monotonic s, message)."""

    def __init__(self, endpoint: str):
        from bus import keys as K
        from bus.codec import decode
        from bus.session import BusArgs, open_session

        self.session = open_session(BusArgs(connect=[endpoint], connect_timeout_s=30))
        self.poses: list = []
        self.states: list = []
        self.events: queue.Queue = queue.Queue()

        def on(store):
            def cb(s):
                att = s.attachment.to_bytes() if s.attachment is not None else None
                store.append((time.monotonic(), decode(s.payload.to_bytes(), att)))
                self.events.put(None)
            return cb

        self.subs = [self.session.declare_subscriber(K.key("sim.pose"), on(self.poses)),
                     self.session.declare_subscriber(K.key("whill.state"), on(self.states))]

    def wait(self, cond, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while not cond():
            left = t_end - time.monotonic()
            if left <= 0:
                return False
            try:
                self.events.get(timeout=left)
            except queue.Empty:
                return False
        return True

    def distance(self) -> float:
        if not self.poses:
            return 0.0
        p0, p1 = self.poses[0][1], self.poses[-1][1]
        return math.hypot(p1["x_m"] - p0["x_m"], p1["y_m"] - p0["y_m"])

    def why(self) -> str:
        """The launcher's last lines, for a failed wait: whether it is still up and what its processes said."""
        state = "running" if self.launcher.popen.poll() is None else f"exited {self.launcher.popen.returncode}"
        return f"launcher {state}; its last lines:\n" + "\n".join(self.launcher.lines[-25:])

    def close(self):
        self.session.close()


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    root = tmp_path_factory.mktemp("emulated-drive")
    port = free_port()
    pull = root / "pull-the-whills-cable"
    launcher = Child([sys.executable, "-m", "nodes", "launch", "--emulate", "gnss,imu,whill", "--insecure-loopback",
                      "--driver", "expert", "--port", str(port), "--run-dir", str(root), "--only", PROCESSES,
                      "--set", f"emu_dir={root}/emu", "--duration", str(LAUNCH_S)],
                     env={"DEEPIPC_WIRE_FAULTS": f"whill=unplug@file:{pull}+{UNPLUG_FOR_S:g}"})
    try:
        launcher.wait_for(r"expert: ready after", timeout=90)
        w = Watch(f"tcp/127.0.0.1:{port}")
        w.launcher = launcher
        w.pull = pull
        yield w
        w.close()
    finally:
        launcher.stop(timeout=15)


def test_the_expert_drives_through_the_emulated_devices_and_real_bridges(drive):
    assert drive.wait(lambda: drive.distance() >= 10.0, timeout=40), \
        f"drove {drive.distance():.1f} m; " + drive.why()
    valid = [m for _, m in drive.states if m.valid]
    assert valid and valid[-1]["applied_source"] in ("cmd", "manual") and valid[-1]["power_on"]
    assert not any("restart" in line for line in drive.launcher.lines), drive.launcher.lines[-20:]


def test_pulling_the_whills_cable_stops_the_vehicle_and_driving_resumes(drive):
    assert drive.wait(lambda: drive.poses and drive.poses[-1][1]["v_mps"] > 0.3, timeout=40), "never drove; " + drive.why()
    assert not any(not m.valid for _, m in drive.states), "the WHILL's state went invalid before the cable was pulled"
    drive.pull.touch()
    # the cable is pulled: the bridge's state goes invalid, the chair drops its last command within 200 ms
    assert drive.wait(lambda: any(not m.valid for _, m in drive.states), timeout=20), "the cable was never pulled; " + drive.why()
    t_pull = next(t for t, m in drive.states if not m.valid)
    assert drive.wait(lambda: drive.poses[-1][0] > t_pull and drive.poses[-1][1]["v_mps"] == 0.0, timeout=5), \
        "the vehicle did not stop; " + drive.why()
    t_stop = next(t for t, m in drive.poses if t > t_pull and m["v_mps"] == 0.0)
    # the port comes back: the bridge re-opens it, restarts the stream, and the expert's commands drive again
    assert drive.wait(lambda: drive.states[-1][1].valid and drive.states[-1][0] > t_pull + UNPLUG_FOR_S / 2,
                      timeout=20), "the bridge never recovered; " + drive.why()
    t_back = next(t for t, m in drive.states if t > t_pull and m.valid)
    assert drive.wait(lambda: drive.poses[-1][1]["v_mps"] > 0.3, timeout=10), "driving did not resume; " + drive.why()
    t_drive = next(t for t, m in drive.poses if t > t_back and m["v_mps"] > 0.3)
    print(f"cable pulled: stopped {t_stop - t_pull:.2f} s after the bridge saw it; state valid again "
          f"{t_back - t_pull - UNPLUG_FOR_S:.2f} s after the port came back; driving {t_drive - t_back:.2f} s later")
    assert t_stop - t_pull < 1.5
