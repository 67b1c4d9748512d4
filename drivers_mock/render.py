"""The mock ZED camera's picture: colour (BGR), metric depth and ground-truth classes from a pose in a scene.

How a frame is made (all numpy/OpenCV on one core, ~18-20 ms at 1280x720 on the Xeon, see ``bench/render.py``
and its README):

* **ground**: each pixel below the horizon sees the ground plane at depth Z = h * fy / (v - cy), which is a
  perspective warp of the ground grids: one ``warpPerspective`` for the classes (nearest) and one for the baked
  colour (linear; a 4x smaller copy for the far rows, against aliasing), plus a fine detail texture near the
  camera so that asphalt and grass have grain at close range;
* **sky**: a cloud panorama, sliced by the camera's bearing;
* **objects**: column ray casting (``drivers_mock.raycast``) gives a map of visible pieces; depth and class
  come from per-piece tables, colour from the texture atlas with ``cv2.remap`` (at half resolution, upsampled),
  shaded per face by the sun. Only the pixels that see a piece are textured, and only the rows that hold pieces
  are enlarged and merged into the frame;
* **camera**: exposure, white balance, contrast, vignetting and sensor noise of the lighting condition;
* **depth camera**: depth along the optical axis with ZED conventions: disparity noise (error grows with Z^2),
  NaN where the right camera cannot see what the left one sees (left of near objects, and the left image
  border), scattered NaN drop-outs, +inf beyond ``max_depth_m`` (and for the sky), -inf nearer than
  ``min_depth_m``.

Noise comes from banks made once per renderer and sliced at random offsets per frame, so a frame costs no random
number generation beyond a few offsets; frames are deterministic in (scene, pose, renderer seed, frame index).

The fixed images (sky panorama, noise banks, texture atlas, detail texture: ~1-1.5 s to make on a loaded small CPU,
most of a restarted mock camera's start) are cached under ``<cache dir>/render/`` in one ``.npz`` per (renderer
seed, lighting, camera), keyed also by the source of the modules that make them, written atomically; a file that
does not load, or holds other shapes, is made again.
"""

from __future__ import annotations

import hashlib
import io
import math
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from drivers_mock import classes as C
from drivers_mock import materials as MAT
from drivers_mock.lighting import Lighting
from drivers_mock.lighting import lighting as lighting_of
from drivers_mock.primitives import Primitives, compile_objects
from drivers_mock.raycast import View, paint, visible_pieces
from drivers_mock.scene import Scene
from atomic_file import write_bytes_atomic
from drivers_mock.world import default_cache_dir
from vehicle.whill import CAMERA_FORWARD_M, CAMERA_HEIGHT_M


@dataclass(frozen=True)
class CameraModel:
    """A ZED in HD720 mode, mounted looking forward, level, on the vehicle."""

    width: int = 1280
    height: int = 720
    fx: float = 700.0
    fy: float = 700.0
    cx: float = 640.0
    cy: float = 360.0
    mount_forward_m: float = CAMERA_FORWARD_M  # ahead of the vehicle's reference point (the drive axle)
    mount_left_m: float = 0.0
    mount_height_m: float = CAMERA_HEIGHT_M
    baseline_m: float = 0.12
    min_depth_m: float = 0.2
    max_depth_m: float = 40.0
    frame_id: str = "zed_left"

    def position(self, x: float, y: float, yaw: float) -> tuple[float, float]:
        ca, sa = math.cos(yaw), math.sin(yaw)
        return (x + self.mount_forward_m * ca - self.mount_left_m * sa,
                y + self.mount_forward_m * sa + self.mount_left_m * ca)


ZED_HD720 = CameraModel()


@dataclass(frozen=True)
class RenderOptions:
    sensor_noise: bool = True  # colour noise and depth noise
    depth_artifacts: bool = True  # stereo occlusion NaN and drop-outs
    object_range_m: float = 150.0  # objects farther than this are not drawn


@dataclass
class Frame:
    bgr: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, ZED invalid codes
    labels: np.ndarray  # (H, W) uint8 class ids


FAR_SPLIT_M = 12.0  # ground beyond this is sampled from the 4x smaller colour grid
DETAIL_M = 7.0  # the detail texture shows on ground nearer than this, fading out over the last 2 m
DETAIL_TEXEL_M = 0.01
DETAIL_SIZE = 512
HAZE_M = 350.0
PAD = 48  # noise banks are this much larger than a frame, for random offsets


@lru_cache(maxsize=1)
def _atlas() -> np.ndarray:
    return MAT.build_atlas()


DETAIL_TILES = 5  # the texture is stored tiled 5 x 5 so that every ground point within DETAIL_M of a camera in the
#                   middle tile has its coordinates inside it (warps of in-bounds coordinates take the fast path)


@lru_cache(maxsize=1)
def _detail() -> np.ndarray:
    """A tileable grain texture (uint8, mean 128): random spectrum with a 1/f falloff, so periodic by build;
    returned tiled ``DETAIL_TILES`` times in each direction."""
    rng = np.random.default_rng(0xD37A)
    n = DETAIL_SIZE
    fy = np.fft.fftfreq(n)[:, None]
    fx = np.fft.rfftfreq(n)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    spec = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f ** 0.9
    spec[0, 0] = 0
    img = np.fft.irfft2(spec, s=(n, n))
    img = img / img.std()
    tile = np.clip(128 + 22 * img, 0, 255).astype(np.uint8)
    return np.tile(tile, (DETAIL_TILES, DETAIL_TILES))


def _periodic_noise(rng: np.random.Generator, h: int, w: int, size_y: float, size_x: float,
                    down: int = 4) -> np.ndarray:
    """Smooth noise that wraps around horizontally (a filtered random spectrum), about unit variance. It is made
    ``down`` times smaller and enlarged (with a wrapped margin, so the seam stays invisible): it is smooth anyway."""
    hs, ws = -(-h // down), w // down
    fy = np.fft.fftfreq(hs)[:, None] * size_y / down
    fx = np.fft.rfftfreq(ws)[None, :] * size_x / down
    spec = (rng.standard_normal((hs, ws // 2 + 1)) + 1j * rng.standard_normal((hs, ws // 2 + 1))) * \
        np.exp(-(fx ** 2 + fy ** 2)) / (0.05 + np.hypot(fx, fy))
    spec[0, 0] = 0
    n = np.fft.irfft2(spec, s=(hs, ws)).astype(np.float32)
    n = np.pad(n, ((0, 0), (2, 2)), mode="wrap")
    big = cv2.resize(n, ((ws + 4) * down, hs * down), interpolation=cv2.INTER_CUBIC)[:h, 2 * down:2 * down + w]
    if big.shape[1] < w:  # w not a multiple of down: wrap the last few columns around
        big = np.concatenate([big, big[:, : w - big.shape[1]]], axis=1)
    return big / big.std()


def _fixed_path(cache_dir, seed: int, light: Lighting, camera: CameraModel) -> Path:
    """The cache file of a renderer's fixed images: keyed by its inputs and by the code that makes them."""
    h = hashlib.sha256(repr((int(seed), light, camera)).encode())
    for module in (__file__, MAT.__file__):
        h.update(Path(module).read_bytes())
    return Path(cache_dir or default_cache_dir()) / "render" / f"fixed-{h.hexdigest()[:32]}.npz"


def _load_fixed(path: Path, shapes: dict) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in shapes}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # cut short or not ours: make it again
        return None
    for k, (shape, dtype) in shapes.items():
        if out[k].dtype != dtype or (shape is not None and out[k].shape != shape):
            return None
    return out


def _save_fixed(path: Path, images: dict[str, np.ndarray]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez(buf, **images)
        write_bytes_atomic(path, buf.getvalue())
    except OSError:
        pass  # a read-only cache only costs the next start its speed


class Renderer:
    def __init__(self, scene: Scene, light: Lighting | str = "noon", camera: CameraModel = ZED_HD720,
                 options: RenderOptions = RenderOptions(), seed: int = 0):
        self.scene = scene
        self.light = lighting_of(light) if isinstance(light, str) else light
        self.cam = camera
        self.opt = options
        self.seed = seed
        W, H = camera.width, camera.height
        if W % 2 or H % 2 or W < 2 or H < 2:
            raise ValueError(f"the camera's width and height must be even and at least 2 (objects and the depth "
                             f"camera's noise are made at half resolution), got {W}x{H}")
        # the baked shadows belong to the condition, not to a run's exposure
        self.ground_bgr = scene.grid.colour(lighting_of(self.light.name), scene.cache_dir)
        self.ground_far = cv2.resize(self.ground_bgr, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
        self.labels_grid = scene.grid.labels

        v = np.arange(H, dtype=np.float64)
        t = (v - camera.cy) / camera.fy
        self.v0 = int(np.nonzero(t > 0)[0][0])  # first row that sees the ground
        zg = np.where(t > 0, camera.mount_height_m / np.where(t > 0, t, 1), np.inf)
        self.zg = zg
        self.v_split = int(np.nonzero(zg <= FAR_SPLIT_M)[0][0])
        self.v_detail = int(np.nonzero(zg <= DETAIL_M)[0][0])
        fade = np.clip((DETAIL_M - zg[self.v_detail:]) / 2.0, 0, 1)
        self.detail_fade_rows = int(np.count_nonzero(fade < 1))
        self.detail_fade = fade[: self.detail_fade_rows].astype(np.float32)[:, None]
        d0 = zg.astype(np.float32)
        d0[d0 > camera.max_depth_m] = np.inf
        d0[d0 < camera.min_depth_m] = -np.inf
        self.depth_ground = np.ascontiguousarray(np.broadcast_to(d0[:, None], (H, W)))
        self.label_base = np.full((H, W), C.ID["sky"], np.uint8)
        haze_rows = np.nonzero(zg[self.v0:] > 60)[0]
        self.haze_n = len(haze_rows)
        self.haze = (1 - np.exp(-zg[self.v0:self.v0 + self.haze_n] / HAZE_M)).astype(np.float32)[:, None, None]
        self.rows_half = np.arange(H // 2, dtype=np.float32)[:, None]
        self.cols = np.arange(W, dtype=np.float32)

        fixed = _load_fixed(_fixed_path(scene.cache_dir, seed, self.light, camera), self._fixed_shapes())
        if fixed is None:
            fixed = self._make_fixed(seed)
            _save_fixed(_fixed_path(scene.cache_dir, seed, self.light, camera), fixed)
        # the atlas with a fourth channel: OpenCV remaps 4-channel texels about twice as fast as 3-channel ones,
        # with the same values in the first three
        self._atlas_bgra = cv2.cvtColor(fixed["atlas"], cv2.COLOR_BGR2BGRA)
        self.detail, self._sky = fixed["detail"], fixed["sky"]
        self._noise_pos, self._noise_neg = fixed["noise_pos"], fixed["noise_neg"]
        self._depth_noise, self._dropout = fixed["depth_noise"], fixed["dropout"]
        self._gain = self._gain_map()
        # contrast below 1 lifts the blacks; a whole number of levels (OpenCV adds integer scalars to 8-bit images
        # ~50x faster than fractional ones)
        self._offset = float(round(128.0 * (1 - self.light.contrast) * self.light.exposure))
        # adding two non-negative amounts with saturation is adding their sum once: a positive offset goes into the
        # positive noise bank instead of costing a pass over every frame
        self._noise_pos_offset = self._noise_pos
        if self._offset > 0:
            self._noise_pos_offset = cv2.add(self._noise_pos, (self._offset,) * 3 + (0,))
        self._dropped = (self._dropout < self.light.depth_dropout).view(np.uint8)  # where matching fails
        self._right_edge = self.cols[: W // 2] + 0.5  # half-resolution columns, half a pixel on
        self._nan = np.full((H, W), np.nan, np.float32)
        self._posinf = np.full((H, W), np.inf, np.float32)
        self._neginf = np.full((H, W), -np.inf, np.float32)
        self.frames = 0

    # -- fixed images ------------------------------------------------------------------------------------------------
    def _make_fixed(self, seed: int) -> dict[str, np.ndarray]:
        """The images a renderer makes once (random ones from its seed, drawn in this order)."""
        H, W = self.cam.height, self.cam.width
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xCA3E]))
        out = {"atlas": _atlas(), "detail": _detail(), "sky": self._sky_panorama(rng)}
        sig = self.light.noise_sigma
        out["noise_pos"] = np.clip(rng.normal(0, sig, (H + PAD, W + PAD, 3)), 0, 255).astype(np.uint8)
        out["noise_neg"] = np.clip(-rng.normal(0, sig, (H + PAD, W + PAD, 3)), 0, 255).astype(np.uint8)
        smooth = cv2.GaussianBlur(rng.standard_normal((H // 2 + PAD, W // 2 + PAD)).astype(np.float32), (0, 0), 1.5)
        out["depth_noise"] = (smooth / smooth.std()).astype(np.float32)
        out["dropout"] = rng.random((H // 2 + PAD, W // 2 + PAD)).astype(np.float32)
        return out

    def _fixed_shapes(self) -> dict[str, tuple[tuple[int, ...] | None, np.dtype]]:
        """What each cached image must be (None: a shape only the maker knows, e.g. the atlas)."""
        H, W = self.cam.height, self.cam.width
        return {"atlas": (None, np.dtype(np.uint8)), "detail": (None, np.dtype(np.uint8)),
                "sky": ((self.v0, int(round(2 * math.pi * self.cam.fx)) + W + 2, 3), np.dtype(np.uint8)),
                "noise_pos": ((H + PAD, W + PAD, 3), np.dtype(np.uint8)),
                "noise_neg": ((H + PAD, W + PAD, 3), np.dtype(np.uint8)),
                "depth_noise": ((H // 2 + PAD, W // 2 + PAD), np.dtype(np.float32)),
                "dropout": ((H // 2 + PAD, W // 2 + PAD), np.dtype(np.float32))}

    def _sky_panorama(self, rng) -> np.ndarray:
        """Sky above the horizon all around (bearing 0 at column 0), tiled once more so any slice is a view."""
        L, cam = self.light, self.cam
        wp = int(round(2 * math.pi * cam.fx))
        rows = self.v0
        t = np.linspace(0, 1, rows, dtype=np.float32)[:, None, None] ** 1.5  # 0 at the top, 1 at the horizon
        grad = np.asarray(L.zenith_bgr, np.float32) * (1 - t) + np.asarray(L.horizon_bgr, np.float32) * t
        sky = np.broadcast_to(grad, (rows, wp, 3)).copy()
        n = _periodic_noise(rng, rows, wp, 40.0, 90.0)  # periodic around the horizon: no seam behind the camera
        n2 = _periodic_noise(rng, rows, wp, 12.0, 30.0)
        cover = np.clip((n + 0.4 * n2 + (L.cloudiness - 0.55) * 2.0) * 1.4, 0, 1)
        cover *= np.clip(1.2 - t[..., 0] * 0.6, 0, 1)  # thinner toward the horizon
        cloud = np.asarray(L.cloud_bgr, np.float32) * (0.85 + 0.15 * n2[..., None])
        sky = sky * (1 - cover[..., None]) + cloud * cover[..., None]
        sky = np.clip(sky, 0, 255).astype(np.uint8)
        return np.concatenate([sky, sky[:, : cam.width + 2]], axis=1)

    def _gain_map(self) -> np.ndarray:
        """Per-pixel, per-channel gain (x/128): exposure, white balance, contrast and vignetting together."""
        L, cam = self.light, self.cam
        yy, xx = np.mgrid[0:cam.height, 0:cam.width].astype(np.float32)
        r2 = ((xx - cam.cx) / cam.cx) ** 2 + ((yy - cam.cy) / cam.cx) ** 2
        vig = 1 - L.vignetting * np.clip(r2 / 1.3, 0, 1)
        g = vig[..., None] * (L.exposure * L.contrast * np.asarray(L.white_balance_bgr, np.float32))
        return np.clip(g * 128, 0, 255).astype(np.uint8)

    # -- a frame -------------------------------------------------------------------------------------------------
    def view(self, x: float, y: float, yaw: float) -> View:
        cam = self.cam
        cx, cy = cam.position(x, y, yaw)
        ca, sa = math.cos(yaw), math.sin(yaw)
        return View(cx, cy, cam.mount_height_m, (ca, sa), (sa, -ca), cam.width, cam.height, cam.fx, cam.fy, cam.cx,
                    cam.cy)

    def render(self, x: float, y: float, yaw: float, frame_index: int | None = None,
               t_s: float | None = None) -> Frame:
        """A frame from the vehicle pose (x, y, yaw: world frame, yaw counter-clockwise from east); ``t_s``, the
        simulated time (the plant's ``sim_time_ns``), puts the scene's moving agents where they are then (None:
        at time 0)."""
        cam = self.cam
        W, H = cam.width, cam.height
        k = self.frames if frame_index is None else frame_index
        self.frames += 1
        rng = np.random.default_rng([self.seed, k])
        v = self.view(x, y, yaw)

        bgr = np.empty((H, W, 3), np.uint8)
        labels = self.label_base.copy()
        self._sky_into(bgr, yaw)
        self._ground_into(bgr, labels, v)
        depth = self.depth_ground.copy()
        self._objects_into(bgr, labels, depth, v, self._prims_at(0.0 if t_s is None else t_s, v))
        self._camera_effects(bgr, rng)
        self._depth_effects(depth, rng)
        return Frame(bgr, depth, labels)

    def _sky_into(self, bgr: np.ndarray, yaw: float) -> None:
        wp = self._sky.shape[1] - self.cam.width - 2
        bearing = (math.pi / 2 - yaw) % (2 * math.pi)
        start = int(round(bearing / (2 * math.pi) * wp - self.cam.cx)) % wp
        bgr[: self.v0] = self._sky[:, start:start + self.cam.width]

    def _ground_matrix(self, v: View, row0: int) -> np.ndarray:
        """Homogeneous map from image pixel (u, v - row0) to world (x, y) on the ground plane."""
        h, fx, fy, cx, cy = v.h, v.fx, v.fy, v.cx, v.cy
        fx_, fy_ = v.fwd
        rx, ry = v.right
        m = np.array([
            [h * rx / fx, v.cx_w / fy, h * fx_ - h * rx * cx / fx - v.cx_w * cy / fy],
            [h * ry / fx, v.cy_w / fy, h * fy_ - h * ry * cx / fx - v.cy_w * cy / fy],
            [0.0, 1.0 / fy, -cy / fy]])
        return m @ np.array([[1, 0, 0], [0, 1, row0], [0, 0, 1]], np.float64)

    def _ground_into(self, bgr, labels, v: View) -> None:
        W, H = self.cam.width, self.cam.height
        grid = self.scene.grid
        to_px = grid.px_matrix()
        v0, vs, vd = self.v0, self.v_split, self.v_detail
        m = to_px @ self._ground_matrix(v, v0)
        cv2.warpPerspective(self.labels_grid, m, (W, H - v0), dst=labels[v0:], flags=cv2.INTER_NEAREST |
                            cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=C.ID["terrain"])
        outside = MAT.OUTSIDE_BGR
        near = to_px @ self._ground_matrix(v, vs)
        cv2.warpPerspective(self.ground_bgr, near, (W, H - vs), dst=bgr[vs:],
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=outside)
        # a cell centre c of the full grid lies at (c + 0.5) / 4 - 0.5 in the quarter-size one
        quarter = np.array([[0.25, 0, -0.375], [0, 0.25, -0.375], [0, 0, 1]])
        far = quarter @ to_px @ self._ground_matrix(v, v0)
        cv2.warpPerspective(self.ground_far, far, (W, vs - v0), dst=bgr[v0:vs],
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=outside)
        if self.haze_n:  # distant ground fades into the horizon's colour
            band = bgr[v0:v0 + self.haze_n].astype(np.float32)
            band += (np.asarray(self.light.horizon_bgr, np.float32) - band) * self.haze
            bgr[v0:v0 + self.haze_n] = band.astype(np.uint8)
        # grain near the camera: the texture repeats every DETAIL_SIZE texels, so the world is shifted by whole
        # periods to put the camera in the middle tile of the stored 5 x 5 tiling
        period = DETAIL_SIZE * DETAIL_TEXEL_M
        ox = (math.floor(v.cx_w / period) - DETAIL_TILES // 2) * period
        oy = (math.floor(v.cy_w / period) + DETAIL_TILES // 2 + 1) * period
        tex = np.array([[1 / DETAIL_TEXEL_M, 0, -ox / DETAIL_TEXEL_M], [0, -1 / DETAIL_TEXEL_M, oy / DETAIL_TEXEL_M],
                        [0, 0, 1]])
        d = cv2.warpPerspective(self.detail, tex @ self._ground_matrix(v, vd), (W, H - vd),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
        nf = self.detail_fade_rows
        if nf:
            d[:nf] = (128 + (d[:nf].astype(np.float32) - 128) * self.detail_fade).astype(np.uint8)
        d3 = cv2.merge([d, d, d])
        cv2.multiply(bgr[vd:], d3, dst=bgr[vd:], scale=1 / 128)

    def _prims_at(self, t_s: float, v: View) -> Primitives:
        """The scene's primitives with its moving agents where they are at ``t_s`` (those within the objects'
        range): a scene without agents costs nothing and draws exactly as before."""
        if not self.scene.agents:
            return self.scene.prims
        reach = self.opt.object_range_m + 6.0  # a bus-length beyond the range: its far end may still show
        near = [o for o in self.scene.agent_objects_at(t_s)
                if math.hypot(o.get("at", o.get("center"))[0] - v.cx_w, o.get("at", o.get("center"))[1] - v.cy_w)
                < reach]
        if not near:
            return self.scene.prims
        return Primitives.concat([self.scene.prims, compile_objects(near)])

    def _objects_into(self, bgr, labels, depth, v: View, prims: Primitives | None = None) -> None:
        """Objects are cast on a half-resolution camera (the even pixels of the full one: exactly the pixels the
        model's 2x nearest down-sampling keeps) and enlarged to full size; the ground stays at full resolution."""
        cam = self.cam
        W, H = cam.width, cam.height
        w, h = W // 2, H // 2
        vh = View(v.cx_w, v.cy_w, v.h, v.fwd, v.right, w, h, v.fx / 2, v.fy / 2, v.cx / 2, v.cy / 2)
        pcs = visible_pieces(self.scene.prims if prims is None else prims, vh, self.opt.object_range_m)
        if pcs is None or not len(pcs.col):
            return
        n = len(pcs.col)
        # ids: standing pieces lowest, then floating layers from far to near, so that a larger id always wins
        order = np.lexsort((np.arange(n), np.where(pcs.layer == 0, 0, 100 - pcs.layer)))
        ids = np.empty(n, np.int32)
        ids[order] = np.arange(1, n + 1, dtype=np.int32)
        idx = paint(pcs, ids, w, h)
        by_id = np.argsort(ids)

        def table(a, fill, dtype):  # per-piece values indexed by piece id, ``fill`` at id 0 (no piece)
            return np.concatenate([np.asarray([fill], dtype), np.asarray(a, dtype)[by_id]])

        shade = np.clip(self.light.face_shade(pcs.nx, pcs.ny) * 160, 0, 255)
        sh_t = np.concatenate([np.zeros((1, 3), np.uint8), shade[by_id].astype(np.uint8)])
        # the rows with pieces, and one more above and below (the linear enlargement of the colour blends each
        # edge row with the black one beyond it): nothing outside this band changes, so nothing else is enlarged
        b0, b1 = max(int(pcs.r0.min()) - 1, 0), min(int(pcs.r1.max()) + 1, h)
        band = idx[b0:b1]
        cls_half = np.take(table(pcs.cls, 0, np.uint8), band)
        # only the pixels that see a piece are textured (a fifth of the frame in the town): they are gathered into
        # rows of ``w`` and remapped there; the others stay black, as a piece id 0 would have made them
        at = np.flatnonzero(cls_half)  # every object has a class > 0 (None is never drawn)
        pid = band.reshape(-1)[at]
        n_at = len(at)
        packed = -(-n_at // w) * w
        mapx = np.zeros(packed, np.float32)
        mapy = np.zeros(packed, np.float32)
        np.take(table(pcs.tex_u, 0, np.float32), pid, out=mapx[:n_at])
        rows = (at // w + b0).astype(np.float32)
        np.multiply(np.take(table(pcs.tex_b, 0, np.float32), pid), rows, out=rows)
        np.add(np.take(table(pcs.tex_a, 0, np.float32), pid), rows, out=mapy[:n_at])
        tex = cv2.remap(self._atlas_bgra, mapx.reshape(-1, w), mapy.reshape(-1, w), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        tex = cv2.cvtColor(tex, cv2.COLOR_BGRA2BGR).reshape(-1, 3)[:n_at]
        cv2.multiply(tex, np.take(sh_t, pid, axis=0), dst=tex, scale=1 / 160)
        col = np.zeros((b1 - b0, w, 3), np.uint8)
        np.put(col.reshape(-1).view("V3"), at, tex.reshape(-1).view("V3"))  # 3-byte items: one copy each

        # the enlarged classes of the band are non-zero exactly on the objects' pixels: they are the copy mask
        rows = slice(2 * b0, 2 * b1)
        size = (W, 2 * (b1 - b0))
        near = cv2.INTER_NEAREST
        cls = cv2.resize(cls_half, size, interpolation=near)
        z_half = np.empty(band.shape, np.float32)  # only the objects' pixels are copied: the rest stays unset
        np.put(z_half, at, np.take(table(pcs.z, np.nan, np.float32), pid))
        z = cv2.resize(z_half, size, interpolation=near)
        cv2.copyTo(z, cls, depth[rows])
        cv2.copyTo(cls, cls, labels[rows])
        cv2.copyTo(cv2.resize(col, size, interpolation=cv2.INTER_LINEAR), cls, bgr[rows])

    def _camera_effects(self, bgr: np.ndarray, rng) -> None:
        cv2.multiply(bgr, self._gain, dst=bgr, scale=1 / 128)
        folded = self.opt.sensor_noise and self._offset > 0
        if self._offset and not folded:
            cv2.add(bgr, (self._offset,) * 3 + (0,), dst=bgr)
        if self.opt.sensor_noise:
            H, W = self.cam.height, self.cam.width
            oy, ox = rng.integers(0, PAD, 2)
            cv2.add(bgr, self._noise_pos_offset[oy:oy + H, ox:ox + W], dst=bgr)
            oy, ox = rng.integers(0, PAD, 2)
            cv2.subtract(bgr, self._noise_neg[oy:oy + H, ox:ox + W], dst=bgr)

    def _depth_effects(self, depth: np.ndarray, rng) -> None:
        cam = self.cam
        H, W = cam.height, cam.width
        L = self.light
        half = depth[::2, ::2]
        if self.opt.sensor_noise:
            # disparity error sigma_d gives a depth error of Z^2 * sigma_d / (baseline * fx); the error field is
            # smooth (block matching), so its factor is made at half resolution. Depth is clipped to [0, 60] for
            # the factor so that +-inf keep their sign and meaning.
            k = np.float32(L.depth_noise_px / (cam.baseline_m * cam.fx))
            oy, ox = rng.integers(0, PAD // 2, 2)
            f = cv2.min(cv2.max(np.ascontiguousarray(half), 0.0), 60.0)
            f *= self._depth_noise[oy:oy + H // 2, ox:ox + W // 2]
            f *= k
            f += 1
            depth *= cv2.resize(f, (W, H), interpolation=cv2.INTER_LINEAR)
            half = depth[::2, ::2]
        if self.opt.depth_artifacts:
            # disparity (half-resolution pixels) where the depth is known and in front; 0 for the sky and invalids
            # (OpenCV's division gives 0 for +inf and -0 for -inf; NaN and what lies behind the camera go to 0)
            half = np.ascontiguousarray(half)
            disp = cv2.divide(float(np.float32(cam.baseline_m * cam.fx / 2)), half)
            cv2.patchNaNs(disp, 0)
            cv2.max(disp, 0.0, dst=disp)
            # a pixel at column x is hidden from the right camera when something to its right has a larger
            # disparity by more than the columns between them: max over x' > x of (d(x') - x') > d(x) - x
            xs = self.cols[: W // 2][None, :]
            q = disp - xs
            right_max = np.maximum.accumulate(q[:, ::-1], axis=1)[:, ::-1]
            hidden = np.zeros(disp.shape, np.uint8)
            hidden[:, :-1] = right_max[:, 1:] > q[:, :-1] + 0.5
            hidden |= self._right_edge < disp  # the match would lie beyond the right image's left edge
            # scattered matching failures, where there is something to match (not in the sky: beyond range)
            oy, ox = rng.integers(0, PAD, 2)
            hidden |= self._dropped[oy:oy + H // 2, ox:ox + W // 2] & (disp > 0)
            hidden &= ~(half < cam.min_depth_m)  # "too close" (-inf) is what the camera says there, not "unknown"
            cv2.copyTo(self._nan, cv2.resize(hidden, (W, H), interpolation=cv2.INTER_NEAREST), depth)
        cv2.copyTo(self._posinf, cv2.compare(depth, cam.max_depth_m, cv2.CMP_GT), depth)
        cv2.copyTo(self._neginf, cv2.compare(depth, cam.min_depth_m, cv2.CMP_LT), depth)
