"""ZED bridge: the calibration file, rectification, StereoSGBM depth of synthetic stereo pairs with known
distance, the ZED depth codes, the UVC source and the core's RGBD message, and the SDK path against a stand-in
``pyzed.sl`` (the real SDK is proprietary and needs CUDA: never installed here)."""

from __future__ import annotations

import sys
import time
import types

import cv2
import numpy as np
import pytest

from bus.core import CoreRunner
from bus.lockstep import decoded

from drivers import zed_stereo as Z
from drivers.zed import SdkSource, UvcSource, ZedCore

CONF = """\
[LEFT_CAM_2K]
cx=1114.58
cy=622.113
fx=1399.43
fy=1399.43
k1=-0.171
k2=0.0245
k3=0
p1=0
p2=0

[LEFT_CAM_FHD]
cx=978.58
cy=541.113
fx=1399.43
fy=1399.43
k1=-0.171
k2=0.0245

[LEFT_CAM_HD]
cx=652,29
cy=362.0565
fx=699.715
fy=699.715
k1=-0.1705
k2=0.0244
k3=0.0001
p1=0.0002
p2=-0.0003

[LEFT_CAM_VGA]
cx=336.145
cy=188.528
fx=349.857
fy=349.857
k1=-0.1705
k2=0.0244

[RIGHT_CAM_HD]
cx=641.93
cy=355.1755
fx=700.39
fy=700.39
k1=-0.1727
k2=0.0262
k3=0
p1=0
p2=0

[RIGHT_CAM_VGA]
cx=330.965
cy=185.088
fx=350.195
fy=350.195
k1=-0.1727
k2=0.0262

[STEREO]
Baseline=119.953
TY=0.0372
TZ=-0.1288
CV_2K=0.0065
CV_FHD=0.0065
CV_HD=0.0065
CV_VGA=0.0065
RX_2K=0.0013
RX_FHD=0.0013
RX_HD=0.0013
RX_VGA=0.0013
RZ_2K=-0.0009
RZ_FHD=-0.0009
RZ_HD=-0.0009
RZ_VGA=-0.0009

[MISC]
Sensor_ID=1
"""


def test_calibration_file_parsing(tmp_path):
    c = Z.parse_conf(CONF, "HD")
    assert c.size == (1280, 720) and c.resolution == "HD"
    assert c.left.fx == pytest.approx(699.715) and c.left.cx == pytest.approx(652.29)  # a decimal comma too
    assert c.left.dist == pytest.approx((-0.1705, 0.0244, 0.0002, -0.0003, 0.0001))  # k1 k2 p1 p2 k3
    assert c.right.cy == pytest.approx(355.1755)
    assert c.baseline_m == pytest.approx(0.119953) and c.t_m == pytest.approx((0.119953, 0.0372e-3, -0.1288e-3))
    assert c.rvec == pytest.approx((0.0013, 0.0065, -0.0009))
    v = Z.parse_conf(CONF.lower(), "vga")  # section and key names are case-insensitive
    assert v.size == (672, 376) and v.left.fx == pytest.approx(349.857) and v.left.dist[2:] == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="RIGHT_CAM_FHD"):
        Z.parse_conf(CONF, "FHD")
    with pytest.raises(ValueError, match="Baseline"):
        Z.parse_conf(CONF.replace("Baseline=119.953", ""), "HD")
    p = tmp_path / "SN12345.conf"
    p.write_text(CONF)
    assert Z.load_conf(p) == c
    with pytest.raises(FileNotFoundError, match="SN99.conf"):
        Z.load_conf(tmp_path / "SN99.conf")
    assert Z.parse_conf(Z.write_conf(c), "HD") == c


def test_rectified_intrinsics_from_the_calibration():
    r = Z.Rectifier(Z.parse_conf(CONF, "HD"))
    # Zero disparity at infinity: both rectified cameras share cx; the focal length stays near the originals.
    assert r.P1[0, 2] == pytest.approx(r.P2[0, 2]) and r.P1[1, 2] == pytest.approx(r.P2[1, 2])
    assert 600 < r.fx < 800 and r.fx == r.fy
    assert r.baseline_m == pytest.approx(0.119953, rel=1e-3)
    assert r.P2[0, 3] < 0  # OpenCV's sign for a right camera on the +x side


def test_depth_codes_like_the_zed():
    disp = np.array([[0.0, -1.0, np.nan, 84.0], [1.0, 2.0, 84.0 / 0.19, 84.0 / 39.0]], dtype=np.float32)
    d = Z.disparity_to_depth(disp, fx=700.0, baseline_m=0.12)
    assert np.isnan(d[0, :3]).all() and d[0, 3] == pytest.approx(1.0)
    assert d[1, 0] == np.inf and d[1, 1] == np.inf  # 84 m and 42 m: beyond range
    assert d[1, 2] == -np.inf  # 0.19 m: nearer than the minimum
    assert d[1, 3] == pytest.approx(39.0) and d.dtype == np.float32


def _ideal_calib(res="HD", f=700.0, b_m=0.12) -> Z.StereoCalibration:
    w, h = Z.RESOLUTIONS[res]
    cam = Z.CamIntrinsics(f, f, w / 2, h / 2, (0.0, 0.0, 0.0, 0.0, 0.0))
    return Z.StereoCalibration(res, (w, h), cam, cam, b_m, (b_m, 0.0, 0.0), (0.0, 0.0, 0.0))


def _texture(h, w, seed=0):
    rng = np.random.default_rng(seed)
    t = rng.integers(0, 256, (h // 3 + 1, w // 3 + 1), dtype=np.uint8)
    t = cv2.resize(t, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.cvtColor(t, cv2.COLOR_GRAY2BGR)


def _pair_from_depth(left: np.ndarray, f: float, b: float, z_of_row) -> np.ndarray:
    """The right image of a fronto-parallel scene whose depth depends on the row: right(x) = left(x + d)."""
    h, w = left.shape[:2]
    d = np.array([f * b / z_of_row(y) for y in range(h)], dtype=np.float32)
    mx = (np.arange(w, dtype=np.float32)[None, :] + d[:, None]).astype(np.float32)
    my = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(left, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("scale, ndisp, tol, med_tol", [(0.5, 64, 0.05, 0.02), (1.0, 128, 0.02, 0.01)])
def test_synthetic_planes_at_known_distances(scale, ndisp, tol, med_tol):
    """Two textured planes, 2.3 m (top half) and 4.1 m (bottom half), at fractional disparities. Stated error: at
    full resolution >= 95 % of the pixels right of the matcher's blind left border within 2 % and the median within
    1 %; at half resolution (the default, ~4x faster) within 5 % and 2 %. SGBM resolves 1/16 px, so the relative
    error grows as (1/16 px / scale) / disparity: ~Z^2 / (fx * B) * 0.06 px / scale."""
    c = _ideal_calib()
    w, h = c.size
    left = _texture(h, w)
    z = lambda y: 2.3 if y < h // 2 else 4.1  # noqa: E731
    right = _pair_from_depth(left, 700.0, 0.12, z)
    proc = Z.UvcProcessor(c, scale=scale, num_disparities=ndisp)
    bgr, depth = proc.process(np.concatenate([left, right], axis=1))
    assert bgr.shape == (h, w, 3) and depth.shape == (h, w) and depth.dtype == np.float32
    border = 140
    for rows, zt in ((slice(20, h // 2 - 20), 2.3), (slice(h // 2 + 20, h - 20), 4.1)):
        region = depth[rows, border:]
        good = np.isfinite(region) & (np.abs(region - zt) <= tol * zt)
        assert good.mean() >= 0.95, (zt, good.mean())
        assert np.nanmedian(np.where(np.isfinite(region), region, np.nan)) == pytest.approx(zt, rel=med_tol)
    assert np.isnan(depth[:, :20]).all()  # the left border has no match: NaN, as the ZED marks it


def test_rectification_of_distorted_rotated_cameras():
    """Raw images made from an ideal rectified pair through the inverse of the calibration's maps come back
    rectified: depth of a 3 m plane within 3 % on >= 85 % of the pixels, median within 2.5 % (VGA: 13.4 px of
    disparity, where SGBM's sub-pixel step and its pull towards whole pixels are worth ~1.5 %)."""
    c = Z.parse_conf(CONF, "VGA")
    r = Z.Rectifier(c)
    w, h = c.size
    z = 3.0
    rect_left = _texture(h, w, seed=3)
    rect_right = _pair_from_depth(rect_left, r.fx, r.baseline_m, lambda y: z)

    def raw_from_rect(rect, cam, R, P):
        # For every raw pixel, where it lands in the rectified image; sample the rectified image there.
        uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)), -1).reshape(-1, 1, 2)
        dst = cv2.undistortPoints(uv, cam.matrix(), np.array(cam.dist), R=R, P=P,
                                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6))
        m = dst.reshape(h, w, 2)
        return cv2.remap(rect, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    R_, _ = cv2.Rodrigues(np.array(c.rvec).reshape(3, 1))
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(c.left.matrix(), np.array(c.left.dist), c.right.matrix(),
                                                np.array(c.right.dist), (w, h), R_, -np.array(c.t_m).reshape(3, 1),
                                                flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=(w, h))
    raw_l = raw_from_rect(rect_left, c.left, R1, P1)
    raw_r = raw_from_rect(rect_right, c.right, R2, P2)
    assert not np.array_equal(raw_l, rect_left)  # the distortion is real
    proc = Z.UvcProcessor(c, scale=1.0, num_disparities=64)
    bgr, depth = proc.process(np.concatenate([raw_l, raw_r], axis=1))
    region = depth[30:h - 30, 90:w - 30]
    good = np.isfinite(region) & (np.abs(region - z) <= 0.03 * z)
    assert good.mean() >= 0.85, good.mean()
    assert np.nanmedian(np.where(np.isfinite(region), region, np.nan)) == pytest.approx(z, rel=0.025)


class _FakeCapture:
    def __init__(self, frame):
        self.frame = frame
        self.reads = 0

    def read(self):
        time.sleep(0.02)
        self.reads += 1
        return True, self.frame.copy()

    def release(self):
        pass


def test_uvc_source_and_core_publish_an_rgbd_message():
    c = _ideal_calib("VGA", f=350.0)
    w, h = c.size
    left = _texture(h, w, seed=1)
    right = _pair_from_depth(left, 350.0, 0.12, lambda y: 2.0)
    src = UvcSource("fake", c, capture=_FakeCapture(np.concatenate([left, right], axis=1)), scale=1.0,
                    num_disparities=32).start()
    core = ZedCore(src, publish_hz=10)
    runner = CoreRunner(core, start_ns=time.monotonic_ns())
    try:
        msgs = []
        t_end = time.monotonic() + 5
        while len(msgs) < 3 and time.monotonic() < t_end:
            msgs += [decoded(e) for e in runner.step(time.monotonic_ns(), time.time_ns())]
            time.sleep(0.03)
    finally:
        src.close()
    assert len(msgs) >= 3
    m = msgs[-1]
    assert m.type == "RGBD" and m.valid and m["width"] == w and m["height"] == h
    assert m["color_order"] == "bgr" and m["depth_unit"] == "m" and m["frame_id"] == "zed_left"
    assert m["fx"] == pytest.approx(350.0, rel=1e-4) and m["cx"] == pytest.approx(w / 2, abs=0.5)
    assert m["baseline_m"] == pytest.approx(0.12)
    assert m["rgb"].shape == (h, w, 3) and m["rgb"].dtype == np.uint8 and np.array_equal(m["rgb"], left)
    d = m["depth"][20:-20, 80:]
    assert np.nanmedian(np.where(np.isfinite(d), d, np.nan)) == pytest.approx(2.0, rel=0.01)
    assert not core.degraded() and core.counters["frames"] >= 3


def test_core_degraded_when_the_camera_stops():
    class Silent:
        name = "stub"

        def status(self):
            from drivers.zed import SourceStatus

            return SourceStatus(True, 0, 0, 2, None, 0, "the camera returned no frame")

        def take(self):
            return None

    core = ZedCore(Silent())
    runner = CoreRunner(core, start_ns=0)
    assert runner.step(2_000_000_000) == [] and core.degraded() and "no frame" in core.note


def _fake_sl(h=12, w=16):
    """A stand-in for the parts of pyzed.sl the SDK source uses (shapes and names as in SDK 4.x)."""
    sl = types.SimpleNamespace()
    sl.RESOLUTION = types.SimpleNamespace(HD720="HD720")
    sl.UNIT = types.SimpleNamespace(METER="METER")
    sl.DEPTH_MODE = types.SimpleNamespace(PERFORMANCE="PERFORMANCE", NEURAL="NEURAL")
    sl.ERROR_CODE = types.SimpleNamespace(SUCCESS="SUCCESS")
    sl.VIEW = types.SimpleNamespace(LEFT="LEFT")
    sl.MEASURE = types.SimpleNamespace(DEPTH="DEPTH")
    sl.TIME_REFERENCE = types.SimpleNamespace(IMAGE="IMAGE")

    class InitParameters:
        def set_from_serial_number(self, s):
            self.serial = s

    class Mat:
        def __init__(self):
            self.data = None

        def get_data(self):
            return self.data

    class Camera:
        opened_with = None

        def open(self, init):
            Camera.opened_with = init
            return "SUCCESS"

        def get_camera_information(self):
            left = types.SimpleNamespace(fx=351.0, fy=352.0, cx=8.5, cy=6.25)
            calib = types.SimpleNamespace(left_cam=left, get_camera_baseline=lambda: 0.12)
            conf = types.SimpleNamespace(calibration_parameters=calib,
                                         resolution=types.SimpleNamespace(width=w, height=h))
            return types.SimpleNamespace(camera_configuration=conf)

        def grab(self, rt):
            time.sleep(0.01)
            return "SUCCESS"

        def retrieve_image(self, mat, view):
            img = np.zeros((h, w, 4), np.uint8)
            img[..., 0], img[..., 1], img[..., 2], img[..., 3] = 10, 20, 30, 255
            mat.data = img

        def retrieve_measure(self, mat, what):
            d = np.full((h, w), 2.5, np.float32)
            d[0, 0], d[0, 1], d[0, 2] = np.nan, np.inf, -np.inf
            mat.data = d

        def get_timestamp(self, ref):
            return types.SimpleNamespace(get_nanoseconds=lambda: 1_700_000_000_123_456_789)

        def close(self):
            pass

    sl.InitParameters, sl.Mat, sl.Camera = InitParameters, Mat, Camera
    sl.RuntimeParameters = lambda: object()
    return sl


def test_sdk_source_keeps_the_sdk_depth_codes_and_intrinsics():
    sl = _fake_sl()
    src = SdkSource(sl, serial=12345).start()
    core = ZedCore(src)
    runner = CoreRunner(core, start_ns=time.monotonic_ns())
    try:
        t_end = time.monotonic() + 3
        msgs = []
        while not msgs and time.monotonic() < t_end:
            msgs = [decoded(e) for e in runner.step(time.monotonic_ns(), time.time_ns())]
            time.sleep(0.02)
    finally:
        src.close()
    init = sl.Camera.opened_with
    assert init.coordinate_units == "METER" and init.camera_resolution == "HD720" and init.serial == 12345
    [m] = msgs
    assert m.stamp_ns == 1_700_000_000_123_456_789
    assert (m["fx"], m["fy"], m["cx"], m["cy"], m["baseline_m"]) == (351.0, 352.0, 8.5, 6.25, 0.12)
    assert m["rgb"].shape == (12, 16, 3) and tuple(m["rgb"][3, 3]) == (10, 20, 30)  # BGRA -> BGR
    d = m["depth"]
    assert np.isnan(d[0, 0]) and d[0, 1] == np.inf and d[0, 2] == -np.inf and d[5, 5] == 2.5


def test_uvc_without_calibration_or_camera_exits_2(children, tmp_path):
    c = children([sys.executable, "-m", "drivers.zed", "--backend", "uvc"])
    assert c.popen.wait(30) == 2
    c.wait_for(r"cannot start: --backend uvc needs --calib")
    p = tmp_path / "SN1.conf"
    p.write_text(CONF)
    c = children([sys.executable, "-m", "drivers.zed", "--backend", "uvc", "--calib", str(p),
                  "--device", "/dev/video-nope"])
    assert c.popen.wait(30) == 2
    c.wait_for(r"cannot start: camera /dev/video-nope not found")
