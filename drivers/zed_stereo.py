"""ZED without its SDK: the camera's calibration file, rectification and StereoSGBM depth, as pure functions.

A ZED is a UVC camera that delivers both images side by side (HD720: 2560x720, left image on the left). Its factory
calibration is an INI file named after the serial number (``SN12345.conf``, from the SDK's settings folder or
``calib.stereolabs.com``) with one section per camera and resolution and a ``[STEREO]`` section::

    [LEFT_CAM_HD]   fx fy cx cy k1 k2 p1 p2 k3        (pixels; Brown-Conrady distortion)
    [RIGHT_CAM_HD]  the same for the right camera
    [STEREO]        Baseline (mm), TY, TZ (mm; TY_HD/TZ_HD where given per resolution),
                    RX_HD, CV_HD, RZ_HD (rad: the right camera's rotation as a rotation vector (x, y, z))

Rectification follows Stereolabs' OpenCV sample (``zed-opencv-native``): R = Rodrigues(RX, CV, RZ) and
``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` and alpha 0, then ``initUndistortRectifyMap``. The sample passes
T = (Baseline, TY, TZ); we pass T = -(Baseline, TY, TZ) in metres, OpenCV's convention for a right camera that sits
on the +x side (x_right = R x_left + T). The rectifying rotations are the same either way (OpenCV aligns the new x
axis with +-T); only the sign of P2's translation differs, and depth uses |baseline|.

Depth: StereoSGBM on the rectified pair (optionally at a reduced scale for speed, disparities scaled back), then
``depth = fx * baseline / disparity`` with the ZED SDK's codes: NaN where there is no valid disparity (occlusion,
no texture, the left border), +inf beyond ``max_m`` (40 m), -inf nearer than ``min_m`` (0.2 m). Note that
SGBM cannot see nearer than ``fx * baseline / max_disparity`` (about 0.66 m at HD720 with 128 disparities): nearer
surfaces come out NaN (or wrong), not -inf.
"""

from __future__ import annotations

import configparser
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

RESOLUTIONS = {"2K": (2208, 1242), "FHD": (1920, 1080), "HD": (1280, 720), "VGA": (672, 376)}
ZED_MIN_M = 0.2
ZED_MAX_M = 40.0


@dataclass(frozen=True)
class CamIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float]  # k1 k2 p1 p2 k3 (OpenCV order)

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class StereoCalibration:
    resolution: str
    size: tuple[int, int]  # (width, height) of one image
    left: CamIntrinsics
    right: CamIntrinsics
    baseline_m: float
    t_m: tuple[float, float, float]  # (Baseline, TY, TZ) in metres: the right camera's position, left frame
    rvec: tuple[float, float, float]  # (RX, CV, RZ)


def parse_conf(text: str, resolution: str = "HD") -> StereoCalibration:
    """A ZED calibration file's text into one resolution's calibration; ValueError names what is missing."""
    res = resolution.upper()
    if res not in RESOLUTIONS:
        raise ValueError(f"unknown ZED resolution {resolution!r} ({', '.join(RESOLUTIONS)})")
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str.lower  # keys are case-insensitive in the SDK's reader
    try:
        cp.read_string(text)
    except configparser.Error as e:
        raise ValueError(f"ZED calibration file is not valid INI: {e}") from None
    sections = {s.upper(): cp[s] for s in cp.sections()}

    def section(name: str):
        if name not in sections:
            raise ValueError(f"ZED calibration file has no [{name}] section")
        return sections[name]

    def num(sec, key: str, default: float | None = None) -> float:
        s = section(sec)
        if key.lower() not in s:
            if default is None:
                raise ValueError(f"ZED calibration file: [{sec}] has no {key}")
            return default
        try:
            return float(s[key.lower()].replace(",", "."))
        except ValueError:
            raise ValueError(f"ZED calibration file: [{sec}] {key} = {s[key.lower()]!r} is not a number") from None

    def cam(which: str) -> CamIntrinsics:
        sec = f"{which}_CAM_{res}"
        return CamIntrinsics(num(sec, "fx"), num(sec, "fy"), num(sec, "cx"), num(sec, "cy"),
                             tuple(num(sec, k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")))

    left, right = cam("LEFT"), cam("RIGHT")
    b_mm = num("STEREO", "Baseline")
    ty = num("STEREO", f"TY_{res}", num("STEREO", "TY", 0.0))
    tz = num("STEREO", f"TZ_{res}", num("STEREO", "TZ", 0.0))
    rvec = (num("STEREO", f"RX_{res}", 0.0), num("STEREO", f"CV_{res}", 0.0), num("STEREO", f"RZ_{res}", 0.0))
    if b_mm <= 0 or left.fx <= 0 or right.fx <= 0:
        raise ValueError("ZED calibration file: baseline and focal lengths must be > 0")
    return StereoCalibration(res, RESOLUTIONS[res], left, right, b_mm / 1000.0,
                             (b_mm / 1000.0, ty / 1000.0, tz / 1000.0), rvec)


def load_conf(path: str | Path, resolution: str = "HD") -> StereoCalibration:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"ZED calibration file {p} not found (SN<serial>.conf from the SDK's settings "
                                f"folder or http://calib.stereolabs.com/?SN=<serial>)")
    return parse_conf(p.read_text(errors="replace"), resolution)


def write_conf(calib: StereoCalibration) -> str:
    """The INI text of a calibration (tests, and a template for a hand-made calibration)."""
    r = calib.resolution
    out = []
    for which, c in (("LEFT", calib.left), ("RIGHT", calib.right)):
        out.append(f"[{which}_CAM_{r}]")
        out += [f"cx={c.cx}", f"cy={c.cy}", f"fx={c.fx}", f"fy={c.fy}"]
        out += [f"{k}={v}" for k, v in zip(("k1", "k2", "p1", "p2", "k3"), c.dist)]
        out.append("")
    b, ty, tz = (v * 1000.0 for v in calib.t_m)
    out += ["[STEREO]", f"Baseline={b}", f"TY={ty}", f"TZ={tz}", f"CV_{r}={calib.rvec[1]}",
            f"RX_{r}={calib.rvec[0]}", f"RZ_{r}={calib.rvec[2]}", ""]
    return "\n".join(out)


class Rectifier:
    """Maps for both images and the rectified left camera's intrinsics."""

    def __init__(self, calib: StereoCalibration):
        import cv2

        self.calib = calib
        w, h = calib.size
        R, _ = cv2.Rodrigues(np.array(calib.rvec, dtype=np.float64).reshape(3, 1))
        T = -np.array(calib.t_m, dtype=np.float64).reshape(3, 1)
        kl, dl = calib.left.matrix(), np.array(calib.left.dist, dtype=np.float64)
        kr, dr = calib.right.matrix(), np.array(calib.right.dist, dtype=np.float64)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(kl, dl, kr, dr, (w, h), R, T, flags=cv2.CALIB_ZERO_DISPARITY,
                                                    alpha=0, newImageSize=(w, h))
        self.P1, self.P2, self.Q = P1, P2, Q
        self.map_l = cv2.initUndistortRectifyMap(kl, dl, R1, P1, (w, h), cv2.CV_16SC2)
        self.map_r = cv2.initUndistortRectifyMap(kr, dr, R2, P2, (w, h), cv2.CV_16SC2)
        self.fx, self.fy = float(P1[0, 0]), float(P1[1, 1])
        self.cx, self.cy = float(P1[0, 2]), float(P1[1, 2])
        # |P2[0,3]| = fx' * baseline after rectification
        self.baseline_m = abs(float(P2[0, 3])) / self.fx if self.fx else calib.baseline_m
        self.size = (w, h)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        lr = cv2.remap(left, *self.map_l, cv2.INTER_LINEAR)
        rr = cv2.remap(right, *self.map_r, cv2.INTER_LINEAR)
        return lr, rr


def split_side_by_side(frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h, w = frame.shape[:2]
    if w % 2:
        raise ValueError(f"a side-by-side frame has an even width, got {w}")
    return frame[:, : w // 2], frame[:, w // 2:]


def disparity_to_depth(disp: np.ndarray, fx: float, baseline_m: float, min_m: float = ZED_MIN_M,
                       max_m: float = ZED_MAX_M) -> np.ndarray:
    """Depth (float32 m) with the ZED codes: NaN no valid disparity, +inf beyond max_m, -inf nearer than min_m."""
    d = np.asarray(disp, dtype=np.float32)
    depth = np.full(d.shape, np.nan, dtype=np.float32)
    ok = np.isfinite(d) & (d > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth[ok] = np.float32(fx * abs(baseline_m)) / d[ok]
    depth[ok & (depth > max_m)] = np.inf
    depth[ok & (depth < min_m)] = -np.inf
    return depth


class StereoDepth:
    """StereoSGBM on a rectified pair. ``scale`` < 1 computes at reduced resolution (much faster on a CPU) and
    scales the disparities back; ``num_disparities`` is counted at that reduced scale."""

    def __init__(self, fx: float, baseline_m: float, *, num_disparities: int = 64, block_size: int = 5,
                 scale: float = 0.5, min_m: float = ZED_MIN_M, max_m: float = ZED_MAX_M, uniqueness: int = 10,
                 speckle_window: int = 100, speckle_range: int = 2):
        import cv2

        if num_disparities <= 0 or num_disparities % 16:
            raise ValueError(f"num_disparities {num_disparities}: a positive multiple of 16")
        if block_size < 1 or block_size % 2 == 0:
            raise ValueError(f"block_size {block_size}: odd and >= 1")
        if not 0.1 <= scale <= 1.0:
            raise ValueError(f"scale {scale}: between 0.1 and 1")
        self.fx, self.baseline_m, self.scale = fx, baseline_m, scale
        self.min_m, self.max_m = min_m, max_m
        self.num_disparities = num_disparities
        ch = 1
        self.sgbm = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
            P1=8 * ch * block_size ** 2, P2=32 * ch * block_size ** 2, disp12MaxDiff=1,
            uniquenessRatio=uniqueness, speckleWindowSize=speckle_window, speckleRange=speckle_range,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    @property
    def nearest_m(self) -> float:
        """The nearest depth this matcher can see (its largest disparity)."""
        return self.fx * self.baseline_m / (self.num_disparities / self.scale)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Full-resolution disparity in pixels (float32), NaN where invalid."""
        import cv2

        gl = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY) if left.ndim == 3 else left
        gr = cv2.cvtColor(right, cv2.COLOR_BGR2GRAY) if right.ndim == 3 else right
        h, w = gl.shape
        if self.scale != 1.0:
            sw, sh = int(round(w * self.scale)), int(round(h * self.scale))
            gl = cv2.resize(gl, (sw, sh), interpolation=cv2.INTER_AREA)
            gr = cv2.resize(gr, (sw, sh), interpolation=cv2.INTER_AREA)
        raw = self.sgbm.compute(gl, gr)  # int16, disparity * 16, < 0 invalid
        d = raw.astype(np.float32) / 16.0
        d[raw <= 0] = np.nan
        if self.scale != 1.0:
            d = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST) / np.float32(self.scale)
        return d

    def depth(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        return disparity_to_depth(self.disparity(left, right), self.fx, self.baseline_m, self.min_m, self.max_m)


class UvcProcessor:
    """One side-by-side frame -> (rectified left BGR, depth) and the intrinsics to publish."""

    def __init__(self, calib: StereoCalibration, **depth_kw):
        self.calib = calib
        self.rect = Rectifier(calib)
        self.stereo = StereoDepth(self.rect.fx, self.rect.baseline_m, **depth_kw)

    @property
    def intrinsics(self) -> dict:
        r = self.rect
        return {"fx": r.fx, "fy": r.fy, "cx": r.cx, "cy": r.cy, "baseline_m": r.baseline_m}

    def process(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.calib.size
        if frame.shape[0] != h or frame.shape[1] != 2 * w:
            raise ValueError(f"side-by-side frame {frame.shape[1]}x{frame.shape[0]}, expected {2 * w}x{h} for "
                             f"{self.calib.resolution}")
        if frame.ndim == 2 or frame.shape[2] == 1:
            raise ValueError("expected a colour frame")
        left, right = split_side_by_side(frame[:, :, :3])
        lr, rr = self.rect.rectify(left, right)
        return np.ascontiguousarray(lr), self.stereo.depth(lr, rr)


def fov_deg(fx: float, width: int) -> float:
    return math.degrees(2 * math.atan(width / (2 * fx)))
