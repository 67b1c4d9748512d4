"""The launcher's bus watcher: it receives every key of the table but the frames, and counts the frames from their
publishers' heartbeats instead of taking a copy of each."""

from __future__ import annotations

import threading
import time

from bus import keys as K
from bus.codec import encode
from bus.messages import example
from bus.session import BusArgs, open_session
from nodes.inspect import PublishedRates
from nodes.launch import FRAME_KEYS, BusWatch
from units import NS as S

def _rows(pr: PublishedRates, now_ns: int) -> dict:
    return pr.report(now_ns, lambda name: name)


def test_the_frames_are_the_camera_and_the_labels():
    assert set(FRAME_KEYS) == {"camera.rgbd", "sim.labels"}


def test_a_frame_rate_is_the_counter_rise_over_the_publishers_stamps():
    pr = PublishedRates(("camera.rgbd",), window_s=3.0)
    for i in range(4):  # heartbeats 1 s apart, 10 frames each; received late and unevenly
        pr.add("mock_camera", 1, recv_ns=i * S + (i % 2) * S // 3, stamp_ns=100 * S + i * S,
               counters={"published.camera.rgbd": 50 + 10 * i, "steps": 7})
    assert _rows(pr, 3 * S) == {"camera.rgbd": {"hz": 10.0, "count": 30, "expected_hz": 10.0, "ok": True,
                                                "via": PublishedRates.VIA}}


def test_a_new_life_starts_over_and_a_slow_one_is_low():
    pr = PublishedRates(("camera.rgbd",), window_s=3.0)
    for i in range(3):
        pr.add("mock_camera", 1, i * S, i * S, {"published.camera.rgbd": 10 * i})
    # the camera restarted (new generation, counter from 0): its old life's frames stay counted, not its rate
    pr.add("mock_camera", 2, 3 * S, 3 * S, {"published.camera.rgbd": 2})
    pr.add("mock_camera", 2, 4 * S, 4 * S, {"published.camera.rgbd": 6})
    row = _rows(pr, 4 * S)["camera.rgbd"]
    assert (row["hz"], row["count"], row["ok"]) == (4.0, 24, False)  # 4 Hz < 60 % of 10 Hz
    # a counter that went back under the same generation also starts the history over
    pr.add("mock_camera", 2, 5 * S, 5 * S, {"published.camera.rgbd": 1})
    assert _rows(pr, 5 * S)["camera.rgbd"]["hz"] == 0.0


def test_several_publishers_add_up_and_a_silent_one_drops_out():
    pr = PublishedRates(("camera.rgbd", "sim.labels"), window_s=3.0)
    for i in range(3):
        pr.add("mock_camera", 1, i * S, i * S, {"published.camera.rgbd": 6 * i, "published.sim.labels": 6 * i})
        pr.add("zed", 1, i * S, i * S, {"published.camera.rgbd": 4 * i, "published.camera.rgbd.x": "junk"})
    rows = _rows(pr, 2 * S)
    assert rows["camera.rgbd"]["hz"] == 10.0 and rows["sim.labels"]["hz"] == 6.0
    for i in range(3, 6):  # the mock is gone (a make-before-break swap): only the ZED's heartbeats come
        pr.add("zed", 1, i * S, i * S, {"published.camera.rgbd": 4 * i})
    rows = _rows(pr, 5 * S + 1)
    assert rows["camera.rgbd"]["hz"] == 4.0 and rows["camera.rgbd"]["count"] == 12 + 20
    pr.add("zed", 1, 6 * S, 6 * S, {"published.camera.rgbd": "not a count"})  # a forged heartbeat: ignored
    assert _rows(pr, 6 * S)["camera.rgbd"]["count"] == 12 + 20


def _heartbeat(node: str, seq: int, counters: dict) -> bytes:
    f, _ = example("NodeStatus")
    f.update(node=node, counters=counters)
    payload, _ = encode("NodeStatus", f, seq=seq, stamp_ns=time.time_ns(), source=node, gen=1)
    return payload


def test_the_watcher_never_receives_a_frame_but_reports_its_rate(router):
    watch = BusWatch(open_session(BusArgs(connect=[router.endpoint], connect_timeout_s=5)), None)
    pub = open_session(BusArgs(connect=[router.endpoint], connect_timeout_s=5))
    arrived = threading.Event()  # a heartbeat came round through the router
    probe = pub.declare_subscriber(K.spec("node.status").pattern(), lambda _s: arrived.set())
    try:
        gnss, _ = encode("GnssFix", example("GnssFix")[0], seq=0, stamp_ns=time.time_ns(), source="t", gen=1)
        frame = bytes(1 << 20)  # what a subscriber to the camera's key would receive
        rows: dict = {}
        t_end = time.monotonic() + 20
        seq = 0
        while not (K.key("gnss.fix") in rows and rows.get(K.key("camera.rgbd"), {}).get("count")):
            assert time.monotonic() < t_end, f"no rates reported: {rows}"
            seq += 1
            pub.put(K.key("camera.rgbd"), frame)
            pub.put(K.key("sim.labels"), frame)
            pub.put(K.key("gnss.fix"), gnss)
            pub.put(K.key("node.status", node="mock_camera"),
                    _heartbeat("mock_camera", seq, {"published.camera.rgbd": 10 * seq}))
            arrived.wait(1.0)
            arrived.clear()
            rows, statuses = watch.report()
        assert rows[K.key("camera.rgbd")]["via"] == PublishedRates.VIA and "mock_camera" in statuses
        received = set(watch.meter.total)
        assert K.key("gnss.fix") in received and not received & {K.key(n) for n in FRAME_KEYS}  # no frame came
    finally:
        probe.undeclare()
        pub.close()
        watch.close()
