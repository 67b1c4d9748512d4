"""``deepipc view``: a replay on a router plus the view, and Foxglove WebSocket clients (subprotocol
``foxglove.sdk.v1``): the advertised channels and schemas, a camera image, a segmentation image, BEV annotations
and a location fix that arrive and decode with the advertised schemas; a client that reads nothing does not slow
the camera key (it stays at the key table's rate); the feed's drop rules on a given clock; the same channels from
a recording file."""

from __future__ import annotations

import json
import socket
import sys
import threading
import time

import numpy as np
import pytest

from bus import keys as K
from bus.codec import encode
from bus.mcap_io import McapWriter, RecordingWriter
from bus.messages import example
from foxglove_proto import ProtoDecoder
from foxglove_ws import FoxgloveClient, schema_bytes
from nodes.view_feed import Feed
from units import NS

cv2 = pytest.importorskip("cv2")

VEH = K.DEFAULT_VEHICLE
T0 = 1_800_000_000 * NS
H, W = 240, 320
T = lambda name: "/" + K.key(name, VEH)  # noqa: E731
WANT = {
    T("camera.rgbd") + "/color": ("protobuf", "foxglove.CompressedImage"),
    T("camera.rgbd") + "/depth": ("protobuf", "foxglove.CompressedImage"),
    T("plan.prediction") + "/seg": ("protobuf", "foxglove.CompressedImage"),
    T("plan.prediction") + "/bev": ("protobuf", "foxglove.CompressedImage"),
    T("plan.prediction") + "/bev_annotations": ("protobuf", "foxglove.ImageAnnotations"),
    T("plan.prediction") + "/scene": ("protobuf", "foxglove.SceneUpdate"),
    T("gnss.fix") + "/location": ("protobuf", "foxglove.LocationFix"),
    T("plan.prediction"): ("json", "deepipc.Prediction"),
    "/deepipc/view/stats": ("json", "deepipc.ViewStats"),
}


def write_drive(path, seconds=2.0):
    """A recording at the key table's rates: camera 10 Hz (red, 2.5 m depth), GNSS 10 Hz, route 10 Hz, plan 4 Hz
    (car segmentation, a road BEV, waypoints)."""
    w = McapWriter(path)
    rw = RecordingWriter(w)
    events = []

    def put(name, fields, arrays, i, hz):
        s = K.spec(name)
        t = T0 + int(i * NS / hz)
        p, a = encode(s.msg_type, fields, arrays, seq=i, stamp_ns=t, source="t", gen=1)
        events.append((t, K.key(name, VEH), p, a))

    f, _ = example("RGBD", height=H, width=W)
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 2] = 200  # red in bgr order
    depth = np.full((H, W), 2.5, np.float32)
    pf = dict(example("Prediction")[0], waypoints=[[0.0, 2.0], [1.0, 4.0], [2.0, 6.0]])
    seg, bev = np.full((64, 128), 14, np.uint8), np.ones((128, 256), np.uint8)
    for i in range(int(seconds * 10)):
        put("camera.rgbd", dict(f, color_order="bgr"), {"rgb": rgb, "depth": depth}, i, 10)
        put("gnss.fix", dict(example("GnssFix")[0], lat_deg=35.0 + i * 1e-6, lon_deg=139.0, h_acc_m=0.02,
                             v_acc_m=0.05), None, i, 10)
        put("route.local", dict(example("LocalRoute")[0], rp1=[0.0, 12.0], rp2=[-2.0, 20.0]), None, i, 10)
    for i in range(int(seconds * 4)):
        put("plan.prediction", pf, {"seg": seg, "bev": bev}, i, 4)
    events.sort(key=lambda e: e[0])
    for t, key, p, a in events:
        rw.write(key, p, a, t)
    w.close()


def _serve(children, *argv):
    v = children([sys.executable, "-m", "nodes", "view", "--port", "0", "--max-hz", "10", *argv])
    return v, v.wait_for(r"^READY view (ws://\S+)", timeout=30).group(1)


def _receive_all(client, topics, timeout=20.0):
    """First message of each topic, decoded with its advertised schema."""
    client.subscribe(sorted(topics))
    proto = ProtoDecoder()
    got: dict[str, object] = {}
    t_end = time.monotonic() + timeout
    while set(got) != set(topics):
        left = t_end - time.monotonic()
        assert left > 0, f"nothing on {sorted(set(topics) - set(got))} within {timeout} s"
        try:
            r = client.recv(timeout=left)
        except TimeoutError:
            continue
        if r is None or r[0]["topic"] in got:
            continue
        ch, _, data = r
        got[ch["topic"]] = (json.loads(data) if ch["encoding"] == "json"
                            else proto.decode(ch["schemaName"], schema_bytes(ch), data))
    return got


def _check_messages(got):
    color = got[T("camera.rgbd") + "/color"]
    img = cv2.imdecode(np.frombuffer(color.data, np.uint8), cv2.IMREAD_COLOR)
    assert color.format == "jpeg" and img.shape == (H, W, 3) and abs(int(img[50, 50, 2]) - 200) < 8
    depth = got[T("camera.rgbd") + "/depth"]
    img = cv2.imdecode(np.frombuffer(depth.data, np.uint8), cv2.IMREAD_COLOR).astype(int)
    assert depth.format == "jpeg" and img.shape == (H, W, 3) and img[50, 50, 2] > img[50, 50, 0] + 64  # 2.5 m: warm
    seg = got[T("plan.prediction") + "/seg"]
    img = cv2.imdecode(np.frombuffer(seg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert seg.format == "png" and img.shape == (64, 128, 3) and tuple(img[3, 3]) == (0, 0, 142)  # car
    bev = got[T("plan.prediction") + "/bev"]
    img = cv2.imdecode(np.frombuffer(bev.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == (128, 256, 3) and tuple(img[5, 5]) == (128, 64, 128)  # road
    ann = got[T("plan.prediction") + "/bev_annotations"]
    assert len(ann.circles) == 5 and ann.points[0].type == 3 and len(ann.points[0].points) == 4  # 3 wp + 2 rp
    assert {t.text for t in ann.texts} == {"wp1", "wp2", "wp3", "rp1", "rp2"}
    fix = got[T("gnss.fix") + "/location"]
    assert abs(fix.latitude - 35.0) < 1e-4 and fix.longitude == 139.0 and fix.position_covariance_type == 2
    scene = got[T("plan.prediction") + "/scene"]
    assert {e.id for e in scene.entities} == {"waypoints", "route_points"}
    assert len(got[T("plan.prediction")]["waypoints"]) == 3  # the plan's fields for plots


def _check_advertised(client):
    by = client.by_topic()
    for topic, (enc, schema) in WANT.items():
        assert (by[topic]["encoding"], by[topic]["schemaName"]) == (enc, schema), topic
        if enc == "json":
            assert json.loads(by[topic]["schema"])["type"] == "object"


def test_live_view_of_a_replay_and_a_stalled_client(tmp_path, children, router, session):
    rec = tmp_path / "drive.mcap"
    write_drive(rec)
    replay = children([sys.executable, "-m", "nodes", "replay", str(rec), "-e", router.endpoint, "--loop",
                       "--quiet", "--wait-match", "0"])
    replay.wait_for(r"^READY replay")
    view, url = _serve(children, "-e", router.endpoint, "--prefix", "replay/ipc/v1")

    client = FoxgloveClient(url)
    assert client.subprotocol == "foxglove.sdk.v1"
    client.wait_for_topics(set(WANT), timeout=30)
    assert client.server_info["name"] == "deepipc"
    _check_advertised(client)
    _check_messages(_receive_all(client, set(WANT) - {"/deepipc/view/stats"}))

    # A client that subscribes to everything and then reads nothing: the server drops its backlog, the bus and the
    # other client go on. The camera key's rate is measured on the bus while it stalls.
    stalled = FoxgloveClient(url, rcvbuf=4096)
    stalled.wait_for_topics(set(WANT), timeout=30)
    stalled.subscribe(sorted(stalled.by_topic()))
    stamps: list[float] = []
    seen = threading.Event()

    def on_camera(sample):
        stamps.append(time.monotonic())
        seen.set()

    sub = session.declare_subscriber("replay/" + K.key("camera.rgbd", VEH), on_camera)
    try:
        assert seen.wait(10)
        t_start = time.monotonic()
        window = 3.0
        # The reading client keeps receiving too.
        n_color = 0
        while time.monotonic() - t_start < window:
            try:
                r = client.recv(timeout=0.5)
            except TimeoutError:
                continue
            if r is not None and r[0]["topic"] == T("camera.rgbd") + "/color":
                n_color += 1
        n = sum(1 for t in stamps if t_start <= t < t_start + window)
    finally:
        sub.undeclare()
    # At the key table's rate, not only above the freshness floor (min_rate_hz, 60 % of it): the replay publishes
    # at 10 Hz, so 30 frames are due in the window; 27 leave room for the window's edges and a late frame.
    spec = K.spec("camera.rgbd")
    assert n / window >= 0.9 * spec.rate_hz, \
        f"camera at {n / window:.1f} Hz with a stalled viewer, the key table's rate is {spec.rate_hz} Hz"
    assert n_color / window >= 3, f"the reading client got {n_color} frames in {window} s"
    assert view.popen.poll() is None
    stalled.close()
    client.close()


def test_a_recording_served_with_the_same_channels(tmp_path, children):
    rec = tmp_path / "drive.mcap"
    write_drive(rec, seconds=1.0)
    _, url = _serve(children, str(rec), "--loop")
    client = FoxgloveClient(url)
    client.wait_for_topics(set(WANT), timeout=30)
    _check_advertised(client)
    _check_messages(_receive_all(client, set(WANT) - {"/deepipc/view/stats"}))
    # The counters on a connection of their own: on the first one, still subscribed to every image, the server's
    # queue for this (slow, decoding) client is full and drops what comes, the once-a-second counters as likely as
    # any frame.
    watcher = FoxgloveClient(url)
    watcher.wait_for_topics({"/deepipc/view/stats"}, timeout=30)
    stats = _receive_all(watcher, {"/deepipc/view/stats"})["/deepipc/view/stats"]
    assert stats["subscriptions"] >= len(WANT) and stats["received"][K.key("camera.rgbd", VEH)] >= 1
    watcher.close()
    client.close()


def test_feed_keeps_the_latest_frame_and_counts_what_it_drops():
    feed = Feed(max_hz=5, heavy=lambda k: k == "cam", queue_max=3)
    feed.offer("cam", b"1", None, now=0.0)
    feed.offer("cam", b"2", None, now=0.1)  # sooner than 1/5 s after the last kept: skipped
    feed.offer("cam", b"3", None, now=0.19)  # within the slack: kept, replaces 1 (not taken yet)
    for i in range(5):
        feed.offer("gnss", bytes([i]), None, now=0.2)
    items = feed.take(timeout=0)
    assert [(k, p) for k, p, _, _ in items] == [("gnss", b"\x02"), ("gnss", b"\x03"), ("gnss", b"\x04"),
                                                ("cam", b"3")]
    c = feed.counters()
    assert c["rate_skipped"] == {"cam": 1} and c["superseded"] == {"cam": 1} and c["queue_dropped"] == {"gnss": 2}
    assert c["received"] == {"cam": 3, "gnss": 5}
    assert feed.take(timeout=0) == []
    # The kept rate is max_hz for a faster source, jittered or not, and the source's own rate for a slower one.
    for hz, jitter, want in ((6.4, 0.0, 5.0), (10.0, 0.002, 5.0), (3.0, 0.0, 3.0)):
        f = Feed(max_hz=5, heavy=lambda k: True)
        rng = np.random.default_rng(0)
        for i in range(int(20 * hz)):
            f.offer("cam", b"", None, now=i / hz + rng.uniform(-jitter, jitter))
            f.take(timeout=0)
        kept = f.received["cam"] - f.rate_skipped["cam"]
        assert kept / 20 == pytest.approx(want, abs=0.15), (hz, jitter)
    with pytest.raises(ValueError, match="max_hz"):
        Feed(max_hz=0, heavy=lambda k: False)


def test_view_cli_errors(tmp_path, capsys):
    from nodes.view import main

    assert main(["--max-hz", "0"]) == 2
    assert main(["--jpeg-quality", "101"]) == 2
    assert main(["--loop"]) == 2  # --loop without a recording
    assert main([str(tmp_path / "nope.mcap")]) == 2
    rec = tmp_path / "drive.mcap"
    write_drive(rec, seconds=0.2)
    with socket.socket() as busy:  # the port is taken: said so, exit 2
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main([str(rec), "--port", str(busy.getsockname()[1])]) == 2
    assert "Address already in use" in capsys.readouterr().err


def test_the_layout_opens_topics_the_view_serves():
    """Every topic the saved layout names is one the mapping produces: a key of the table under the live prefix,
    with one of the mapping's suffixes (a plot path adds .field), or one of the view's own."""
    from conftest import REPO

    doc = json.loads((REPO / "deploy" / "foxglove" / "deepipc.json").read_text())
    found: list[str] = []

    def walk(v):
        if isinstance(v, dict):
            for k, x in v.items():
                if isinstance(k, str) and k.startswith("/"):
                    found.append(k)
                walk(x)
        elif isinstance(v, list):
            for x in v:
                walk(x)
        elif isinstance(v, str) and v.startswith("/"):
            found.append(v)

    walk(doc["configById"])
    suffixes = ("", "/color", "/depth", "/labels", "/seg", "/bev", "/bev_annotations", "/scene", "/location", "/tf")
    assert len(found) >= 10
    for path in found:
        topic = path.split(".", 1)[0]
        if topic in ("/deepipc/nodes", "/deepipc/view/stats"):
            continue
        ok = any(topic.endswith(sfx) and K.match(topic[1:len(topic) - len(sfx)], VEH) is not None for sfx in suffixes)
        assert ok, f"the layout names {path}, which the view does not serve"
    assert "/" + K.key("camera.rgbd", VEH) + "/color" in found
    assert "/" + K.key("plan.prediction", VEH) + "/bev_annotations" in found
