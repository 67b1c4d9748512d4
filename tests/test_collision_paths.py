"""The scalar collision path (few candidates) and the vectorised one (many) agree."""

import math

import numpy as np

from drivers_mock.primitives import BOX, CYL, Primitives


def _prims(rng, n):
    kind = rng.choice([BOX, CYL], n).astype(np.uint8)
    a = rng.uniform(-math.pi, math.pi, n)
    z = np.zeros(n)
    u8 = np.zeros(n, np.uint8)
    return Primitives(kind=kind, x=rng.uniform(-4, 4, n), y=rng.uniform(-4, 4, n), cos=np.cos(a), sin=np.sin(a),
                      hl=rng.uniform(0.1, 2, n), hw=rng.uniform(0.1, 1, n), z0=z, z1=z + 2, cap=z, cls=u8,
                      mat_side=u8, mat_back=u8, mat_end=u8, vscale=np.ones(n))


def test_scalar_and_vectorised_overlap_tests_agree():
    rng = np.random.default_rng(0)
    many = _prims(rng, 400)
    for _ in range(300):
        cx, cy, yaw = rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)
        hl, hw, m = rng.uniform(0.2, 1), rng.uniform(0.2, 0.5), rng.uniform(0, 0.3)
        vec = many.overlaps_rect(cx, cy, yaw, hl, hw, m)  # > 8 candidates: vectorised
        for i in rng.choice(len(many), 6, replace=False):
            one = many.take(np.array([i])).overlaps_rect(cx, cy, yaw, hl, hw, m)  # 1 candidate: scalar
            assert bool(one[0]) == bool(vec[i])
