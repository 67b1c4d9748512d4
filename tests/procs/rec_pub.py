"""A publisher for recorder tests and the recording bench: emits key-table keys at their table rates with valid
messages (``bus.messages.example`` fields) and realistic sizes (HD720 RGBD frames with image-like content,
SegLabels, Prediction with small seg/bev maps, node heartbeats).

    python tests/procs/rec_pub.py -e tcp/127.0.0.1:7447 [--keys camera.rgbd,gnss.fix] [--duration S | --count N]
        [--size 720x1280] [--skip KEY:SEQ ...] [--new-gen-at KEY:SEQ] [--rate-scale 1.0] [--wait-match S]

Prints ``READY recpub`` once its publishers are declared (and matched, with --wait-match), then ``SENT {json}``
with the count per key when done. One scheduler thread: the next due message of every key, in time order.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bus import keys as K  # noqa: E402
from bus.session import BusArgs, init_logging, open_session, publisher_options  # noqa: E402
from bus.codec import encode  # noqa: E402
from bus.messages import example  # noqa: E402
from units import NS  # noqa: E402

STATUS_NODES = ("camera", "gnss", "imu", "whill", "localization", "inference", "actuator")


def scene(i: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An image-like frame (sky, buildings, road with lane marks, sensor noise), its metric depth and labels."""
    rng = np.random.default_rng(i)
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    horizon = int(h * 0.45)
    labels = np.zeros((h, w), np.uint8)
    labels[:horizon] = 11  # sky
    labels[horizon:] = 1  # road
    bgr = np.zeros((h, w, 3), np.float32)
    bgr[:horizon] = np.stack([200 - 60 * rows[:horizon] / horizon + 0 * cols] * 3, -1) * [1.0, 0.8, 0.5]
    bgr[horizon:] = 100 + 20 * np.sin(cols / 37.0 + i)[..., None]
    depth = np.full((h, w), np.inf, np.float32)
    below = rows[horizon:] - horizon + 1
    depth[horizon:] = np.minimum(1.0 * 700.0 / below, 40.0) + 0 * cols
    shift = (i * 8) % w
    for b in range(6):  # buildings at fixed depths
        x0 = (b * w // 6 + shift) % w
        x1 = min(w, x0 + w // 9)
        top = int(horizon * (0.2 + 0.1 * (b % 3)))
        labels[top:horizon + h // 10, x0:x1] = 3
        bgr[top:horizon + h // 10, x0:x1] = (70 + 10 * b, 70, 75)
        depth[top:horizon + h // 10, x0:x1] = 12.0 + 3 * b
    lane = (np.abs(cols - w / 2 - 0.3 * (rows - horizon)) < 3 + (rows - horizon) * 0.02) & (rows > horizon)
    bgr[lane] = 230
    labels[lane] = 1
    noisy = bgr + rng.normal(0, 2.0, bgr.shape).astype(np.float32)
    rgb = np.clip(noisy, 0, 255).astype(np.uint8)
    depth = depth * (1 + rng.normal(0, 0.005, depth.shape)).astype(np.float32)
    depth[(rows < horizon + 2).repeat(w, 1) & (labels == 11)] = np.inf
    return rgb, depth.astype(np.float32), labels


class Source:
    """One key: its publisher, a few pre-encoded payloads, and the header to re-stamp for every message."""

    def __init__(self, session, spec: K.KeySpec, key: str, variants: list[tuple[dict, dict]], gen: int,
                 source: str, rate_hz: float):
        self.spec, self.key, self.rate_hz = spec, key, rate_hz
        self.pub = session.declare_publisher(key, **publisher_options(spec.qos))
        self.templates = []
        for fields, arrays in variants:
            payload, att = encode(spec.msg_type, fields, arrays or None, seq=0, stamp_ns=1, source=source, gen=gen,
                                  version=spec.version)
            self.templates.append((payload, msgpack.unpackb(att if att is not None else payload, raw=False),
                                   att is not None))
        self.seq = 0
        self.sent = 0
        self.gen = gen

    def put(self, skip: set[int], new_gen_at: set[int]) -> None:
        while self.seq in skip:  # a lost message, as the recorder would see it
            self.seq += 1
        if self.seq in new_gen_at:  # a restarted publisher: a new generation, seq from 0
            self.gen += 1
            new_gen_at.discard(self.seq)
            self.seq = 0
        payload, meta, has_att = self.templates[self.sent % len(self.templates)]
        meta["header"].update(seq=self.seq, stamp_ns=time.time_ns(), gen=self.gen)
        packed = msgpack.packb(meta, use_bin_type=True)
        if has_att:
            self.pub.put(payload, attachment=packed)
        else:
            self.pub.put(packed)
        self.seq += 1
        self.sent += 1


def variants_for(spec: K.KeySpec, h: int, w: int, n_frames: int) -> list[tuple[dict, dict]]:
    t = spec.msg_type
    if t == "RGBD":
        out = []
        for i in range(n_frames):
            rgb, depth, _ = scene(i, h, w)
            f, _ = example("RGBD", height=h, width=w)
            f.update(fx=700.0, fy=700.0, cx=w / 2, cy=h / 2, color_order="bgr")
            out.append((f, {"rgb": rgb, "depth": depth}))
        return out
    if t == "SegLabels":
        return [(example("SegLabels")[0], {"labels": scene(i, h, w)[2]}) for i in range(n_frames)]
    if t == "Prediction":
        f, _ = example("Prediction")
        _, _, lab = scene(0, 128, 256)
        return [(f, {"seg": lab, "bev": lab[::-1].copy()})]
    if t == "Imu":
        out = []
        for i in range(8):
            f, _ = example("Imu")
            f.update(accel_mps2=[0.01 * i, 0.0, 9.81], gyro_radps=[0.0, 0.0, 0.001 * i], mag_uT=[20.0, 0.0, -40.0])
            out.append((f, {}))
        return out
    if t == "GnssFix":
        out = []
        for i in range(10):
            f, _ = example("GnssFix")
            f.update(lat_deg=35.0 + 1e-6 * i, lon_deg=139.0 + 1e-6 * i, alt_m=40.0, h_acc_m=0.02, v_acc_m=0.03,
                     num_sv=18)
            out.append((f, {}))
        return out
    if t == "DriveCommand":
        out = []
        for i in range(20):
            f, _ = example("DriveCommand")
            f.update(steering=round(0.5 * math.sin(i / 3), 4), throttle=0.5)
            out.append((f, {}))
        return out
    return [example(t)]


def parse_pairs(items: list[str] | None) -> dict[str, set[int]]:
    out: dict[str, set[int]] = {}
    for it in items or []:
        k, v = it.rsplit(":", 1)
        out.setdefault(k, set()).add(int(v))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("-e", "--connect", action="append", required=True)
    p.add_argument("--keys", default=None, help="comma-separated key-table names (default: every recorded key)")
    p.add_argument("--vehicle", default=None)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--count", type=int, default=None, help="messages per key, then stop")
    p.add_argument("--size", default="720x1280", help="camera frame HxW (default 720x1280)")
    p.add_argument("--frames", type=int, default=4, help="distinct camera frames to cycle")
    p.add_argument("--rate-scale", type=float, default=1.0)
    p.add_argument("--skip", action="append", metavar="KEY:SEQ", help="never send this seq (a gap)")
    p.add_argument("--new-gen-at", action="append", metavar="KEY:SEQ", help="restart the generation at this seq")
    p.add_argument("--wait-match", type=float, default=0.0, help="wait up to S s for subscribers first")
    p.add_argument("--source", default="recpub")
    p.add_argument("--no-shm", action="store_true")
    a = p.parse_args(argv)
    init_logging("error")
    h, w = (int(x) for x in a.size.split("x"))
    names = a.keys.split(",") if a.keys else [s.name for s in K.recorded()]
    skip, new_gen = parse_pairs(a.skip), parse_pairs(a.new_gen_at)
    session = open_session(BusArgs(connect=a.connect, shm=not a.no_shm))
    gen = time.time_ns()
    sources: list[Source] = []
    for n in names:
        spec = K.spec(n)
        rate = (spec.rate_hz or 0.2) * a.rate_scale
        var = variants_for(spec, h, w, a.frames)
        if spec.placeholders:
            for node in STATUS_NODES:
                fields = dict(example(spec.msg_type)[0], node=node)
                sources.append(Source(session, spec, spec.key(a.vehicle, node=node), [(fields, {})], gen, node,
                                      rate))
        else:
            sources.append(Source(session, spec, spec.key(a.vehicle), var, gen, a.source, rate))
    if a.wait_match:
        t_end = time.monotonic() + a.wait_match
        while time.monotonic() < t_end and not all(s.pub.matching_status.matching for s in sources):
            time.sleep(0.01)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"READY recpub keys={len(sources)}", flush=True)
    t0 = time.monotonic_ns()
    t_end = t0 + int(a.duration * NS) if a.duration else None
    heap = [(t0, i) for i in range(len(sources))]
    heapq.heapify(heap)
    while heap and not stop.is_set():
        due, i = heapq.heappop(heap)
        if t_end is not None and due >= t_end:
            break
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) / NS)
        s = sources[i]
        s.put(skip.get(s.spec.name, set()), new_gen.get(s.spec.name, set()))
        if a.count is None or s.sent < a.count:
            heapq.heappush(heap, (due + int(NS / s.rate_hz), i))
    counts: dict[str, int] = {}
    for s in sources:
        counts[s.key] = s.sent
    print("SENT " + json.dumps(counts), flush=True)
    for s in sources:
        s.pub.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
