"""Crop/resize, depth back-projection, invalid-value codes and the BEV projection."""

from __future__ import annotations

import math

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from deepipc.bev import BEVProjection, bev_cell_index, metres_to_bev_cell
from deepipc.geometry import CameraIntrinsics, CropResize, depth_to_point_cloud, sanitize_invalid


pytestmark = pytest.mark.usefixtures("single_torch_thread")


def test_sanitize_invalid_uses_the_paper_codes():
    out = sanitize_invalid(np.array([np.nan, np.inf, -np.inf, 3.5, 0.0], dtype=np.float32))
    np.testing.assert_array_equal(out, np.array([0.0, 39.99999, 0.2, 3.5, 0.0], dtype=np.float32))


def test_depth_to_point_cloud_hand_computed():
    k = CameraIntrinsics(fx=100.0, fy=50.0, cx=2.0, cy=1.0)
    depth = np.full((3, 5), 2.0, dtype=np.float32)
    depth[0, 0] = np.nan
    depth[2, 4] = -np.inf
    pc = depth_to_point_cloud(depth, k)
    # pixel (row 1, col 4): X = (4 - 2) * 2 / 100, Y = (1 - 1) * 2 / 50, Z = 2
    np.testing.assert_allclose(pc[1, 4], [0.04, 0.0, 2.0], rtol=1e-6)
    # pixel (row 2, col 0): X = (0 - 2) * 2 / 100, Y = (2 - 1) * 2 / 50
    np.testing.assert_allclose(pc[2, 0], [-0.04, 0.04, 2.0], rtol=1e-6)
    np.testing.assert_array_equal(pc[0, 0], [0.0, 0.0, 0.0])  # NaN -> 0: the camera origin
    np.testing.assert_allclose(pc[2, 4], [(4 - 2) * 0.2 / 100, (2 - 1) * 0.2 / 50, 0.2], rtol=1e-6)  # -inf -> 0.2 m


def test_depth_to_point_cloud_uses_true_pixel_coordinates_after_crop():
    k = CameraIntrinsics(fx=700.0, fy=700.0, cx=640.0, cy=360.0)
    full = np.random.default_rng(0).uniform(1, 30, size=(720, 1280)).astype(np.float32)
    crop = CropResize(720, 1280, 512, 1024, 256, 512)
    direct = crop.apply(depth_to_point_cloud(full, k))
    via_crop = depth_to_point_cloud(crop.apply(full), k, crop.rows, crop.cols)
    np.testing.assert_allclose(via_crop, direct, rtol=1e-6)


def test_depth_to_point_cloud_rejects_bad_input():
    k = CameraIntrinsics(100.0, 100.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="2-D"):
        depth_to_point_cloud(np.zeros((2, 2, 1), np.float32), k)
    with pytest.raises(ValueError, match="floating"):
        depth_to_point_cloud(np.zeros((2, 2), np.uint16), k)
    with pytest.raises(ValueError, match="focal"):
        CameraIntrinsics(0.0, 100.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        CameraIntrinsics(100.0, 100.0, math.nan, 1.0)


def test_crop_resize_of_the_paper_frame():
    crop = CropResize(720, 1280, 512, 1024, 256, 512)
    assert (crop.top, crop.left) == (104, 128)
    assert (crop.rows[0], crop.rows[-1], crop.cols[0], crop.cols[-1]) == (104, 614, 128, 1150)


@pytest.mark.parametrize("out_hw", [(256, 512), (128, 256), (96, 192), (64, 128)])
def test_crop_resize_matches_cv2_nearest(out_hw):
    frame = np.random.default_rng(1).integers(0, 256, size=(720, 1280, 3), dtype=np.uint8)
    crop = CropResize(720, 1280, 512, 1024, *out_hw)
    expected = cv2.resize(frame[104:616, 128:1152], (out_hw[1], out_hw[0]), interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(crop.apply(frame), expected)


def test_crop_resize_rejects_small_or_mismatched_frames():
    with pytest.raises(ValueError, match="smaller than the centre crop"):
        CropResize(480, 640, 512, 1024, 256, 512)
    crop = CropResize(720, 1280, 512, 1024, 256, 512)
    with pytest.raises(ValueError, match="720x1280"):
        crop.apply(np.zeros((700, 1280, 3), np.uint8))


def _cloud(points: list[tuple[float, float]], h: int = 4, w: int = 4) -> torch.Tensor:
    """A (1, 3, h, w) point cloud holding the given (X, Z) points row-major; unused pixels are far away."""
    pc = torch.zeros(1, 3, h, w)
    pc[:, 2] = 1000.0  # beyond the grid: dropped
    for i, (x, z) in enumerate(points):
        pc[0, 0, i // w, i % w] = x
        pc[0, 2, i // w, i % w] = z
    return pc


def _ones(bev: torch.Tensor) -> set[tuple[int, int, int]]:
    return {tuple(idx) for idx in torch.nonzero(bev[0]).tolist()}


def test_bev_projection_hand_made_points_land_in_the_right_cells():
    proj = BEVProjection(num_classes=20, height=256, width=512)
    points = [
        (0.0, 0.0),  # ego: u = round(24 * 511 / 48 = 255.5) = 256 (half to even), v = 255
        (-24.0, 24.0),  # top-left corner
        (24.0, 0.0),  # bottom-right corner
        (1.0, 12.0),  # u = round(25 * 511 / 48 = 266.15) = 266, v = round(255 - 127.5) = 128 (half to even)
        (-10.0, 5.0),  # u = round(14 * 511 / 48 = 149.04) = 149, v = round(255 - 53.125) = 202
        (-30.0, 5.0),  # left of the grid: dropped
        (5.0, -1.0),  # behind the camera: dropped
        (5.0, 25.0),  # beyond 24 m: v = round(-10.6) < 0, dropped
        (float("nan"), 3.0),  # X NaN -> 0: u = 256, v = round(255 - 31.875) = 223
        (2.0, float("inf")),  # +inf -> 39.99999 m: dropped
        (2.0, float("-inf")),  # -inf -> 0.2 m: u = round(26 * 511 / 48 = 276.8) = 277, v = round(252.875) = 253
    ]
    pc = _cloud(points)
    classes = torch.zeros(1, 4, 4, dtype=torch.long)
    classes.view(-1)[: len(points)] = torch.tensor([1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11])
    bev = proj(classes, pc)
    assert bev.shape == (1, 20, 256, 512)
    assert _ones(bev) == {(1, 255, 256), (2, 0, 0), (3, 255, 511), (4, 128, 266), (5, 202, 149), (9, 223, 256),
                          (11, 253, 277)}
    assert set(torch.unique(bev).tolist()) == {0.0, 1.0}


def test_bev_projection_marks_each_class_separately_and_keeps_batches_apart():
    proj = BEVProjection(num_classes=3, height=32, width=64, lateral_range_m=8.0, forward_range_m=8.0)
    pc = torch.cat([_cloud([(0.5, 4.0), (0.5, 4.0)]), _cloud([(-8.0, 8.0)])])
    classes = torch.zeros(2, 4, 4, dtype=torch.long)
    classes[0].view(-1)[:2] = torch.tensor([0, 2])  # same point, two classes
    classes[1].view(-1)[0] = 1
    bev = proj(classes, pc)
    v, u = round(31 - 31 * 4.0 / 8.0), round((0.5 + 8.0) * 63 / 16.0)
    assert {tuple(i) for i in torch.nonzero(bev[0]).tolist()} == {(0, v, u), (2, v, u)}
    assert {tuple(i) for i in torch.nonzero(bev[1]).tolist()} == {(1, 0, 0)}


def test_bev_projection_rejects_mismatched_inputs():
    proj = BEVProjection(20, 256, 512)
    with pytest.raises(ValueError, match="same pixels"):
        proj(torch.zeros(1, 4, 4, dtype=torch.long), torch.zeros(1, 3, 4, 5))
    with pytest.raises(ValueError, match=r"\(B,3,H,W\)"):
        proj(torch.zeros(1, 4, 4, dtype=torch.long), torch.zeros(1, 2, 4, 4))


def test_metres_to_bev_cell_agrees_with_the_projection():
    rng = np.random.default_rng(3)
    xs, zs = rng.uniform(-24, 24, 16).astype(np.float32), rng.uniform(0, 24, 16).astype(np.float32)
    proj = BEVProjection(1, 256, 512)
    pc = torch.zeros(1, 3, 4, 4)
    pc[0, 0] = torch.from_numpy(xs).view(4, 4)
    pc[0, 2] = torch.from_numpy(zs).view(4, 4)
    bev = proj(torch.zeros(1, 4, 4, dtype=torch.long), pc)
    rows, cols = metres_to_bev_cell(xs, zs, 256, 512)
    assert {(0, int(r), int(c)) for r, c in zip(rows, cols)} == _ones(bev)


@pytest.mark.filterwarnings("ignore")  # the tracer's notes on our (constant) shape checks
def test_bev_projection_exports_to_onnx_without_loops_and_matches(tmp_path):
    proj = BEVProjection(20, 64, 128)
    classes = torch.randint(0, 20, (2, 64, 128))
    pc = torch.randn(2, 3, 64, 128) * 15
    pc[0, 0, 0, :5] = torch.tensor([float("nan"), float("inf"), float("-inf"), 0.0, 1.0])
    pc[1, 2, 3, :3] = torch.tensor([float("nan"), float("inf"), float("-inf")])
    path = tmp_path / "bev.onnx"
    torch.onnx.export(proj, (classes, pc), path, dynamo=False, opset_version=17,
                      input_names=["classes", "point_cloud"], output_names=["bev"])
    ops = {node.op_type for node in onnx.load(path).graph.node}
    assert "ScatterElements" in ops
    assert not ops & {"Loop", "Unique", "If", "Scan"}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = session.run(None, {"classes": classes.numpy(), "point_cloud": pc.numpy()})
    np.testing.assert_array_equal(out, proj(classes, pc).numpy())


def _tie_heavy_point_clouds() -> np.ndarray:
    """(2, 48, 96, 3) clouds full of exact cell-boundary ties, invalid codes and far points."""
    rng = np.random.default_rng(3)
    pc = (rng.random((2, 48, 96, 3)) * np.array([60, 4, 30]) - np.array([30, 2, 2])).astype(np.float32)
    pc = pc.astype(np.float16).astype(np.float32)  # quantised depth, as the data-set cache stores it
    # Exact ties of the paper grid (511 / 48 and 255 / 24 per metre): X = 0 -> u = 255.5, Z = 12 -> v = 127.5, and
    # every invalid pixel: NaN becomes the camera origin (X = 0, Z = 0).
    pc[0, :4, :, 0] = 0.0
    pc[0, 4:8, :, 2] = 12.0
    pc[1, :3, :10] = np.nan
    pc[1, 3, :10, 2] = np.inf
    pc[1, 4, :10, 2] = -np.inf
    pc[1, 5, :10, 0] = -np.inf
    pc[1, 6, :10, 0] = 1e30
    pc[1, 7, :10, 2] = -1e30
    return pc


def test_bev_cell_index_is_bit_identical_to_the_projection_ties_and_codes_included():
    proj = BEVProjection(20, 256, 512)
    pc = _tie_heavy_point_clouds()
    v, u, inside = proj.cells(torch.from_numpy(pc).permute(0, 3, 1, 2))
    expected = torch.where(inside, v * 512 + u, torch.full_like(v, -1)).numpy()
    cells = proj.cell_index(pc)
    assert cells.dtype == np.int32 and cells.shape == (2, 48, 96)
    np.testing.assert_array_equal(cells, expected)
    # The ties really are there and round half to even, like torch.round: X = 0 -> column 256, Z = 12 -> row 128.
    x_ties, z_ties = cells[0, :4], cells[0, 4:8]
    assert set(np.unique(x_ties[x_ties >= 0] % 512)) == {256}
    assert set(np.unique(z_ties[z_ties >= 0] // 512)) == {128}
    assert cells[1, 0, 0] == 255 * 512 + 256  # NaN: the ego cell
    assert (cells[1, 3, :10] == -1).all() and (cells[1, 6:8, :10] == -1).all()  # +inf Z, far X / Z: dropped
    # A finite cloud takes the fast path (no replacement pass) and gives the same cells.
    finite = np.nan_to_num(pc, nan=0.0, posinf=39.99999, neginf=0.2)
    np.testing.assert_array_equal(proj.cell_index(finite), cells)
    # Other grid sizes and a single unbatched frame.
    small = bev_cell_index(pc[0], 64, 128, 8.0, 8.0)
    v, u, inside = BEVProjection(3, 64, 128, 8.0, 8.0).cells(torch.from_numpy(pc[:1]).permute(0, 3, 1, 2))
    np.testing.assert_array_equal(small, torch.where(inside, v * 128 + u, torch.full_like(v, -1))[0].numpy())
    with pytest.raises(ValueError, match="point cloud must be"):
        proj.cell_index(pc[..., :2])


def test_cell_scatter_builds_the_projection_map():
    from deepipc.export_rewrites import CellBEVScatter

    proj = BEVProjection(20, 256, 512)
    pc = _tie_heavy_point_clouds()
    classes = torch.randint(0, 20, (2, 48, 96))
    classes[0, 0, :3] = 7  # several points of one class in one cell
    expected = proj(classes, torch.from_numpy(pc).permute(0, 3, 1, 2))
    got = CellBEVScatter(20, 256, 512)(classes, torch.from_numpy(proj.cell_index(pc)))
    assert got.shape == expected.shape
    assert torch.equal(got, expected)
