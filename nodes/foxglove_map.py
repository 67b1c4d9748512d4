"""deepipc messages as Foxglove's well-known messages, and the channels that carry them.

One mapping for the two places that show a drive in Foxglove: ``deepipc export-foxglove`` (a recording to an MCAP
file) and ``deepipc view`` (the live bus to Foxglove's WebSocket server). Both log the same topics with the same
schemas through ``foxglove-sdk`` (protobuf encoding for the well-known schemas, JSON for the rest), so one layout
(``deploy/foxglove/deepipc.json``) opens either.

Topics, for a message on key K:

* ``/K``: its header and fields as JSON (plot ``/K.steering``, ``.throttle``...; schema ``deepipc.<Type>``);
* camera.rgbd -> ``/K/color`` (CompressedImage, JPEG) and ``/K/depth`` (colour-mapped CompressedImage JPEG, 0 to
  ``DEPTH_MAX_M``, unknown black; or RawImage 16UC1 millimetres with ``depth="raw16"``);
* sim.labels -> ``/K/labels``; plan.prediction -> ``/K/seg``, ``/K/bev`` (the class palette of
  ``deepipc.classes``, PNG; a black 256x512 canvas when the message has no BEV), ``/K/bev_annotations``
  (ImageAnnotations: waypoints and route points on the BEV) and ``/K/scene`` (SceneUpdate in the ``vehicle``
  frame: the waypoints and the route points);
* gnss.fix -> ``/K/location`` (LocationFix, for the Map panel);
* sim.pose -> ``/K/tf`` (FrameTransform ``world`` -> ``vehicle``) and ``/K/scene`` (the vehicle and its track in
  the ``world`` frame);
* node.status -> ``/deepipc/nodes``: every node's latest state in one JSON message (a Table or Raw Message panel).

BEV grid convention (the model's): 256 rows x 512 columns covering x in [-24, 24] m (right) and y (forward) in
[0, 24] m: ``col = round((x + 24) * (W - 1) / 48)``, ``row = round((H - 1) - (H - 1) * y / 24)``; a smaller BEV
array scales the same way; annotations are drawn at the cell centre (+0.5). Route points come from the latest
``route.local`` before the prediction.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

import foxglove
from foxglove import channels as fc
from foxglove import messages as fm

from bus import messages as M
from bus.codec import Message
from bus.mcap_io import match_key
from deepipc.classes import NUM_CLASSES, PALETTE_RGB
from units import NS
from vehicle.whill import TRACK_WIDTH_M

BEV_H, BEV_W = 256, 512
BEV_X_M, BEV_Y_M = 24.0, 24.0
DEPTH_MAX_M = 20.0  # the colour map's far end: the camera's useful range for the BEV (24 m) rounded down
TRACK_POINTS = 2000  # world-frame track kept for the scene: ~40 s of sim.pose at 50 Hz
TRACK_EVERY = 10  # the track line goes out with every 10th pose (5 Hz): a 2000-point line 50 times a second
NODES_TOPIC = "/deepipc/nodes"


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB image of a class map in the project's palette (ids outside it are drawn as class 0, so a corrupt
    message still shows)."""
    ids = labels.astype(np.intp)
    ids[(ids < 0) | (ids >= NUM_CLASSES)] = 0
    return PALETTE_RGB[ids]


def bev_pixel(x: float, y: float, h: int = BEV_H, w: int = BEV_W) -> tuple[int, int]:
    """(col, row) of a vehicle-frame point (x right, y forward, metres) on an h x w BEV grid."""
    col = round((x + BEV_X_M) * (w - 1) / (2 * BEV_X_M))
    row = round((h - 1) - (h - 1) * y / BEV_Y_M)
    return col, row


def timestamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(int(ns) // NS, int(ns) % NS)


def _rgba(r: int, g: int, b: int, a: float = 1.0) -> fm.Color:
    return fm.Color(r=r / 255, g=g / 255, b=b / 255, a=a)


WAYPOINT_RGB = (255, 255, 0)
ROUTE_RGB = (0, 255, 255)


def _clean(v: Any) -> Any:
    """JSON-safe: NaN and infinities become null (JSON has neither)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        return _clean(v.item())
    return v


@dataclass(frozen=True)
class Json:
    """A JSON message with its JSON schema (the non-well-known topics); a ``bytes`` body is JSON already (copied
    from a recording's JSON channel as it is)."""
    schema_name: str
    schema: dict
    body: Any

    def encode(self) -> bytes:
        if isinstance(self.body, bytes):
            return self.body
        return json.dumps(self.body, separators=(",", ":"), allow_nan=False).encode()


_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}


def fields_schema(s: M.Schema) -> dict:
    """A JSON schema of a deepipc message's header and fields (arrays left out), for plots and the raw view."""
    kinds = {"float": {"type": "number"}, "int": {"type": "integer"}, "bool": {"type": "boolean"},
             "str": {"type": "string"}, "map": {"type": "object"}, "list": {"type": "array"}}
    props: dict[str, Any] = {
        "timestamp": _TIME,
        "header": {"type": "object", "properties": {"type": {"type": "string"}, "ver": {"type": "integer"},
                                                    "seq": {"type": "integer"}, "stamp_ns": {"type": "integer"},
                                                    "source": {"type": "string"}, "gen": {"type": "integer"}}},
        "valid": {"type": "boolean"},
    }
    for name, f in s.fields.items():
        if f.kind == "vec":
            item: dict = {"type": "number"}
            for _ in (f.shape or (0,))[1:]:
                item = {"type": "array", "items": item}
            props[name] = {"type": "array", "items": item}
        else:
            props[name] = dict(kinds[f.kind])
        if f.doc:
            props[name]["description"] = f.doc
    return {"title": f"deepipc.{s.type}", "type": "object", "properties": props}


NODES_SCHEMA = {"title": "deepipc.NodeStates", "type": "object",
                "properties": {"timestamp": _TIME, "nodes": {"type": "array", "items": {"type": "object"}},
                               "unhappy": {"type": "array", "items": {"type": "string"}}}}


class Images:
    """Encodes images: JPEG for the camera and depth (lossy is fine, small matters), PNG for class maps (a class
    is a colour: JPEG would blur the boundaries into colours of other classes)."""

    def __init__(self, jpeg_quality: int = 90, scale: float = 1.0, depth: str = "colormap"):
        import cv2

        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"JPEG quality must be in [1, 100], got {jpeg_quality}")
        if not 0 < scale <= 4:
            raise ValueError(f"image scale must be in (0, 4], got {scale}")
        if depth not in ("colormap", "raw16"):
            raise ValueError(f"depth must be colormap or raw16, got {depth!r}")
        self.cv2 = cv2
        self.quality = jpeg_quality
        self.scale = scale
        self.depth_mode = depth

    def size(self, h: int, w: int) -> tuple[int, int]:
        return max(1, round(h * self.scale)), max(1, round(w * self.scale))

    def _resize(self, a: np.ndarray, nearest: bool) -> np.ndarray:
        if self.scale == 1.0:
            return a
        nh, nw = self.size(*a.shape[:2])
        return self.cv2.resize(a, (nw, nh), interpolation=self.cv2.INTER_NEAREST if nearest else self.cv2.INTER_AREA)

    def _compressed(self, bgr: np.ndarray, ts: int, frame: str, lossy: bool) -> fm.CompressedImage:
        bgr = np.ascontiguousarray(bgr)
        ok, buf = (self.cv2.imencode(".jpg", bgr, [self.cv2.IMWRITE_JPEG_QUALITY, self.quality]) if lossy
                   else self.cv2.imencode(".png", bgr))
        if not ok:
            raise ValueError(f"OpenCV could not encode a {bgr.shape} image")
        return fm.CompressedImage(timestamp=timestamp(ts), frame_id=frame, data=buf.tobytes(),
                                  format="jpeg" if lossy else "png")

    def colour(self, img: np.ndarray, order: str, ts: int, frame: str) -> fm.CompressedImage:
        img = self._resize(np.ascontiguousarray(img), nearest=False)
        return self._compressed(img if order == "bgr" else img[..., ::-1], ts, frame, lossy=True)

    def classes(self, labels: np.ndarray, ts: int, frame: str) -> fm.CompressedImage:
        rgb = self._resize(colorize(labels), nearest=True)
        return self._compressed(rgb[..., ::-1], ts, frame, lossy=False)

    def depth(self, depth: np.ndarray, ts: int, frame: str) -> fm.CompressedImage | fm.RawImage:
        d = self._resize(depth, nearest=True)
        known = np.isfinite(d)
        if self.depth_mode == "raw16":
            mm = np.where(known, np.clip(d * 1000.0, 0, 65535), 0).astype("<u2")
            h, w = mm.shape
            return fm.RawImage(timestamp=timestamp(ts), frame_id=frame, width=w, height=h, encoding="16UC1",
                               step=w * 2, data=mm.tobytes())
        # Near is warm: TURBO from red (0 m) to blue (DEPTH_MAX_M); unknown and beyond range black.
        u8 = (255 - np.clip(np.where(known, d, DEPTH_MAX_M) / DEPTH_MAX_M, 0, 1) * 255).astype(np.uint8)
        bgr = self.cv2.applyColorMap(u8, self.cv2.COLORMAP_TURBO)
        bgr[~known] = 0
        return self._compressed(bgr, ts, frame, lossy=True)


def bev_annotations(ts: int, waypoints: list, route_points: list, h: int, w: int) -> fm.ImageAnnotations:
    """Waypoints (a line from the vehicle through them, and a circle each) and route points on an h x w BEV."""
    t = timestamp(ts)
    s = max(h, w) / BEV_W  # sizes scale with the image

    def px(p) -> tuple[float, float]:
        c, r = bev_pixel(float(p[0]), float(p[1]), h, w)
        return c + 0.5, r + 0.5

    circles, texts = [], []
    for kind, pts, rgb, d, fill in (("wp", waypoints, WAYPOINT_RGB, 10, True), ("rp", route_points, ROUTE_RGB, 14,
                                                                                  False)):
        for i, p in enumerate(pts):
            x, y = px(p)
            circles.append(fm.CircleAnnotation(
                timestamp=t, position=fm.Point2(x=x, y=y), diameter=d * s, thickness=(2 if fill else 3) * s,
                fill_color=_rgba(*rgb) if fill else _rgba(0, 0, 0, 0),
                outline_color=_rgba(0, 0, 0) if fill else _rgba(*rgb)))
            texts.append(fm.TextAnnotation(
                timestamp=t, position=fm.Point2(x=x + (d // 2 + 1) * s, y=y), text=f"{kind}{i + 1}",
                font_size=12 * s, text_color=_rgba(*rgb), background_color=_rgba(0, 0, 0, 0.5)))
    points = []
    if len(waypoints):
        points.append(fm.PointsAnnotation(
            timestamp=t, type=fm.PointsAnnotationType.LineStrip,
            points=[fm.Point2(x=x, y=y) for x, y in [px((0.0, 0.0))] + [px(p) for p in waypoints]],
            outline_color=_rgba(*WAYPOINT_RGB), thickness=2 * s))
    return fm.ImageAnnotations(timestamp=t, circles=circles, points=points, texts=texts)


def _yaw_quat(yaw: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _sphere(x: float, y: float, d: float, rgb) -> fm.SpherePrimitive:
    return fm.SpherePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0), orientation=_yaw_quat(0.0)),
                              size=fm.Vector3(x=d, y=d, z=d), color=_rgba(*rgb))


def _plan_scene(ts: int, waypoints: list, route_points: list) -> fm.SceneUpdate:
    """The plan in the ``vehicle`` frame. The model's frame is x right, y forward; the scene's is Foxglove's
    (x forward, y left), so (x, y) -> (y, -x)."""
    t = timestamp(ts)
    wp = [(float(p[1]), -float(p[0])) for p in waypoints]
    rp = [(float(p[1]), -float(p[0])) for p in route_points]
    lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.08,
                              points=[fm.Point3(x=x, y=y, z=0.0) for x, y in [(0.0, 0.0)] + wp],
                              color=_rgba(*WAYPOINT_RGB))] if wp else []
    return fm.SceneUpdate(entities=[
        fm.SceneEntity(timestamp=t, frame_id="vehicle", id="waypoints", lines=lines,
                       spheres=[_sphere(x, y, 0.3, WAYPOINT_RGB) for x, y in wp]),
        fm.SceneEntity(timestamp=t, frame_id="vehicle", id="route_points",
                       spheres=[_sphere(x, y, 0.5, ROUTE_RGB) for x, y in rp]),
    ])


class Mapper:
    """Turns decoded messages into (topic, Foxglove message) pairs. Keeps what later messages are drawn with:
    the latest route per vehicle (the BEV's route points), the track, every node's state."""

    def __init__(self, images: Images):
        self.images = images
        self.latest_route: dict[str, Message] = {}
        self.track: deque[tuple[float, float]] = deque(maxlen=TRACK_POINTS)
        self.poses = 0
        self.nodes: dict[str, dict] = {}

    def convert(self, key: str, m: Message) -> list[tuple[str, Any]]:
        ts = m.stamp_ns
        topic = "/" + key
        body = {"timestamp": {"sec": ts // NS, "nsec": ts % NS}, "header": m.header, "valid": m.valid,
                **_clean(m.fields)}
        out: list[tuple[str, Any]] = [(topic, Json(f"deepipc.{m.type}", fields_schema(M.schema(m.type, m.version)),
                                                   body))]
        spec, _, vehicle = match_key(key)
        f = m.fields
        if m.type == "RGBD":
            frame = f.get("frame_id") or "camera"
            out.append((topic + "/color", self.images.colour(m.arrays["rgb"], f["color_order"], ts, frame)))
            out.append((topic + "/depth", self.images.depth(m.arrays["depth"], ts, frame)))
        elif m.type == "SegLabels":
            out.append((topic + "/labels", self.images.classes(m.arrays["labels"], ts, "camera")))
        elif m.type == "LocalRoute":
            self.latest_route[vehicle or ""] = m
        elif m.type == "Prediction":
            if "seg" in m.arrays:
                out.append((topic + "/seg", self.images.classes(m.arrays["seg"], ts, "camera")))
            bev = m.arrays.get("bev")
            bev = bev if bev is not None else np.zeros((BEV_H, BEV_W), np.uint8)
            out.append((topic + "/bev", self.images.classes(bev, ts, "bev")))
            r = self.latest_route.get(vehicle or "")
            rps = [r.fields["rp1"], r.fields["rp2"]] if r is not None else []
            h, w = self.images.size(*bev.shape[:2])
            out.append((topic + "/bev_annotations", bev_annotations(ts, f["waypoints"], rps, h, w)))
            out.append((topic + "/scene", _plan_scene(ts, f["waypoints"], rps)))
        elif m.type == "GnssFix":
            if m.valid and math.isfinite(f["lat_deg"]) and math.isfinite(f["lon_deg"]):
                known = math.isfinite(f["h_acc_m"]) and math.isfinite(f["v_acc_m"])
                ha, va = (f["h_acc_m"], f["v_acc_m"]) if known else (0.0, 0.0)
                out.append((topic + "/location", fm.LocationFix(
                    timestamp=timestamp(ts), frame_id="gnss", latitude=f["lat_deg"], longitude=f["lon_deg"],
                    altitude=f["alt_m"] if math.isfinite(f["alt_m"]) else 0.0,
                    position_covariance=[ha * ha, 0, 0, 0, ha * ha, 0, 0, 0, va * va],
                    position_covariance_type=(fm.LocationFixPositionCovarianceType.DiagonalKnown if known
                                              else fm.LocationFixPositionCovarianceType.Unknown))))
        elif m.type == "SimPose":
            out.extend(self._pose(topic, ts, f))
        elif m.type == "NodeStatus":
            self.nodes[f["node"]] = {"node": f["node"], "state": f["state"], "host": f["host"], "pid": f["pid"],
                                     "uptime_s": _clean(f["uptime_s"]), "loop_age_s": _clean(f["loop_age_s"]),
                                     "note": f["note"], "stamp_ns": ts}
            nodes = [self.nodes[k] for k in sorted(self.nodes)]
            out.append((NODES_TOPIC, Json("deepipc.NodeStates", NODES_SCHEMA, {
                "timestamp": body["timestamp"], "nodes": nodes,
                "unhappy": [n["node"] for n in nodes if n["state"] not in ("running", "starting")]})))
        return out

    def _pose(self, topic: str, ts: int, f: dict) -> list[tuple[str, Any]]:
        t = timestamp(ts)
        x, y, yaw = float(f["x_m"]), float(f["y_m"]), float(f["yaw_rad"])
        self.track.append((x, y))
        self.poses += 1
        out: list[tuple[str, Any]] = [(topic + "/tf", fm.FrameTransform(
            timestamp=t, parent_frame_id="world", child_frame_id="vehicle",
            translation=fm.Vector3(x=x, y=y, z=0.0), rotation=_yaw_quat(yaw)))]
        if self.poses % TRACK_EVERY == 1:
            colour = _rgba(255, 60, 60) if f["collision"] or f["off_road"] else _rgba(255, 255, 255)
            body = fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=0.0, y=0.0, z=0.4), orientation=_yaw_quat(0)),
                                    size=fm.Vector3(x=1.0, y=TRACK_WIDTH_M + 0.2, z=0.8), color=colour)
            out.append((topic + "/scene", fm.SceneUpdate(entities=[
                fm.SceneEntity(timestamp=t, frame_id="vehicle", id="vehicle", cubes=[body]),
                fm.SceneEntity(timestamp=t, frame_id="world", id="track", lines=[fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineStrip, thickness=0.1, color=_rgba(255, 128, 0),
                    points=[fm.Point3(x=px, y=py, z=0.0) for px, py in self.track])]),
            ])))
        return out


class Channels:
    """Foxglove channels by topic on one context, made on first use (a well-known message gets its typed channel,
    protobuf-encoded; a ``Json`` one a JSON channel with its schema)."""

    def __init__(self, context: foxglove.Context):
        self.context = context
        self.channels: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def log(self, topic: str, msg: Any, log_time: int | None = None) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = self._make(topic, msg)
        if isinstance(msg, Json):
            ch.log(msg.encode(), log_time=log_time)
        else:
            ch.log(msg, log_time=log_time)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _make(self, topic: str, msg: Any):
        if isinstance(msg, Json):
            schema = foxglove.Schema(name=msg.schema_name, encoding="jsonschema", data=json.dumps(msg.schema).encode())
            return foxglove.Channel(topic, schema=schema, message_encoding="json", context=self.context)
        return getattr(fc, type(msg).__name__ + "Channel")(topic, context=self.context)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.channels.clear()
