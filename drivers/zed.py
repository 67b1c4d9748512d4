"""ZED stereo camera bridge: ``python -m drivers.zed [--backend auto|sdk|uvc] [--device 0] [--calib SN123.conf]``.

Publishes ``camera.rgbd`` -- the same key and message as the mock camera: the rectified left image (``bgr``),
metric depth (float32 metres, ZED codes: NaN unknown/occluded, +inf beyond range, -inf nearer than the minimum),
the rectified left camera's intrinsics (fx, fy, cx, cy in pixels) and ``baseline_m``.

Two backends behind one ``FrameSource`` interface (``take() -> Frame | None``, ``status()``, ``close()``), each
grabbing and processing on its own thread so the core only publishes the newest frame:

* ``sdk`` -- Stereolabs' ``pyzed.sl`` when the ZED SDK is installed (proprietary, CUDA; imported lazily, never a
  dependency; the PyPI package called ``pyzed`` is unrelated). HD720, depth in metres (``UNIT.METER``: the SDK's
  default is millimetres), ``--depth-mode`` (default PERFORMANCE); images and depth are copied out as the SDK
  gives them, NaN/+-inf codes included; intrinsics and baseline from the SDK's own rectified calibration; stamp
  = the SDK's image timestamp.
* ``uvc`` -- the camera as a plain UVC device through OpenCV (side-by-side 2560x720 for HD720), rectified from the
  factory calibration file (``--calib SN<serial>.conf``) and StereoSGBM depth (``drivers.zed_stereo``); stamp =
  the wall-clock time the frame was read.

``auto`` (default) uses ``sdk`` when ``pyzed.sl`` imports, else ``uvc``. A camera that cannot be opened fails at
start (exit 2, naming the device); no frame for 1 s makes the node ``degraded`` (nothing is published while so).
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from bus.core import Core, Inputs, Out
from bus.shell import node_main

from drivers import zed_stereo as Z
from units import NS

log = logging.getLogger(__name__)


@dataclass
class Frame:
    bgr: np.ndarray  # HxWx3 uint8
    depth: np.ndarray  # HxW float32 metres
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    wall_ns: int
    mono_ns: int


@dataclass(frozen=True)
class SourceStatus:
    opened: bool
    frames: int
    dropped: int  # frames replaced before the core took them
    errors: int
    last_mono_ns: int | None
    opened_mono_ns: int | None
    error: str = ""


class _ThreadedSource:
    """The latest-frame slot and the thread around a backend's ``_grab()`` (returns a Frame, or None)."""

    name = "source"

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = self.dropped = self.errors = 0
        self.last_mono_ns: int | None = None
        self.opened_mono_ns: int | None = None
        self.error = ""

    def start(self):
        self.opened_mono_ns = time.monotonic_ns()
        self._thread = threading.Thread(target=self._run, name=f"zed-{self.name}", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                f = self._grab()
            except Exception as e:  # a backend error must not kill the thread: count, report, retry
                self.errors += 1
                self.error = f"{type(e).__name__}: {e}"
                log.warning("zed %s: %s", self.name, self.error)
                self._stop.wait(0.2)
                continue
            if f is None:
                continue
            with self._lock:
                if self._latest is not None:
                    self.dropped += 1
                self._latest = f
            self.frames += 1
            self.last_mono_ns = f.mono_ns

    def _grab(self) -> Frame | None:
        raise NotImplementedError

    def take(self) -> Frame | None:
        with self._lock:
            f, self._latest = self._latest, None
        return f

    def status(self) -> SourceStatus:
        return SourceStatus(True, self.frames, self.dropped, self.errors, self.last_mono_ns, self.opened_mono_ns,
                            self.error)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
        self._release()

    def _release(self) -> None:
        pass


class UvcSource(_ThreadedSource):
    """OpenCV capture of the side-by-side stream, processed by ``zed_stereo.UvcProcessor``."""

    name = "uvc"

    def __init__(self, device: str, calib: Z.StereoCalibration, *, fps: float = 15.0, capture=None, **depth_kw):
        super().__init__()
        import cv2

        self.device = device
        self.proc = Z.UvcProcessor(calib, **depth_kw)
        w, h = calib.size
        if capture is None:
            if not device.isdigit() and not os.path.exists(device):
                raise FileNotFoundError(f"camera {device} not found (is the ZED plugged in? see drivers/README.md)")
            capture = cv2.VideoCapture(int(device) if device.isdigit() else device, cv2.CAP_V4L2)
            if not capture.isOpened():
                raise ValueError(f"cannot open camera {device} with OpenCV (V4L2)")
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, 2 * w)
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
            capture.set(cv2.CAP_PROP_FPS, fps)
        self.cap = capture
        self.shape_errors = 0

    def _grab(self) -> Frame | None:
        ok, frame = self.cap.read()
        wall, mono = time.time_ns(), time.monotonic_ns()
        if not ok or frame is None:
            self.errors += 1
            self.error = "the camera returned no frame"
            time.sleep(0.05)
            return None
        try:
            bgr, depth = self.proc.process(frame)
        except ValueError as e:
            self.shape_errors += 1
            self.error = str(e)
            time.sleep(0.05)
            return None
        i = self.proc.intrinsics
        return Frame(bgr, depth, i["fx"], i["fy"], i["cx"], i["cy"], i["baseline_m"], wall, mono)

    def _release(self) -> None:
        try:
            self.cap.release()
        except Exception:
            pass


def import_sdk():
    """``pyzed.sl`` or None (never installed by this project)."""
    try:
        import pyzed.sl as sl  # noqa: PLC0415

        return sl
    except Exception:  # ImportError, or the SDK's CUDA libraries missing at load time
        return None


class SdkSource(_ThreadedSource):
    """The ZED SDK: HD720, metric depth straight from ``retrieve_measure(DEPTH)``."""

    name = "sdk"

    def __init__(self, sl, *, serial: int | None = None, fps: int = 15, depth_mode: str = "PERFORMANCE",
                 min_m: float = Z.ZED_MIN_M, max_m: float = Z.ZED_MAX_M):
        super().__init__()
        self.sl = sl
        init = sl.InitParameters()
        init.camera_resolution = sl.RESOLUTION.HD720
        init.camera_fps = int(fps)
        init.coordinate_units = sl.UNIT.METER
        init.depth_mode = getattr(sl.DEPTH_MODE, depth_mode.upper())
        init.depth_minimum_distance = float(min_m)
        if hasattr(init, "depth_maximum_distance"):
            init.depth_maximum_distance = float(max_m)
        if serial is not None:
            init.set_from_serial_number(int(serial))
        cam = sl.Camera()
        err = cam.open(init)
        if err != sl.ERROR_CODE.SUCCESS:
            raise ValueError(f"cannot open the ZED with the SDK: {err}")
        self.cam = cam
        self.runtime = sl.RuntimeParameters()
        self.image, self.depth_mat = sl.Mat(), sl.Mat()
        info = cam.get_camera_information()
        conf = getattr(info, "camera_configuration", info)
        calib = conf.calibration_parameters
        left = calib.left_cam
        self.fx, self.fy, self.cx, self.cy = float(left.fx), float(left.fy), float(left.cx), float(left.cy)
        if hasattr(calib, "get_camera_baseline"):
            self.baseline_m = abs(float(calib.get_camera_baseline()))
        else:
            self.baseline_m = abs(float(calib.T[0]))
        res = getattr(conf, "resolution", None) or getattr(info, "camera_resolution", None)
        self.size = (int(res.width), int(res.height)) if res is not None else (1280, 720)

    def _grab(self) -> Frame | None:
        sl = self.sl
        err = self.cam.grab(self.runtime)
        if err != sl.ERROR_CODE.SUCCESS:
            self.errors += 1
            self.error = f"grab: {err}"
            time.sleep(0.02)
            return None
        mono = time.monotonic_ns()
        self.cam.retrieve_image(self.image, sl.VIEW.LEFT)
        self.cam.retrieve_measure(self.depth_mat, sl.MEASURE.DEPTH)
        stamp = self.cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds()
        img = self.image.get_data()  # BGRA uint8, a view into SDK memory: copy before the next grab
        bgr = np.ascontiguousarray(img[:, :, :3], dtype=np.uint8).copy()
        depth = np.array(self.depth_mat.get_data(), dtype=np.float32, copy=True)  # NaN/+-inf kept as given
        return Frame(bgr, depth, self.fx, self.fy, self.cx, self.cy, self.baseline_m, int(stamp) or time.time_ns(),
                     mono)

    def _release(self) -> None:
        try:
            self.cam.close()
        except Exception:
            pass


class ZedCore(Core):
    name = "camera"
    inputs: dict = {}
    outputs = ("camera.rgbd",)
    rate_hz = 10.0  # the key table's rate; the newest frame at each tick, each frame once

    def __init__(self, source, *, frame_id: str = "zed_left", silent_s: float = 1.0, publish_hz: float = 10.0):
        super().__init__()
        self.rate_hz = float(publish_hz)  # at most this rate: the newest frame at each tick
        self.source = source
        self.frame_id = frame_id
        self.silent_ns = int(silent_s * NS)
        self._degraded = False
        self.published = 0

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        st = self.source.status()
        ref = st.last_mono_ns if st.last_mono_ns is not None else st.opened_mono_ns
        silent = ref is not None and now_ns - ref > self.silent_ns
        self._degraded = silent
        self.counters.update({"frames": st.frames, "frames_dropped": st.dropped, "source_errors": st.errors})
        f = self.source.take()
        if silent and f is None:
            self.note = f"no frame from the camera for {(now_ns - ref) / NS:.1f} s" + (
                f" ({st.error})" if st.error else "")
            return []
        if f is None:
            return []
        self.published += 1
        h, w = f.depth.shape
        finite = float(np.isfinite(f.depth).mean())
        self.note = f"{self.source.name}: {w}x{h}, {self.published} frames, {finite:.0%} of depth finite"
        fields = {"width": int(w), "height": int(h), "fx": f.fx, "fy": f.fy, "cx": f.cx, "cy": f.cy,
                  "baseline_m": float(f.baseline_m), "frame_id": self.frame_id, "color_order": "bgr",
                  "depth_unit": "m"}
        return [Out("camera.rgbd", fields, {"rgb": f.bgr, "depth": f.depth}, stamp_ns=f.wall_ns)]

    def degraded(self) -> bool:
        return self._degraded


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("ZED")
    g.add_argument("--backend", choices=("auto", "sdk", "uvc"), default="auto",
                   help="ZED SDK (pyzed.sl) or UVC + OpenCV; auto: the SDK when installed")
    g.add_argument("--device", default="0", help="uvc: /dev/videoN or an OpenCV index (default 0)")
    g.add_argument("--calib", default=None, help="uvc: the camera's calibration file SN<serial>.conf (required)")
    g.add_argument("--serial", type=int, default=None, help="sdk: open the ZED with this serial number")
    g.add_argument("--fps", type=int, default=15, choices=(15, 30, 60), help="camera rate (default 15)")
    g.add_argument("--depth-mode", default="PERFORMANCE", help="sdk: DEPTH_MODE name (default PERFORMANCE)")
    g.add_argument("--depth-scale", type=float, default=0.5,
                   help="uvc: SGBM at this fraction of the resolution (default 0.5)")
    g.add_argument("--num-disparities", type=int, default=64,
                   help="uvc: SGBM disparities at that scale, a multiple of 16 (default 64 = 128 at full size)")
    g.add_argument("--block-size", type=int, default=5, help="uvc: SGBM block size (odd, default 5)")
    g.add_argument("--frame-id", default="zed_left", help="frame_id in the message (default zed_left)")
    g.add_argument("--publish-hz", type=float, default=10.0,
                   help="publish the newest frame at most this often (default 10, the key table's rate)")
    g.add_argument("--silent-s", type=float, default=1.0, help="no frame this long = degraded (default 1)")


def build(args: argparse.Namespace) -> ZedCore:
    sl = import_sdk() if args.backend in ("auto", "sdk") else None
    if args.backend == "sdk" and sl is None:
        raise ValueError("--backend sdk: pyzed.sl is not importable (install the ZED SDK and its Python API)")
    if sl is not None:
        source = SdkSource(sl, serial=args.serial, fps=args.fps, depth_mode=args.depth_mode)
    else:
        if not args.calib:
            raise ValueError("--backend uvc needs --calib SN<serial>.conf (the ZED's factory calibration file)")
        calib = Z.load_conf(args.calib, "HD")
        source = UvcSource(args.device, calib, fps=args.fps, scale=args.depth_scale,
                           num_disparities=args.num_disparities, block_size=args.block_size)
    source.start()
    log.info("ZED via %s", source.name)
    return ZedCore(source, frame_id=args.frame_id, silent_s=args.silent_s, publish_hz=args.publish_hz)


def main(argv: list[str] | None = None) -> int:
    return node_main("camera", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
