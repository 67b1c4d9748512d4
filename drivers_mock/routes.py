"""Routes through a region's street graph: walks along the left lane with rounded corners, as route points.

A route starts part-way along a street, drives through several junctions (never back the way it came, never the
same street twice) and ends part-way along another street. The lane centre line is offset to the left of each
street's centre line (traffic keeps left in Japan) by a quarter of the street width; corners are arcs of
``LEFT_TURN_RADIUS_M`` / ``RIGHT_TURN_RADIUS_M`` (a right turn crosses the oncoming lane, so it is wider). The
route points are that line resampled every ``ROUTE_POINT_SPACING_M`` metres, as the paper's routes are.

A set of routes for one region is accepted only if every route has at least one left and one right turn, the
routes' lengths lie in ``LENGTH_RANGE_M`` and no two routes share most of their streets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ROUTE_POINT_SPACING_M = 12.0
LEFT_TURN_RADIUS_M = 3.0
RIGHT_TURN_RADIUS_M = 5.0
LENGTH_RANGE_M = (200.0, 380.0)  # train-val routes (the paper's train-val drives average ~200 s at 1.25 m/s)
# Test routes are shorter: the paper's test drives average ~130 s; ours are ~80-110 s at 1.25 m/s, so that
# `deploy/run_all.sh --duration 120` drives one to the end and the online test (36 drives) stays affordable.
TEST_LENGTH_RANGE_M = (100.0, 140.0)
PATH_STEP_M = 1.0


@dataclass
class PlannedRoute:
    name: str
    nodes: list  # junctions passed, in order (the first and last edges are driven only in part)
    turns: list[str]  # "L", "R" or "S" at each junction
    path: np.ndarray  # (M, 2) lane centre line, PATH_STEP_M apart
    points: np.ndarray  # (N, 2) route points


def _unit(v):
    return v / np.linalg.norm(v)


def _left(d):
    return np.array([-d[1], d[0]])


def _turn(d_in, d_out) -> str:
    z = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    return "L" if z > 0.5 else ("R" if z < -0.5 else "S")


def lane_polyline(net, nodes: list, f0: float, f_end: float) -> tuple[np.ndarray, list[str]]:
    """Corner points of the left-lane line for a walk through ``nodes``: from fraction ``f0`` of the first edge to
    fraction ``f_end`` of the last one; returns (points, turn at each interior corner)."""
    pts = []
    turns = []
    segs = list(zip(nodes[:-1], nodes[1:]))
    lines = []  # (point on the lane line, direction) per edge
    for a, b in segs:
        pa, pb = net.node_xy(a), net.node_xy(b)
        d = _unit(pb - pa)
        st = net.street_of((a, b) if a <= b else (b, a))
        lines.append((pa + _left(d) * st.width / 4, d, pa, pb))
    p0, d0, pa, pb = lines[0]
    pts.append(p0 + d0 * f0 * np.linalg.norm(pb - pa))
    for (q1, d1, _, _), (q2, d2, _, _) in zip(lines[:-1], lines[1:]):
        t = _turn(d1, d2)
        turns.append(t)
        if t == "S":
            continue
        # intersection of two perpendicular lines q1 + s d1 and q2 + u d2
        A = np.array([d1, -d2]).T
        s, _ = np.linalg.solve(A, q2 - q1)
        pts.append(q1 + d1 * s)
    pe, de, pa, pb = lines[-1]
    pts.append(pe + de * f_end * np.linalg.norm(pb - pa))
    return np.array(pts), turns


def round_corners(corners: np.ndarray, turn_kinds: list[str], step: float = PATH_STEP_M) -> np.ndarray:
    """A polyline of right-angle corners with each corner replaced by an arc, sampled about ``step`` apart."""
    radii = [LEFT_TURN_RADIUS_M if k == "L" else RIGHT_TURN_RADIUS_M for k in turn_kinds]
    return fillet(corners, radii, step)


def fillet(corners: np.ndarray, radii: list[float], step: float = PATH_STEP_M) -> np.ndarray:
    """A polyline with each interior corner ``k`` replaced by an arc of radius ``radii[k - 1]`` tangent to both of
    its segments (turning left or right as the corner does), sampled about ``step`` apart. The caller keeps each
    arc's tangent length ``R tan(theta / 2)`` within its segments."""
    out = [corners[0]]
    prev = corners[0]
    for k in range(1, len(corners) - 1):
        c = corners[k]
        d_in, d_out = _unit(c - corners[k - 1]), _unit(corners[k + 1] - c)
        R = radii[k - 1]
        theta = math.acos(float(np.clip(np.dot(d_in, d_out), -1, 1)))
        T = R * math.tan(theta / 2)
        a, b = c - d_in * T, c + d_out * T
        out.extend(_line(prev, a, step)[1:])
        sign = 1 if d_in[0] * d_out[1] - d_in[1] * d_out[0] > 0 else -1
        centre = a + _left(d_in) * sign * R
        a0 = math.atan2(*(a - centre)[::-1])
        n = max(2, int(math.ceil(R * theta / step)))
        for i in range(1, n + 1):
            ang = a0 + sign * theta * i / n
            out.append(centre + R * np.array([math.cos(ang), math.sin(ang)]))
        prev = b
    out.extend(_line(prev, corners[-1], step)[1:])
    return np.array(out)


def _line(a, b, step):
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
    return [a + (b - a) * (i / n) for i in range(n + 1)]


def resample(path: np.ndarray, spacing: float = ROUTE_POINT_SPACING_M) -> np.ndarray:
    """Points at equal arc-length steps as close to ``spacing`` as divides the path evenly, both ends included
    (a 290 m route gets 24 gaps of 12.08 m)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(1, int(round(s[-1] / spacing)))
    marks = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(marks, s, path[:, 0]), np.interp(marks, s, path[:, 1])], axis=1)


def _walk(net, rng, target_len):
    """A random walk: a list of nodes, the start and end fractions along the first and last edges."""
    edges = sorted(net.edges)
    a, b = edges[int(rng.integers(len(edges)))]
    if rng.random() < 0.5:
        a, b = b, a
    nodes = [a, b]
    used = {(a, b) if a <= b else (b, a)}
    f0 = float(rng.uniform(0.25, 0.55))
    length = (1 - f0) * net.edge_length(a, b)
    while True:
        cur, prev = nodes[-1], nodes[-2]
        options = []
        for nb in net.neighbours(cur):
            e = (cur, nb) if cur <= nb else (nb, cur)
            if nb == prev or e in used:
                continue
            options.append(nb)
        if not options:
            return None
        nb = options[int(rng.integers(len(options)))]
        L = net.edge_length(cur, nb)
        used.add((cur, nb) if cur <= nb else (nb, cur))
        nodes.append(nb)
        if length + L >= target_len:
            f_end = float(np.clip((target_len - length) / L, 0.3, 0.7))
            return nodes, f0, f_end
        length += L


def plan_routes(net, count: int, rng: np.random.Generator, max_tries: int = 5000,
                length_range_m: tuple[float, float] = LENGTH_RANGE_M) -> list[PlannedRoute]:
    routes: list[PlannedRoute] = []
    edge_sets: list[set] = []
    for _ in range(max_tries):
        if len(routes) == count:
            break
        lo, hi = length_range_m
        # the length aimed at (the walk ends within a street of it); train-val keeps its original draw
        aim = (lo + 10, hi - 30) if length_range_m == LENGTH_RANGE_M else (lo + 5, hi - 10)
        w = _walk(net, rng, float(rng.uniform(*aim)))
        if w is None:
            continue
        nodes, f0, f_end = w
        path, turns = net.lane_path(nodes, f0, f_end)  # None: the walk's corners do not fit its streets
        if path is None or "L" not in turns or "R" not in turns:
            continue
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        if not lo <= length <= hi:
            continue
        es = {(a, b) if a <= b else (b, a) for a, b in zip(nodes[:-1], nodes[1:])}
        if any(len(es & o) / len(es | o) > 0.5 for o in edge_sets):
            continue
        if any(np.linalg.norm(r.path[0] - path[0]) < 25 for r in routes):
            continue
        edge_sets.append(es)
        routes.append(PlannedRoute(f"{net.name}_{len(routes) + 1:02d}", nodes, turns, path, resample(path)))
    if len(routes) < count:
        raise RuntimeError(f"could not plan {count} distinct routes in region {net.name} "
                           f"(got {len(routes)}); the street graph is too small")
    return routes
