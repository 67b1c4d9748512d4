"""The drive monitor: what a person looks at after a run.

It watches the camera, the plan, the route and (in the simulated world) the true pose and the safety driver,
and produces

* ``summary.json``: route, completed, progress, distance, interventions (count and seconds), collisions,
  off-road events, duration, who drove;
* ``drive.mp4`` and ``strip.png``: frames in the style of the paper's Fig. 1: the RGB image, the predicted
  segmentation, and the BEV map with the waypoints as dots and the route points as circles.

The core only composes frames and keeps counts (pure, clock injected); ``finish()`` writes the files. In a run
of ``deploy/run_all.sh`` it is a process that writes into the run folder when it is stopped.

Killed (``kill -9``: no chance to write), it would lose the drive so far; so while it runs it keeps its counts in
``monitor-state.json`` in the run folder (atomically, once a second), a restart of the same run resumes from it,
and a clean stop removes it. The video and the strip start again from the restart (frames are not kept on disk).
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import cv2
import numpy as np

from deepipc.classes import PALETTE_RGB
from deepipc.config import CROP_HW, FRAME_HW
from bus.core import Core, Inputs, Out
from bus.files import RUN_DIR_ENV, write_json_atomic
from units import NS

STATE_FILE = "monitor-state.json"
STATE_EVERY_TICKS = 4  # once a second at 4 Hz
PANEL_H = 180  # height of each panel in the composed frame
STRIP_FRAMES = 6


def _colour(class_map: np.ndarray) -> np.ndarray:
    """Class map -> BGR image (OpenCV order)."""
    return np.ascontiguousarray(PALETTE_RGB[np.clip(class_map, 0, len(PALETTE_RGB) - 1)][..., ::-1])


def _fit(img: np.ndarray, height: int, interp=cv2.INTER_NEAREST) -> np.ndarray:
    w = max(1, round(img.shape[1] * height / img.shape[0]))
    return cv2.resize(img, (w, height), interpolation=interp)


def compose_frame(rgb_bgr: np.ndarray | None, seg: np.ndarray | None, bev: np.ndarray | None,
                  waypoints: np.ndarray | None, route_points: np.ndarray | None, text: str = "") -> np.ndarray:
    """One Fig. 1-style frame (BGR): camera | segmentation | BEV with waypoints (dots) and route points (circles)."""
    panels = []
    if rgb_bgr is not None:
        h, w = rgb_bgr.shape[:2]
        # The model sees the centre 512x1024 of a 720x1280 frame (deepipc.config); show the same crop.
        y0 = max(0, (h - h * CROP_HW[0] // FRAME_HW[0]) // 2)
        x0 = max(0, (w - w * CROP_HW[1] // FRAME_HW[1]) // 2)
        crop = rgb_bgr[y0:h - y0, x0:w - x0]
        panels.append(_fit(crop, PANEL_H, cv2.INTER_AREA))
    if seg is not None:
        panels.append(_fit(_colour(seg), PANEL_H))
    if bev is not None:
        bh, bw = bev.shape
        scale = PANEL_H / bh
        img = _fit(_colour(bev), PANEL_H)
        img[img.sum(axis=2) == 0] = (40, 40, 40)  # empty cells grey, so black classes do not vanish

        from deepipc.bev_cells import metres_to_bev_cell  # NumPy only (deepipc.bev would import torch)

        def draw(points, kind):
            if points is None:
                return
            pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
            rows, cols = metres_to_bev_cell(pts[:, 0], pts[:, 1], bh, bw)
            for r, c in zip(rows, cols):
                rc = (int(np.clip(c, 0, bw - 1) * scale), int(np.clip(r, 0, bh - 1) * scale))
                if kind == "wp":
                    cv2.circle(img, rc, 4, (255, 255, 255), -1, cv2.LINE_AA)
                else:
                    cv2.circle(img, rc, 9, (0, 255, 255), 2, cv2.LINE_AA)

        draw(route_points, "rp")
        draw(waypoints, "wp")
        cv2.drawMarker(img, (img.shape[1] // 2, img.shape[0] - 3), (0, 0, 255), cv2.MARKER_TRIANGLE_UP, 10, 2)
        panels.append(img)
    if not panels:
        panels.append(np.zeros((PANEL_H, PANEL_H * 2, 3), np.uint8))
    frame = np.concatenate(panels, axis=1)
    if text:
        # A dark band behind the caption (an outline drawn with a thicker stroke would not line up: OpenCV's glyph
        # advance grows with the thickness).
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        frame[: th + 8, : min(frame.shape[1], tw + 10)] //= 3
        cv2.putText(frame, text, (5, th + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return frame


class DriveMonitorCore(Core):
    name = "monitor"
    inputs = {"camera": "camera.rgbd", "plan": "plan.prediction", "route": "route.local",
              "pose": "sim.pose", "safety": "sim.safety", "cmd": "control.cmd", "manual": "control.manual"}
    outputs = ()
    rate_hz = 4.0
    grace_s = 10.0

    def __init__(self, driver: str = "deepipc", condition: str = "", frame_every: int = 1, video: bool = True):
        super().__init__()
        self.driver = driver
        self.condition = condition
        self.frame_every = max(1, frame_every)
        self.video = video
        self.strip_pool: list[tuple[int, np.ndarray]] = []  # (tick, frame), thinned as it grows
        self.strip_stride = 1
        self.frames_seen = 0
        self.ticks = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.distance_m = 0.0
        self.last_xy: tuple[float, float] | None = None
        self.collisions = 0
        self.off_road_events = 0
        self._was_colliding = False
        self._was_off = False
        self.route: dict | None = None
        self.safety: dict | None = None
        self.writer = None  # set by the shell: a callable taking one BGR frame (the video)
        self.persist = None  # set by the shell: a callable taking state() now and then (survives a kill -9)
        self.earlier_s = 0.0  # drive time of earlier lives of this monitor in the same run (resume())

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        self.first_ns = self.first_ns if self.first_ns is not None else now_ns
        self.last_ns = now_ns
        for p in inp.new["pose"]:
            xy = (p["x_m"], p["y_m"])
            if self.last_xy is not None:
                self.distance_m += math.hypot(xy[0] - self.last_xy[0], xy[1] - self.last_xy[1])
            self.last_xy = xy
            if p["collision"] and not self._was_colliding:
                self.collisions += 1
            if p["off_road"] and not self._was_off:
                self.off_road_events += 1
            self._was_colliding, self._was_off = p["collision"], p["off_road"]
        if inp.latest.get("route") is not None:
            self.route = dict(inp.latest["route"].fields)
        if inp.latest.get("safety") is not None:
            self.safety = dict(inp.latest["safety"].fields)
        self.ticks += 1
        if self.persist is not None and self.ticks % STATE_EVERY_TICKS == 0:
            self.persist(self.state())
        if self.ticks % self.frame_every == 0 and (inp.latest.get("camera") is not None
                                                   or inp.latest.get("plan") is not None):
            self._frame(inp)
        self.note = self.progress_line()
        return []

    def _frame(self, inp: Inputs) -> None:
        cam, plan, route = inp.latest.get("camera"), inp.latest.get("plan"), inp.latest.get("route")
        rgb = None
        if cam is not None:
            rgb = cam["rgb"] if cam["color_order"] == "bgr" else cam["rgb"][..., ::-1]
        seg = plan.arrays.get("seg") if plan is not None else None
        bev = plan.arrays.get("bev") if plan is not None else None
        wps = np.asarray(plan["waypoints"]) if plan is not None else None
        rps = np.asarray([route["rp1"], route["rp2"]]) if route is not None else None
        cmd = inp.latest.get("manual") if inp.status["manual"].ok else inp.latest.get("cmd")
        text = f"t={(self.last_ns - self.first_ns) / NS:5.1f}s"
        if cmd is not None:
            text += f"  steer {cmd['steering']:+.2f} throttle {cmd['throttle']:.2f}"
        if self.safety and self.safety.get("intervening"):
            text += "  SAFETY DRIVER"
        elif plan is not None and plan.get("yielding"):
            text += "  YIELDING"  # the inference node's yield guard holds the vehicle (deepipc.yield_guard)
        if plan is not None and plan["model"].startswith("untrained"):
            text += "  (untrained model)"
        frame = compose_frame(rgb, seg, bev, wps, rps, text)
        if self.writer is not None:
            self.writer(frame)
        # Keep every ``strip_stride``-th frame; when the pool is full, drop every other one and double the stride,
        # so the kept frames stay evenly spread over the whole drive in bounded memory.
        self.frames_seen += 1
        if (self.frames_seen - 1) % self.strip_stride == 0:
            self.strip_pool.append((self.ticks, frame))
            if len(self.strip_pool) > 8 * STRIP_FRAMES:
                self.strip_pool = self.strip_pool[::2]
                self.strip_stride *= 2

    def progress_line(self) -> str:
        r = self.route or {}
        s = self.safety or {}
        return (f"route {r.get('route', '?')} progress {r.get('progress', 0.0):.0%} "
                f"{'arrived ' if r.get('arrived') else ''}distance {self.distance_m:.0f} m "
                f"interventions {s.get('interventions', 0)} collisions {self.collisions}")

    def state(self) -> dict:
        """The counts a restarted monitor of the same run carries on from (see :meth:`resume`)."""
        return {"distance_m": self.distance_m, "collisions": self.collisions,
                "off_road_events": self.off_road_events, "drive_s": self._drive_s(),
                "driver": self.driver, "condition": self.condition}

    def resume(self, state: dict) -> None:
        """Carries on from an earlier life's :meth:`state`; a state of another driver or condition is refused."""
        if state.get("driver") != self.driver or state.get("condition") != self.condition:
            raise ValueError(f"the saved monitor state is of another run (driver {state.get('driver')!r}, "
                             f"condition {state.get('condition')!r})")
        values = [float(state[k]) for k in ("distance_m", "drive_s")] + [int(state[k]) for k in
                                                                           ("collisions", "off_road_events")]
        if not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError(f"the saved monitor state has a negative or non-finite count: {state}")
        self.distance_m, self.earlier_s = values[0], values[1]
        self.collisions, self.off_road_events = int(values[2]), int(values[3])

    def _drive_s(self) -> float:
        return self.earlier_s + ((self.last_ns or 0) - (self.first_ns or 0)) / NS

    def summary(self) -> dict:
        r = self.route or {}
        s = self.safety or {}
        return {
            "route": r.get("route"), "completed": bool(r.get("arrived", False)),
            "progress": round(float(r.get("progress", 0.0)), 4),
            "distance_to_go_m": round(float(r.get("distance_to_go_m", math.nan)), 2) if r else None,
            "distance_m": round(self.distance_m, 2),
            "interventions": int(s.get("interventions", 0)), "intervention_s": round(float(s.get("intervention_s", 0.0)), 2),
            "collisions": self.collisions, "off_road_events": self.off_road_events,
            "duration_s": round(self._drive_s(), 2),
            "driver": self.driver, "condition": self.condition,
            "safety_driver": self.safety is not None,
        }

    def strip(self) -> np.ndarray | None:
        if not self.strip_pool:
            return None
        idx = np.linspace(0, len(self.strip_pool) - 1, min(STRIP_FRAMES, len(self.strip_pool))).round().astype(int)
        frames = [self.strip_pool[i][1] for i in idx]
        w = max(f.shape[1] for f in frames)
        frames = [np.pad(f, ((0, 0), (0, w - f.shape[1]), (0, 0))) for f in frames]
        return np.concatenate(frames, axis=0)


class VideoSink:
    """Writes frames to an MP4 as they come (memory stays flat on long runs)."""

    def __init__(self, path: Path, fps: float = 4.0):
        self.path = path
        self.fps = fps
        self.vw = None
        self.size = None
        self.frames = 0

    def __call__(self, frame: np.ndarray) -> None:
        if self.vw is None:
            self.size = (frame.shape[1] // 2 * 2, frame.shape[0] // 2 * 2)
            self.vw = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, self.size)
        if frame.shape[1] != self.size[0] or frame.shape[0] != self.size[1]:
            frame = cv2.resize(frame, self.size)
        self.vw.write(frame)
        self.frames += 1

    def close(self) -> None:
        if self.vw is not None:
            self.vw.release()


def finish(core: DriveMonitorCore, out_dir: Path, sink: VideoSink | None = None) -> dict:
    """Writes summary.json and strip.png (and closes the video); returns the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if sink is not None:
        sink.close()
    summary = core.summary()
    strip = core.strip()
    if strip is not None:
        cv2.imwrite(str(out_dir / "strip.png"), strip)
        summary["strip"] = "strip.png"
    if sink is not None and sink.frames:
        summary["video"] = sink.path.name
    write_json_atomic(out_dir / "summary.json", summary)
    (out_dir / STATE_FILE).unlink(missing_ok=True)  # a clean stop: the next monitor here starts a new drive
    return summary


def load_state(core: DriveMonitorCore, out_dir: Path) -> bool:
    """Resumes ``core`` from the state an earlier life left in ``out_dir``; False (logged) when there is none or
    it cannot be used (unreadable, another run): the monitor then counts from zero."""
    import json
    import logging

    path = out_dir / STATE_FILE
    if not path.is_file():
        return False
    try:
        core.resume(json.loads(path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as e:
        logging.getLogger(__name__).warning("monitor: not resuming from %s: %s", path, e)
        return False
    logging.getLogger(__name__).info("monitor: resumed the drive from %s (%.0f m, %.0f s so far)", path,
                                     core.distance_m, core.earlier_s)
    return True


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("monitor")
    g.add_argument("--out-dir", default=os.environ.get(RUN_DIR_ENV, "."),
                   help="where summary.json, strip.png and drive.mp4 go (default: the launcher's run folder)")
    g.add_argument("--driver", default="deepipc", help="who drives, for the summary")
    g.add_argument("--condition", default="")
    g.add_argument("--no-video", action="store_true")


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    state: dict = {}

    def build(args):
        core = DriveMonitorCore(driver=args.driver, condition=args.condition)
        out = Path(args.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        sink = None if args.no_video else VideoSink(out / "drive.mp4")
        core.writer = sink
        if os.environ.get(RUN_DIR_ENV):  # a launcher's run folder is one run: its state is ours to resume
            load_state(core, out)
            core.persist = lambda st: write_json_atomic(out / STATE_FILE, st)
        core.close = lambda: finish(core, out, sink)  # the shell calls close() when the node stops
        state["core"] = core
        return core

    return node_main("monitor", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
