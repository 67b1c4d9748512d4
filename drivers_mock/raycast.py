"""Column ray casting of upright primitives: which object each pixel sees, and at what depth.

Every primitive is upright, so along one image column a primitive's surface has one depth (the forward distance
Z at which that column's vertical plane of rays meets it) and covers one run of rows, from the row of its top to
the row of its bottom. The renderer therefore never traces a pixel: it

1. culls the primitives to those in view and finds the image columns each one spans (its bounding circle);
2. intersects each (primitive, column) pair analytically: a slab test for boxes, a quadratic for cylinders and
   crowns; parametrised by Z, so depths are along the optical axis as the ZED reports them;
3. resolves occlusion per column on these few thousand hits, not per pixel. Standing primitives (z0 = 0) hide
   everything behind them below their top edge, so in near-to-far order a hit is visible only above the highest
   edge seen so far (a running maximum of elevation angles). Floating primitives (crowns, sign panels) are
   clipped against the standing ones and the ground in front of them, and the nearest ``FLOAT_LAYERS`` per
   column are kept;
4. paints the visible row runs into a (H, W) map of piece ids, where a larger id always wins (floating pieces
   are numbered above standing ones, nearer layers above farther ones): the standing runs with one ``np.repeat``,
   then each floating layer's pixels, far to near, over them.

The ground is not cast here: a pixel without a piece sees the ground plane (or the sky) and the renderer takes
its colour and class from the ground grid with a perspective warp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivers_mock import materials as MAT
from drivers_mock.primitives import BOX, CROWN, Primitives

FLOAT_LAYERS = 3
NEAR_Z_M = 0.02


@dataclass(frozen=True)
class View:
    """A pinhole camera at a pose: centre (x, y), height h, forward and right unit vectors in the world."""

    cx_w: float
    cy_w: float
    h: float
    fwd: tuple[float, float]
    right: tuple[float, float]
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass
class Pieces:
    """Visible row runs: column, rows [r0, r1), and what to draw there (one entry per piece id - 1)."""

    col: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    z: np.ndarray  # depth along the optical axis
    cls: np.ndarray
    tex_u: np.ndarray  # atlas column of the piece (constant down a column)
    tex_a: np.ndarray  # atlas row = tex_a + tex_b * image row
    tex_b: np.ndarray
    nx: np.ndarray  # surface normal (world, horizontal)
    ny: np.ndarray
    layer: np.ndarray  # 0 standing, 1.. floating rank + 1


def _hits(p: Primitives, v: View, max_range: float):
    """All (primitive, column) intersections of the primitives in view."""
    fx_, fy_ = v.fwd
    rx_, ry_ = v.right
    dx, dy = p.x - v.cx_w, p.y - v.cy_w
    zc = dx * fx_ + dy * fy_
    xc = dx * rx_ + dy * ry_
    R = p.radius
    dist = np.hypot(zc, xc)
    half = math.atan((v.width / 2) / v.fx) + 0.02
    ang = np.arctan2(xc, zc)
    alpha = np.arcsin(np.clip(R / np.maximum(dist, 1e-9), 0, 1))
    inside = dist <= R + 0.05
    keep = (dist < max_range + R) & ((np.abs(ang) - alpha < half) | inside) & (zc > -R)
    ids = np.nonzero(keep)[0]
    if not len(ids):
        return None
    ang, alpha, inside = ang[ids], alpha[ids], inside[ids]
    lo = np.where(inside, -np.pi, ang - alpha)
    hi = np.where(inside, np.pi, ang + alpha)
    lim = math.pi / 2 - 1e-3
    u_lo = np.where(lo <= -lim, 0, np.floor(v.cx + v.fx * np.tan(np.clip(lo, -lim, lim))))
    u_hi = np.where(hi >= lim, v.width - 1, np.ceil(v.cx + v.fx * np.tan(np.clip(hi, -lim, lim))))
    u_lo = np.clip(u_lo, 0, v.width - 1).astype(np.int64)
    u_hi = np.clip(u_hi, 0, v.width - 1).astype(np.int64)
    n = u_hi - u_lo + 1
    ok = n > 0
    ids, u_lo, n = ids[ok], u_lo[ok], n[ok]
    total = int(n.sum())
    if total == 0:
        return None
    pi = np.repeat(ids, n)
    starts = np.cumsum(n) - n
    col = np.repeat(u_lo, n) + (np.arange(total) - np.repeat(starts, n))

    xu = (col - v.cx) / v.fx
    Dx = fx_ + xu * rx_
    Dy = fy_ + xu * ry_
    ox = v.cx_w - p.x[pi]
    oy = v.cy_w - p.y[pi]
    kind = p.kind[pi]
    box = kind == BOX
    z = np.full(total, np.inf)
    nx = np.zeros(total)
    ny = np.zeros(total)
    s = np.zeros(total)
    face_len = np.ones(total)
    mat = p.mat_side[pi].copy()
    z0 = p.z0[pi].copy()
    z1 = p.z1[pi].copy()

    # boxes: slab test in the box frame
    b = np.nonzero(box)[0]
    if len(b):
        c, sn = p.cos[pi[b]], p.sin[pi[b]]
        hl, hw = p.hl[pi[b]], p.hw[pi[b]]
        lox = ox[b] * c + oy[b] * sn
        loy = -ox[b] * sn + oy[b] * c
        ldx = Dx[b] * c + Dy[b] * sn
        ldy = -Dx[b] * sn + Dy[b] * c
        with np.errstate(divide="ignore", invalid="ignore"):
            ix = np.where(np.abs(ldx) > 1e-12, 1.0 / ldx, 1e12)
            iy = np.where(np.abs(ldy) > 1e-12, 1.0 / ldy, 1e12)
            tx1, tx2 = (-hl - lox) * ix, (hl - lox) * ix
            ty1, ty2 = (-hw - loy) * iy, (hw - loy) * iy
        tminx, tmaxx = np.minimum(tx1, tx2), np.maximum(tx1, tx2)
        tminy, tmaxy = np.minimum(ty1, ty2), np.maximum(ty1, ty2)
        tn = np.maximum(tminx, tminy)
        tf = np.minimum(tmaxx, tmaxy)
        hit = (tn <= tf) & (tf > 0)
        zz = np.where(tn > NEAR_Z_M, tn, NEAR_Z_M)
        end_face = tminx > tminy  # entered through a face across the length axis
        px = lox + zz * ldx
        py = loy + zz * ldy
        lnx = np.where(end_face, -np.sign(ldx), 0.0)
        lny = np.where(end_face, 0.0, -np.sign(ldy))
        z[b] = np.where(hit, zz, np.inf)
        nx[b] = lnx * c - lny * sn
        ny[b] = lnx * sn + lny * c
        s[b] = np.where(end_face, np.where(lnx > 0, hw - py, py + hw), np.where(lny > 0, px + hl, hl - px))
        face_len[b] = np.where(end_face, 2 * hw, 2 * hl)
        mat[b] = np.where(end_face, p.mat_end[pi[b]], np.where(lny > 0, p.mat_side[pi[b]], p.mat_back[pi[b]]))

    # cylinders and crowns: the vertical plane of the column meets the circle at the smaller root
    r_ = np.nonzero(~box)[0]
    if len(r_):
        rad = p.hl[pi[r_]]
        a = Dx[r_] ** 2 + Dy[r_] ** 2
        bq = 2 * (ox[r_] * Dx[r_] + oy[r_] * Dy[r_])
        cq = ox[r_] ** 2 + oy[r_] ** 2 - rad ** 2
        disc = bq * bq - 4 * a * cq
        sq = np.sqrt(np.maximum(disc, 0))
        t0 = (-bq - sq) / (2 * a)
        t1 = (-bq + sq) / (2 * a)
        hit = (disc >= 0) & (t1 > 0)
        zz = np.where(t0 > NEAR_Z_M, t0, NEAR_Z_M)
        hx = ox[r_] + zz * Dx[r_]
        hy = oy[r_] + zz * Dy[r_]
        hn = np.maximum(np.hypot(hx, hy), 1e-9)
        z[r_] = np.where(hit, zz, np.inf)
        nx[r_] = hx / hn
        ny[r_] = hy / hn
        s[r_] = rad * (np.arctan2(hy, hx) + np.pi)
        face_len[r_] = 2 * np.pi * rad
        # how far the column passes from the axis sets a crown's height and a dome's top there
        d_perp = np.abs(ox[r_] * Dy[r_] - oy[r_] * Dx[r_]) / np.sqrt(a)
        frac = np.sqrt(np.clip(1 - (d_perp / rad) ** 2, 0, 1))
        crown = kind[r_] == CROWN
        zc_ = 0.5 * (z0[r_] + z1[r_])
        hh = 0.5 * (z1[r_] - z0[r_]) * frac
        cap = p.cap[pi[r_]]
        z0[r_] = np.where(crown, zc_ - hh, z0[r_])
        z1[r_] = np.where(crown, zc_ + hh, z1[r_] - cap * (1 - frac))

    good = np.isfinite(z) & (z1 > z0)
    idx = np.nonzero(good)[0]
    return dict(col=col[idx], z=z[idx], z0=z0[idx], z1=z1[idx], nx=nx[idx], ny=ny[idx], s=s[idx],
                face_len=face_len[idx], mat=mat[idx], cls=p.cls[pi[idx]], vscale=p.vscale[pi[idx]],
                zb=p.z0[pi[idx]], floating=p.floating[pi[idx]])


_FIX_SCALE = float(2 ** 40)  # elevation tangents in units of 2^-40 (~1e-12); |e| <= 1e3 fits well below 2^52
_FIX_LIMIT = np.int64(2 ** 51)
_COL_OFFSET = np.int64(2 ** 52)  # x 640 columns < 2^62: no overflow of int64


def _fixed(e: np.ndarray) -> np.ndarray:
    return np.rint(e * _FIX_SCALE).astype(np.int64)


def visible_pieces(p: Primitives, v: View, max_range: float = 150.0) -> Pieces | None:
    if v.width > 2048:
        raise ValueError(f"at most 2048 columns (the fixed-point column offset), got {v.width}")
    h = _hits(p, v, max_range)
    if h is None:
        return None
    col, z = h["col"], h["z"]
    order = np.lexsort((z, col))
    for k in h:
        h[k] = h[k][order]
    col, z, floating = h["col"], h["z"], h["floating"]
    # elevation angles (tangents, up positive) of each hit's top and bottom edge, in exact fixed point: the
    # running maximum below must hand a farther hit *the same number* its occluder's edge was drawn from, or an
    # edge that projects exactly onto a pixel boundary could round to two different rows
    e_top = _fixed(np.clip((h["z1"] - v.h) / z, -1e3, 1e3))
    e_bot = _fixed(np.clip((h["z0"] - v.h) / z, -1e3, 1e3))
    ground = _fixed(-v.h / z)  # the ground in front of a hit hides what lies below this angle
    # running maximum of standing tops per column, in near-to-far order (floating ones do not count); columns are
    # kept apart by an offset larger than any angle's range
    e_st = np.where(floating, -_FIX_LIMIT, e_top)
    run = np.maximum.accumulate(e_st + col * _COL_OFFSET) - col * _COL_OFFSET
    first = np.ones(len(col), bool)
    first[1:] = col[1:] != col[:-1]
    prev = np.empty_like(run)
    prev[1:] = run[:-1]
    prev[first] = -_FIX_LIMIT
    occl = np.maximum(prev, ground) / _FIX_SCALE
    e_top = e_top / _FIX_SCALE
    e_bot = e_bot / _FIX_SCALE

    y_top = v.cy - v.fy * e_top
    # standing: visible between its top and the highest edge in front (or its foot on the ground)
    y_bot_st = v.cy - v.fy * np.maximum(occl, e_bot)
    # floating: between its own top and bottom, cut off below where standing things or the ground hide it
    y_bot_fl = np.minimum(v.cy - v.fy * e_bot, v.cy - v.fy * occl)
    y_bot = np.where(floating, y_bot_fl, y_bot_st)
    r0 = np.clip(np.ceil(y_top), 0, v.height).astype(np.int64)
    r1 = np.clip(np.ceil(y_bot), 0, v.height).astype(np.int64)
    vis = (r1 > r0) & (floating | (e_top > occl))

    # floating hits keep their rank among the floating hits of their column (near first)
    layer = np.zeros(len(col), np.int64)
    fl = np.nonzero(floating & vis)[0]
    if len(fl):
        fc = col[fl]
        start = np.ones(len(fl), bool)
        start[1:] = fc[1:] != fc[:-1]
        grp = np.cumsum(start) - 1
        first_pos = np.nonzero(start)[0]
        rank = np.arange(len(fl)) - first_pos[grp]
        layer[fl] = rank + 1
        vis[fl[rank >= FLOAT_LAYERS]] = False
    idx = np.nonzero(vis)[0]

    # texture coordinates in the atlas
    mat = h["mat"][idx]
    tx0, ty0 = MAT.tile_origin(mat)
    hm = MAT.TILE_HEIGHT_M[mat]
    period = MAT.TILE_PERIOD_M[mat]
    s, flen = h["s"][idx], h["face_len"][idx]
    frac_u = np.where(np.isnan(period), s / flen, np.mod(s / np.where(np.isnan(period), 1.0, period), 1.0))
    tex_u = tx0 + np.clip(frac_u, 0, 1) * (MAT.TILE_W - 1)
    zz = z[idx]
    zb = h["zb"][idx]
    vs = np.minimum(h["vscale"][idx], 0.999 * hm / np.maximum(h["z1"][idx] - zb, 1e-3))
    k = (MAT.TILE_H - 1) / hm
    tex_b = k * vs * zz / v.fy
    tex_a = ty0 + k * (hm - vs * (v.h - zb)) - tex_b * v.cy
    return Pieces(col[idx], r0[idx], r1[idx], zz, h["cls"][idx], tex_u, tex_a, tex_b, h["nx"][idx], h["ny"][idx],
                  layer[idx])


def _disjoint_runs(pieces: Pieces, ids: np.ndarray, sel: np.ndarray, height: int):
    """The selected pieces' runs in column order, (col, r0, r1, id, prev_end, same): disjoint within each column by
    construction; should two ever overlap, the later one is trimmed rather than the frame lost (a negative run
    length). ``prev_end`` is where the runs above each one end, ``same`` whether it shares the column of the one
    before."""
    col, r0, r1, val = pieces.col[sel], pieces.r0[sel], pieces.r1[sel], ids[sel]
    order = np.lexsort((r0, col))
    col, r0, r1, val = col[order], r0[order], r1[order], val[order]
    same = np.zeros(len(col), bool)
    same[1:] = col[1:] == col[:-1]
    reach = np.maximum.accumulate(r1 + col * (height + 1)) - col * (height + 1)
    prev_end = np.where(same, np.concatenate([[0], reach[:-1]]), 0)
    r0 = np.maximum(r0, prev_end)
    r1 = np.maximum(r1, r0)
    return col, r0, r1, val, prev_end, same


def paint(pieces: Pieces, ids: np.ndarray, width: int, height: int) -> np.ndarray:
    """A (height, width) int32 map of piece ids, 0 where no piece is: where pieces of several layers cover a pixel,
    the larger id (``ids`` number floating layers above standing ones, nearer layers above farther ones).

    The standing layer is laid out column by column with one repeat (runs and the gaps between them); each
    floating layer, far to near, then overwrites its runs' pixels, which is the larger id winning since its ids
    are all larger than those of the layers painted before it. The map is built column-major and transposed."""
    standing = pieces.layer == 0
    if not standing.any():
        flat = np.zeros(width * height, np.int32)
    else:
        col, r0, r1, val, prev_end, same = _disjoint_runs(pieces, ids, standing, height)
        n = len(col)
        counts = np.bincount(col, minlength=width)
        before = np.cumsum(counts) - counts  # pieces in earlier columns
        k = np.arange(n) - before[col]  # index of a piece within its column
        base = 2 * before + np.arange(width)  # run index where each column starts
        vals = np.zeros(2 * n + width, np.int32)
        lens = np.zeros(2 * n + width, np.int64)
        gap_pos = base[col] + 2 * k
        lens[gap_pos] = r0 - prev_end
        vals[gap_pos + 1] = val
        lens[gap_pos + 1] = r1 - r0
        last_end = np.zeros(width, np.int64)
        ends = np.nonzero(np.append(~same[1:], True))[0]
        last_end[col[ends]] = r1[ends]
        lens[base + 2 * counts] = height - last_end
        flat = np.repeat(vals, lens)
    for layer in np.unique(pieces.layer[~standing])[::-1]:
        col, r0, r1, val, _, _ = _disjoint_runs(pieces, ids, pieces.layer == layer, height)
        lens = r1 - r0
        total = int(lens.sum())
        # every pixel of every run: the run's first pixel, plus its rank within the run
        first = np.repeat(col * height + r0 - (np.cumsum(lens) - lens), lens)
        flat[first + np.arange(total)] = np.repeat(val, lens)
    return cv2.transpose(flat.reshape(width, height))
