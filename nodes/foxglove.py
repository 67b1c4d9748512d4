"""``deepipc export-foxglove IN.mcap [IN2.mcap...] OUT.mcap``: a recording as Foxglove shows it.

The recorder keeps samples bit-exact in the ``deepipc-msgpack`` encoding, which Foxglove cannot read. This export
writes a second MCAP whose channels use Foxglove's well-known schemas in the JSON encoding (schema encoding
``jsonschema``, message encoding ``json``, binary data base64, as Foxglove documents), so nothing beyond the
standard library, numpy and (for JPEG/PNG) OpenCV is needed:

* every deepipc key -> ``/<key>``: its header and fields as JSON (plot ``/<key>.steering``, ``.throttle``...);
* camera.rgbd -> ``/<key>/color`` (foxglove.CompressedImage, JPEG) and ``/<key>/depth`` (foxglove.RawImage,
  16UC1 millimetres, unknown = 0);
* sim.labels -> ``/<key>/labels``: the class map in the Cityscapes palette (CompressedImage PNG);
* plan.prediction -> ``/<key>/seg`` and ``/<key>/bev`` (palette images; a black 256x512 canvas when the message
  has no BEV) and ``/<key>/bev_annotations`` (foxglove.ImageAnnotations: waypoints and route points on the BEV);
* gnss.fix -> ``/<key>/location`` (foxglove.LocationFix, for the Map panel);
* ``deepipc/recorder/stats`` (the recorder's JSON counters) is copied, and so are the metadata records.

BEV grid convention (the model's): 256 rows x 512 columns covering x in [-24, 24] m (right) and y (forward) in
[0, 24] m: ``col = round((x + 24) * (W - 1) / 48)``, ``row = round((H - 1) - (H - 1) * y / 24)``; a smaller BEV
array scales the same way; annotations are drawn at the cell centre (+0.5). Route points come from the latest
``route.local`` at the prediction's log time. Without OpenCV (or with ``--raw-images``) images are RawImage.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bus import messages as M
from bus.codec import Message, MessageError, decode
from bus.mcap_io import MESSAGE_ENCODING, McapWriter, ReadResult, iter_file, match_key
from units import NS


# 0 None + the 19 Cityscapes classes, in order (RGB).
CITYSCAPES = np.array([
    (0, 0, 0), (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153), (153, 153, 153),
    (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152), (70, 130, 180), (220, 20, 60), (255, 0, 0),
    (0, 0, 142), (0, 0, 70), (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32)], dtype=np.uint8)
CLASS_NAMES = ("none", "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign",
               "vegetation", "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle",
               "bicycle")
assert len(CITYSCAPES) == M.NUM_CLASSES == len(CLASS_NAMES)

BEV_H, BEV_W = 256, 512
BEV_X_M, BEV_Y_M = 24.0, 24.0


def colorize(labels: np.ndarray) -> np.ndarray:
    """RGB image of a class map (ids above the palette are drawn as class 0)."""
    ids = labels.astype(np.intp)
    ids[(ids < 0) | (ids >= len(CITYSCAPES))] = 0
    return CITYSCAPES[ids]


def bev_pixel(x: float, y: float, h: int = BEV_H, w: int = BEV_W) -> tuple[int, int]:
    """(col, row) of a vehicle-frame point (x right, y forward, metres) on an h x w BEV grid."""
    col = round((x + BEV_X_M) * (w - 1) / (2 * BEV_X_M))
    row = round((h - 1) - (h - 1) * y / BEV_Y_M)
    return col, row


def stamp(ns: int) -> dict[str, int]:
    return {"sec": int(ns) // NS, "nsec": int(ns) % NS}


# -- JSON schemas (Foxglove's well-known ones, written out here: no dependency) --------------------------------------
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                           "nsec": {"type": "integer", "minimum": 0,
                                                                    "maximum": 999999999}}}
_B64 = {"type": "string", "contentEncoding": "base64"}
_COLOR = {"title": "foxglove.Color", "type": "object",
          "properties": {c: {"type": "number"} for c in "rgba"}, "required": list("rgba")}
_POINT2 = {"title": "foxglove.Point2", "type": "object", "properties": {"x": {"type": "number"},
                                                                        "y": {"type": "number"}},
           "required": ["x", "y"]}
_KV = {"type": "array", "items": {"title": "foxglove.KeyValuePair", "type": "object",
                                  "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}}

FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.CompressedImage": {
        "title": "foxglove.CompressedImage", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "data": _B64,
                       "format": {"type": "string"}},
    },
    "foxglove.RawImage": {
        "title": "foxglove.RawImage", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                       "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
                       "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0}, "data": _B64},
    },
    "foxglove.LocationFix": {
        "title": "foxglove.LocationFix", "type": "object",
        "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "latitude": {"type": "number"},
                       "longitude": {"type": "number"}, "altitude": {"type": "number"},
                       "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9,
                                               "maxItems": 9},
                       "position_covariance_type": {"title": "foxglove.PositionCovarianceType",
                                                    "oneOf": [{"title": t, "const": i} for i, t in enumerate(
                                                        ("UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN", "KNOWN"))]},
                       "heading": {"type": "number"}, "color": _COLOR},
        "required": ["timestamp", "frame_id", "latitude", "longitude", "altitude", "position_covariance",
                     "position_covariance_type"],
    },
    "foxglove.ImageAnnotations": {
        "title": "foxglove.ImageAnnotations", "type": "object",
        "properties": {
            "circles": {"type": "array", "items": {
                "title": "foxglove.CircleAnnotation", "type": "object",
                "properties": {"timestamp": _TIME, "position": _POINT2, "diameter": {"type": "number"},
                               "thickness": {"type": "number"}, "fill_color": _COLOR, "outline_color": _COLOR,
                               "metadata": _KV}}},
            "points": {"type": "array", "items": {
                "title": "foxglove.PointsAnnotation", "type": "object",
                "properties": {"timestamp": _TIME,
                               "type": {"title": "foxglove.PointsAnnotationType",
                                        "oneOf": [{"title": t, "const": i} for i, t in enumerate(
                                            ("UNKNOWN", "POINTS", "LINE_LOOP", "LINE_STRIP", "LINE_LIST"))]},
                               "points": {"type": "array", "items": _POINT2}, "outline_color": _COLOR,
                               "outline_colors": {"type": "array", "items": _COLOR}, "fill_color": _COLOR,
                               "thickness": {"type": "number"}, "metadata": _KV}}},
            "texts": {"type": "array", "items": {
                "title": "foxglove.TextAnnotation", "type": "object",
                "properties": {"timestamp": _TIME, "position": _POINT2, "text": {"type": "string"},
                               "font_size": {"type": "number"}, "text_color": _COLOR, "background_color": _COLOR,
                               "metadata": _KV}}},
        },
        "required": ["circles", "points", "texts"],
    },
}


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


# -- images ----------------------------------------------------------------------------------------------------------
def _cv2():
    try:
        import cv2

        return cv2
    except ImportError:
        return None


class Images:
    def __init__(self, raw: bool = False, jpeg_quality: int = 90, scale: float = 1.0):
        self.cv2 = None if raw else _cv2()
        self.quality = jpeg_quality
        self.scale = scale

    def _resize(self, a: np.ndarray, nearest: bool) -> np.ndarray:
        if self.scale == 1.0:
            return a
        h, w = a.shape[:2]
        nh, nw = max(1, round(h * self.scale)), max(1, round(w * self.scale))
        if self.cv2 is not None:
            return self.cv2.resize(a, (nw, nh), interpolation=self.cv2.INTER_NEAREST if nearest
                                   else self.cv2.INTER_AREA)
        rows = (np.arange(nh) * h // nh)
        cols = (np.arange(nw) * w // nw)
        return a[rows][:, cols]

    def colour(self, img: np.ndarray, order: str, ts: int, frame: str, lossy: bool = True,
               nearest: bool = False) -> tuple[str, dict]:
        """An 8-bit colour image (channel order ``bgr`` or ``rgb``) as CompressedImage (JPEG, or PNG when not
        ``lossy``) or, without OpenCV, RawImage."""
        img = self._resize(np.ascontiguousarray(img), nearest)
        if self.cv2 is not None:
            bgr = img if order == "bgr" else img[..., ::-1]
            ok, buf = (self.cv2.imencode(".jpg", np.ascontiguousarray(bgr),
                                         [self.cv2.IMWRITE_JPEG_QUALITY, self.quality]) if lossy
                       else self.cv2.imencode(".png", np.ascontiguousarray(bgr)))
            if ok:
                return "foxglove.CompressedImage", {"timestamp": stamp(ts), "frame_id": frame,
                                                    "format": "jpeg" if lossy else "png",
                                                    "data": base64.b64encode(buf.tobytes()).decode()}
        h, w = img.shape[:2]
        return "foxglove.RawImage", {"timestamp": stamp(ts), "frame_id": frame, "width": w, "height": h,
                                     "encoding": "bgr8" if order == "bgr" else "rgb8", "step": w * 3,
                                     "data": base64.b64encode(img.tobytes()).decode()}

    def depth(self, depth: np.ndarray, ts: int, frame: str) -> tuple[str, dict]:
        """Metric depth as RawImage 16UC1 in millimetres (unknown / out of range = 0)."""
        d = self._resize(depth, nearest=True)
        mm = np.where(np.isfinite(d), np.clip(d * 1000.0, 0, 65535), 0).astype("<u2")
        h, w = mm.shape
        return "foxglove.RawImage", {"timestamp": stamp(ts), "frame_id": frame, "width": w, "height": h,
                                     "encoding": "16UC1", "step": w * 2,
                                     "data": base64.b64encode(mm.tobytes()).decode()}


def _rgba(r: int, g: int, b: int, a: float = 1.0) -> dict:
    return {"r": r / 255, "g": g / 255, "b": b / 255, "a": a}


WAYPOINT_COLOUR = _rgba(255, 255, 0)
ROUTE_COLOUR = _rgba(0, 255, 255)


def bev_annotations(ts: int, waypoints: list, route_points: list, h: int, w: int) -> dict:
    """Waypoints (a line from the vehicle through them, and a circle each) and route points on an h x w BEV."""
    t = stamp(ts)
    s = max(h, w) / BEV_W  # sizes scale with the image

    def px(p):
        c, r = bev_pixel(float(p[0]), float(p[1]), h, w)
        return {"x": c + 0.5, "y": r + 0.5}

    circles, texts = [], []
    for i, p in enumerate(waypoints):
        circles.append({"timestamp": t, "position": px(p), "diameter": 10 * s, "thickness": 2 * s,
                        "fill_color": WAYPOINT_COLOUR, "outline_color": _rgba(0, 0, 0), "metadata": []})
        texts.append({"timestamp": t, "position": {"x": px(p)["x"] + 6 * s, "y": px(p)["y"]}, "text": f"wp{i + 1}",
                      "font_size": 12 * s, "text_color": WAYPOINT_COLOUR, "background_color": _rgba(0, 0, 0, 0.5),
                      "metadata": []})
    for i, p in enumerate(route_points):
        circles.append({"timestamp": t, "position": px(p), "diameter": 14 * s, "thickness": 3 * s,
                        "fill_color": _rgba(0, 0, 0, 0), "outline_color": ROUTE_COLOUR, "metadata": []})
        texts.append({"timestamp": t, "position": {"x": px(p)["x"] + 8 * s, "y": px(p)["y"]}, "text": f"rp{i + 1}",
                      "font_size": 12 * s, "text_color": ROUTE_COLOUR, "background_color": _rgba(0, 0, 0, 0.5),
                      "metadata": []})
    points = []
    if waypoints:
        points.append({"timestamp": t, "type": 3, "points": [px((0.0, 0.0))] + [px(p) for p in waypoints],
                       "outline_color": WAYPOINT_COLOUR, "outline_colors": [], "fill_color": _rgba(0, 0, 0, 0),
                       "thickness": 2 * s, "metadata": []})
    return {"circles": circles, "points": points, "texts": texts}


# -- the export --------------------------------------------------------------------------------------------------------
class _Out:
    def __init__(self, path: Path, level: int):
        self.w = McapWriter(path, level=level, chunk_bytes=8 * 1024 * 1024, chunk_seconds=0,
                            library="deepipc-export-foxglove")
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def schema(self, name: str, schema: dict | bytes, encoding: str = "jsonschema") -> int:
        if name not in self.schemas:
            data = schema if isinstance(schema, bytes) else json.dumps(schema).encode()
            self.schemas[name] = self.w.add_schema(name, encoding, data)
        return self.schemas[name]

    def put(self, topic: str, schema_name: str, obj: dict | bytes, log_time: int, publish_time: int,
            schema: dict | None = None) -> None:
        cid = self.channels.get(topic)
        if cid is None:
            sid = self.schema(schema_name, schema if schema is not None else FOXGLOVE_SCHEMAS[schema_name])
            cid = self.channels[topic] = self.w.add_channel(topic, "json", sid)
        data = obj if isinstance(obj, bytes) else json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self.w.add_message(cid, log_time, publish_time, 0, data)
        self.counts[topic] = self.counts.get(topic, 0) + 1


def export(inputs: list[str | Path], output: str | Path, *, raw_images: bool = False, jpeg_quality: int = 90,
           image_scale: float = 1.0, level: int = 3) -> dict:
    """Writes the Foxglove view of the recording(s); returns counts per exported topic and what was skipped."""
    out = _Out(Path(output), level)
    imgs = Images(raw_images, jpeg_quality, image_scale)
    latest_route: dict[str, Message] = {}  # vehicle -> latest route.local
    skipped: dict[str, str] = {}
    truncated = []
    for path in inputs:
        res = ReadResult()
        for rec in iter_file(path, res):
            ch = rec.channel
            if ch.message_encoding == "json":
                s = json.loads(ch.schema_data) if ch.schema_encoding == "jsonschema" and ch.schema_data else {}
                out.put(ch.topic, ch.schema_name or ch.topic, rec.data, rec.log_time, rec.publish_time,
                        schema=s or {"type": "object"})
                continue
            if ch.message_encoding != MESSAGE_ENCODING:
                skipped.setdefault(ch.topic, f"encoding {ch.message_encoding}")
                continue
            try:
                m = decode(*rec.sample())
            except (MessageError, ValueError) as e:
                skipped.setdefault(ch.topic, str(e))
                continue
            _export_message(out, imgs, ch.topic, m, rec.log_time, latest_route)
        if res.truncated:
            truncated.append(str(path))
        for name, md in res.metadata:
            out.w.add_metadata(name, md)
    out.w.add_metadata("deepipc.foxglove", {"inputs": [str(p) for p in inputs], "topics": out.counts,
                                            "skipped": skipped})
    out.w.close()
    return {"topics": dict(sorted(out.counts.items())), "skipped": skipped, "truncated_inputs": truncated}


def _export_message(out: _Out, imgs: Images, key: str, m: Message, log_time: int,
                    latest_route: dict[str, Message]) -> None:
    ts = m.stamp_ns
    topic = "/" + key
    schema = M.schema(m.type, m.version)
    body = {"timestamp": stamp(ts), "header": m.header, "valid": m.valid, **_clean(m.fields)}
    out.put(topic, f"deepipc.{m.type}", body, log_time, ts, schema=fields_schema(schema))
    spec, _, vehicle = match_key(key)
    if m.type == "RGBD":
        name, msg = imgs.colour(m.arrays["rgb"], m.fields["color_order"], ts, m.fields.get("frame_id") or "camera")
        out.put(topic + "/color", name, msg, log_time, ts)
        name, msg = imgs.depth(m.arrays["depth"], ts, m.fields.get("frame_id") or "camera")
        out.put(topic + "/depth", name, msg, log_time, ts)
    elif m.type == "SegLabels":
        name, msg = imgs.colour(colorize(m.arrays["labels"]), "rgb", ts, "camera", lossy=False, nearest=True)
        out.put(topic + "/labels", name, msg, log_time, ts)
    elif m.type == "LocalRoute":
        latest_route[vehicle or ""] = m
    elif m.type == "Prediction":
        if "seg" in m.arrays:
            name, msg = imgs.colour(colorize(m.arrays["seg"]), "rgb", ts, "camera", lossy=False, nearest=True)
            out.put(topic + "/seg", name, msg, log_time, ts)
        bev = m.arrays.get("bev")
        canvas = colorize(bev) if bev is not None else np.zeros((BEV_H, BEV_W, 3), np.uint8)
        h, w = canvas.shape[:2]
        name, msg = imgs.colour(canvas, "rgb", ts, "bev", lossy=False, nearest=True)
        out.put(topic + "/bev", name, msg, log_time, ts)
        r = latest_route.get(vehicle or "")
        rps = [r.fields["rp1"], r.fields["rp2"]] if r is not None else []
        sc = imgs.scale
        ann = bev_annotations(ts, m.fields["waypoints"], rps, max(1, round(h * sc)), max(1, round(w * sc)))
        out.put(topic + "/bev_annotations", "foxglove.ImageAnnotations", ann, log_time, ts)
    elif m.type == "GnssFix":
        f = m.fields
        if m.valid and math.isfinite(f["lat_deg"]) and math.isfinite(f["lon_deg"]):
            ha = f["h_acc_m"] if math.isfinite(f["h_acc_m"]) else 0.0
            va = f["v_acc_m"] if math.isfinite(f["v_acc_m"]) else 0.0
            known = math.isfinite(f["h_acc_m"]) and math.isfinite(f["v_acc_m"])
            out.put(topic + "/location", "foxglove.LocationFix", {
                "timestamp": stamp(ts), "frame_id": "gnss", "latitude": f["lat_deg"], "longitude": f["lon_deg"],
                "altitude": f["alt_m"] if math.isfinite(f["alt_m"]) else 0.0,
                "position_covariance": [ha * ha, 0, 0, 0, ha * ha, 0, 0, 0, va * va],
                "position_covariance_type": 2 if known else 0,
            }, log_time, ts)


# -- the command -----------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="input recording(s), then the output file (last)")
    p.add_argument("--raw-images", action="store_true", help="RawImage everywhere (no JPEG/PNG, bigger)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of camera colour (default 90)")
    p.add_argument("--image-scale", type=float, default=1.0, help="scale every image by this factor (default 1)")
    p.add_argument("--level", type=int, default=3, help="zstd level of the output chunks (default 3)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


def run(args: argparse.Namespace) -> int:
    if len(args.paths) < 2:
        print("error: give the input recording(s) and the output file", file=sys.stderr)
        return 2
    inputs, output = [Path(p) for p in args.paths[:-1]], Path(args.paths[-1])
    from bus.recording_check import mcap_problem

    for p in inputs:
        problem = mcap_problem(p)
        if problem:
            print(f"error: {p}: {problem}", file=sys.stderr)
            return 2
    if output.resolve() in {p.resolve() for p in inputs}:
        print("error: the output would overwrite an input", file=sys.stderr)
        return 2
    if not 0 < args.image_scale <= 4:
        print("error: --image-scale must be in (0, 4]", file=sys.stderr)
        return 2
    summary = export(inputs, output, raw_images=args.raw_images, jpeg_quality=args.jpeg_quality,
                     image_scale=args.image_scale, level=args.level)
    if args.json:
        print(json.dumps(summary))
    else:
        for t, n in summary["topics"].items():
            print(f"{t}: {n}")
        for t, why in summary["skipped"].items():
            print(f"skipped {t}: {why}")
        for p in summary["truncated_inputs"]:
            print(f"note: {p} ends early (read up to its last complete chunk)")
        print(f"wrote {output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="deepipc export-foxglove", description=__doc__.split("\n\n")[0], allow_abbrev=False)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
