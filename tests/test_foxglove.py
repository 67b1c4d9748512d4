"""The Foxglove export: expected channels with Foxglove's well-known schemas (protobuf, written by foxglove-sdk),
decodable images in the right colours, BEV annotations where the grid convention puts them, the GPS track, the
plan in the 3D scene, plots of the controls; a failed export leaves no file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bus import keys as K
from bus.codec import encode
from deepipc.classes import PALETTE_RGB
from nodes.foxglove import bev_pixel, colorize, export, main
from bus.mcap_io import McapWriter, RecordingWriter, STATS_TOPIC
from bus.messages import example
from foxglove_proto import ProtoDecoder, roundtrip
from units import NS

VEH = K.DEFAULT_VEHICLE
T0 = 1_750_000_000 * NS


def _write_input(path, n=3):
    w = McapWriter(path)
    rw = RecordingWriter(w)
    w.add_metadata("deepipc.run", {"route": "r7"})

    def put(name, fields, arrays=None, i=0, dt=0):
        s = K.spec(name)
        p, a = encode(s.msg_type, fields, arrays, seq=i, stamp_ns=T0 + i * NS // 10 + dt, source="t", gen=1)
        rw.write(K.key(name, VEH), p, a, T0 + i * NS // 10 + dt + 1_000_000)

    for i in range(n):
        f, _ = example("RGBD", height=24, width=32)
        rgb = np.zeros((24, 32, 3), np.uint8)
        rgb[..., 2] = 200  # red in bgr order
        depth = np.full((24, 32), 2.5, np.float32)
        depth[0, 0] = np.nan
        depth[0, 1] = np.inf
        put("camera.rgbd", dict(f, color_order="bgr"), {"rgb": rgb, "depth": depth}, i)
        labels = np.ones((24, 32), np.uint8)  # road
        labels[:8] = 11  # sky
        put("sim.labels", {"camera_seq": i}, {"labels": labels}, i, dt=1)
        put("route.local", dict(example("LocalRoute")[0], rp1=[0.0, 12.0], rp2=[-24.0, 24.0]), None, i, dt=2)
        fix = dict(example("GnssFix")[0], lat_deg=35.0 + i * 1e-5, lon_deg=139.0, alt_m=10.0, h_acc_m=0.02,
                   v_acc_m=0.05)
        put("gnss.fix", fix, None, i, dt=3)
        pf, _ = example("Prediction")
        pf.update(waypoints=[[0.0, 2.0], [1.0, 4.0], [24.0, 0.0]], steering=0.1 * i, throttle=0.5)
        seg = np.full((16, 32), 14, np.uint8)  # car
        bev = np.zeros((64, 128), np.uint8)
        put("plan.prediction", pf, {"seg": seg, "bev": bev}, i, dt=4)
        put("control.cmd", dict(example("DriveCommand")[0], steering=-0.2, throttle=0.3), None, i, dt=5)
    rw.write_stats(T0 + NS, {"messages": 18, "drops": 0})
    w.close()


def _read(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        s = r.get_summary()
        msgs: dict[str, list] = {}
        proto = ProtoDecoder()
        for sch, ch, m in r.iter_messages():
            if ch.message_encoding == "json":
                assert sch.encoding == "jsonschema"
                body = json.loads(m.data)
            else:
                assert ch.message_encoding == "protobuf" and sch.encoding == "protobuf"
                body = proto.decode(sch.name, sch.data, m.data)
            msgs.setdefault(ch.topic, []).append((sch.name, body, m))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    return s, msgs, meta


def test_export_has_the_foxglove_channels_and_schemas(tmp_path):
    src, out = tmp_path / "in.mcap", tmp_path / "fox.mcap"
    _write_input(src)
    assert main([str(src), str(out), "--json"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fox.mcap", "in.mcap"]  # no partial file beside it
    s, msgs, meta = _read(out)
    k = lambda name: "/" + K.key(name, VEH)  # noqa: E731
    want = {
        k("camera.rgbd") + "/color": "foxglove.CompressedImage",
        k("camera.rgbd") + "/depth": "foxglove.RawImage",
        k("sim.labels") + "/labels": "foxglove.CompressedImage",
        k("plan.prediction") + "/seg": "foxglove.CompressedImage",
        k("plan.prediction") + "/bev": "foxglove.CompressedImage",
        k("plan.prediction") + "/bev_annotations": "foxglove.ImageAnnotations",
        k("plan.prediction") + "/scene": "foxglove.SceneUpdate",
        k("gnss.fix") + "/location": "foxglove.LocationFix",
        k("control.cmd"): "deepipc.DriveCommand",
        k("plan.prediction"): "deepipc.Prediction",
        STATS_TOPIC: "deepipc.RecorderStats",
    }
    for topic, schema in want.items():
        assert topic in msgs, f"{topic} missing; have {sorted(msgs)}"
        assert {m[0] for m in msgs[topic]} == {schema}
        assert len(msgs[topic]) == (1 if topic == STATS_TOPIC else 3)
    for sch in s.schemas.values():  # JSON schemas Foxglove can parse
        if sch.encoding == "jsonschema":
            doc = json.loads(sch.data)
            assert doc["type"] == "object"
    assert meta["deepipc.run"] == {"route": "r7"}
    assert json.loads(meta["deepipc.foxglove"]["topics"])[k("gnss.fix") + "/location"] == 3

    # Camera colour: a JPEG of the recorded frame (red, as recorded in bgr order).
    cv2 = pytest.importorskip("cv2")
    name, color, rec = msgs[k("camera.rgbd") + "/color"][0]
    assert color.format == "jpeg" and (color.timestamp.seconds, color.timestamp.nanos) == (T0 // NS, 0)
    img = cv2.imdecode(np.frombuffer(color.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (24, 32, 3) and abs(int(img[5, 5, 2]) - 200) < 8 and img[5, 5, 0] < 10
    assert rec.log_time == T0 + 1_000_000  # log time carried over
    # Depth: 16-bit millimetres, unknown -> 0.
    _, depth, _ = msgs[k("camera.rgbd") + "/depth"][0]
    d = np.frombuffer(depth.data, "<u2").reshape(depth.height, depth.width)
    assert depth.encoding == "16UC1" and depth.step == 64 and d[5, 5] == 2500 and d[0, 0] == d[0, 1] == 0
    # Segmentation in the project's palette (PNG: lossless).
    _, lab, _ = msgs[k("sim.labels") + "/labels"][0]
    img = cv2.imdecode(np.frombuffer(lab.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert lab.format == "png" and tuple(img[20, 5]) == (128, 64, 128) and tuple(img[2, 5]) == (70, 130, 180)
    _, seg, _ = msgs[k("plan.prediction") + "/seg"][0]
    img = cv2.imdecode(np.frombuffer(seg.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == (16, 32, 3) and tuple(img[3, 3]) == (0, 0, 142)
    # BEV annotations: on the 64x128 BEV, with the image's timestamp, route points from route.local.
    _, bev, _ = msgs[k("plan.prediction") + "/bev"][1]
    _, ann, _ = msgs[k("plan.prediction") + "/bev_annotations"][1]
    t = lambda m: (m.timestamp.seconds, m.timestamp.nanos)  # noqa: E731 (each schema has its own classes)
    assert t(ann) == t(ann.circles[0]) == t(bev)
    centres = [(c.position.x, c.position.y) for c in ann.circles]
    c1, r1 = bev_pixel(1.0, 4.0, 64, 128)
    assert (c1 + 0.5, r1 + 0.5) in centres
    assert (bev_pixel(0.0, 12.0, 64, 128)[0] + 0.5, bev_pixel(0.0, 12.0, 64, 128)[1] + 0.5) in centres  # rp1
    assert (0.5, 0.5) in centres  # rp2 at (-24, 24): the top-left cell
    assert (127.5, 63.5) in centres  # waypoint (24, 0): the bottom-right cell
    assert ann.points[0].type == 3 and len(ann.points[0].points) == 4  # LINE_STRIP from the vehicle
    # The plan in the 3D scene, in Foxglove's vehicle frame (x forward, y left): waypoint (1, 4) at (4, -1).
    _, scene, _ = msgs[k("plan.prediction") + "/scene"][0]
    ents = {e.id: e for e in scene.entities}
    assert ents["waypoints"].frame_id == "vehicle"
    assert (ents["waypoints"].spheres[1].pose.position.x, ents["waypoints"].spheres[1].pose.position.y) == (4, -1)
    # GPS track and plots.
    locs = [m[1] for m in msgs[k("gnss.fix") + "/location"]]
    assert [round(x.latitude, 6) for x in locs] == [35.0, 35.00001, 35.00002]
    assert locs[0].position_covariance_type == 2 and locs[0].position_covariance[0] == pytest.approx(4e-4)
    preds = [m[1] for m in msgs[k("plan.prediction")]]
    assert [p["steering"] for p in preds] == pytest.approx([0.0, 0.1, 0.2])
    assert all(isinstance(p["throttle"], float) for p in preds)


def test_scaling_and_colour_mapped_depth(tmp_path):
    src, out = tmp_path / "in.mcap", tmp_path / "small.mcap"
    _write_input(src, n=1)
    summary = export([src], out, image_scale=0.5, depth="colormap")
    assert summary["topics"]["/" + K.key("camera.rgbd", VEH) + "/color"] == 1
    cv2 = pytest.importorskip("cv2")
    _, msgs, _ = _read(out)
    _, color, _ = msgs["/" + K.key("camera.rgbd", VEH) + "/color"][0]
    assert cv2.imdecode(np.frombuffer(color.data, np.uint8), cv2.IMREAD_COLOR).shape == (12, 16, 3)
    sch, depth, _ = msgs["/" + K.key("camera.rgbd", VEH) + "/depth"][0]
    img = cv2.imdecode(np.frombuffer(depth.data, np.uint8), cv2.IMREAD_COLOR)
    assert sch == "foxglove.CompressedImage" and img.shape == (12, 16, 3)
    # Near is warm, far is cold, unknown black (blocks of 8x8: JPEG blurs single pixels).
    from nodes.foxglove_map import Images

    d = np.full((16, 32), np.nan, np.float32)
    d[:, 8:16], d[:, 16:24], d[:, 24:] = 1.0, 18.0, np.inf
    img = cv2.imdecode(np.frombuffer(roundtrip(Images().depth(d, 0, "camera")).data, np.uint8), cv2.IMREAD_COLOR)
    near, far = img[8, 12].astype(int), img[8, 20].astype(int)
    assert img[8, 3].max() < 16 and img[8, 28].max() < 16
    assert near[2] > near[0] + 64 and far[0] > far[2] + 64  # bgr: red near, blue far
    _, lab, _ = msgs["/" + K.key("sim.labels", VEH) + "/labels"][0]
    px = cv2.imdecode(np.frombuffer(lab.data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert px.shape == (12, 16, 3) and tuple(px[-1, 0]) == (128, 64, 128)


def test_a_failed_export_leaves_no_file(tmp_path, monkeypatch):
    import nodes.foxglove_map as fmap

    src, out = tmp_path / "in.mcap", tmp_path / "fox.mcap"
    _write_input(src, n=1)

    def broken(self, key, m):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fmap.Mapper, "convert", broken)
    with pytest.raises(RuntimeError):
        export([src], out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]


def test_bev_convention_and_palette():
    assert bev_pixel(-24, 24) == (0, 0) and bev_pixel(24, 0) == (511, 255)
    assert bev_pixel(0, 12) == (round(24 * 511 / 48), round(255 - 127.5))
    assert bev_pixel(-24, 24, 128, 256) == (0, 0) and bev_pixel(24, 0, 128, 256) == (255, 127)
    assert PALETTE_RGB.shape == (20, 3) and tuple(PALETTE_RGB[0]) == (0, 0, 0)
    assert tuple(PALETTE_RGB[19]) == (119, 11, 32)
    assert tuple(colorize(np.array([[13, 25]], np.uint8))[0, 0]) == (255, 0, 0)
    assert tuple(colorize(np.array([[25]], np.uint8))[0, 0]) == (0, 0, 0)  # out of range -> None


def test_export_cli_errors(tmp_path):
    assert main([str(tmp_path / "nope.mcap"), str(tmp_path / "o.mcap")]) == 2
    src = tmp_path / "in.mcap"
    _write_input(src, n=1)
    assert main([str(src)]) == 2
    assert main([str(src), str(src)]) == 2
    assert main([str(src), str(tmp_path / "o.mcap"), "--jpeg-quality", "0"]) == 2
    assert main([str(src), str(tmp_path / "o.mcap"), "--image-scale", "0"]) == 2
    assert not (tmp_path / "o.mcap").exists()
