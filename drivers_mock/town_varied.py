"""Varied towns: street networks that differ in layout, not only in what stands in them.

World seed 0 is the training town, the regular grid of ``drivers_mock.town``, and stays as it was. Every other seed
gets a network built here, on the same two regions and with the same block contents, routes and variation slots:

- a grid *topology* of 4-5 by 3-4 streets at uneven spacing (30-80 m between streets, plots of 12-84 m a side);
- junctions moved off the grid lines (up to 6 m), so streets run at an angle and crossings are not square;
- some streets bent into gentle curves, C- or S-shaped, up to 8 m off the straight line (radius 25 m or more), with
  straight ends at the junctions;
- one or two crossings staggered into two T-junctions 10-16 m apart (an offset crossing);
- some interior streets dropped (T-junctions; a footpath where the street was);
- its own width (5.5-7.5 m), sidewalks and verges for each street, changing part-way along a line now and then
  (a street narrower than 6 m parks on one side only);
- one block opened into a plaza, blocks too small to build on left as lawns with trees.

Streets are polylines about 1 m apart from junction to junction. The ground, the paint and the furniture follow
them, and a route's lane line is each street's centre line offset a quarter of its width to the left (traffic keeps
left), joined at junctions with the corner radii of ``drivers_mock.routes``.

Not built, and why: slopes (the renderer's ground pass and the depth of every pixel assume one ground plane, and
the WHILL mock a flat floor) and roundabouts (the route planner walks streets both ways; a one-way ring needs a
directed graph and turn rules of its own).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers_mock.routes import (LEFT_TURN_RADIUS_M, PATH_STEP_M, RIGHT_TURN_RADIUS_M, _left, _turn, _unit, fillet,
                                  resample)
from drivers_mock.town import CURB_M, ROUTES_PER_REGION, TownBuilder, _connected, _edge, _pt, _r

GENERATOR_VERSION = "v1"

LINE_STEP_M = 1.0  # spacing of a street's centre-line points
STUB_M = 12.0  # a curved street is straight this far from each junction, where lanes meet and paint stops
STRAIGHT_RADIUS_M = 10.0  # the lane's bend through a junction that it crosses at a slight angle
FOOTPATH_RESERVE_M = 2.1  # half the corridor a footpath keeps clear of buildings
MIN_BLOCK_M = 20.0  # a block narrower than this is a lawn, not a building plot
OFFSET_CROSSING_M = (5.0, 8.0)  # half the stagger of an offset crossing
MAX_NETWORK_DRAWS = 20
MIN_BEND_RADIUS_M = 25.0  # the tightest bend of a curved street's centre line
NARROW_M = 6.0  # a street narrower than this has roadside parking on one side only


@dataclass
class Section:
    """A street's cross-section: road width, and (left, right) sidewalk and verge widths, seen from its low node."""

    width: float
    sidewalk: tuple[float, float]
    verge: tuple[float, float]

    def reserve(self, side: int) -> float:
        """Half width of the corridor on one side (0 left, 1 right): road, curb, verge, sidewalk."""
        return self.width / 2 + CURB_M + self.verge[side] + self.sidewalk[side]

    @property
    def corridor(self) -> float:
        """The wider side's :meth:`reserve`: how far from the centre line the street reaches either way."""
        return max(self.reserve(0), self.reserve(1))


@dataclass
class Road:
    """One street (or footpath) between two junctions: its centre line from node ``a`` to node ``b`` (a < b)."""

    a: tuple
    b: tuple
    line: np.ndarray  # (K, 2)
    section: Section

    def __post_init__(self):
        self.s = _arc_length(self.line)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point, unit direction (a to b) and unit left normal at arc length ``t``."""
        t = float(np.clip(t, 0.0, self.length))
        i = min(int(np.searchsorted(self.s, t, side="right")) - 1, len(self.line) - 2)
        seg = self.line[i + 1] - self.line[i]
        L = float(np.linalg.norm(seg))
        f = (t - self.s[i]) / L if L > 0 else 0.0
        d = seg / L
        return self.line[i] + seg * f, d, _left(d)

    def offset(self, off: float, t0: float = 0.0, t1: float | None = None) -> np.ndarray:
        """The centre line offset ``off`` metres to the left (negative: right), between arc lengths t0 and t1."""
        return _offset(_sub(self.line, self.s, t0, self.length if t1 is None else t1), off)


def _offset(line: np.ndarray, off: float) -> np.ndarray:
    d = np.gradient(line, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return line + np.stack([-d[:, 1], d[:, 0]], axis=1) * off


def _sub(line: np.ndarray, s: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """The part of a polyline between arc lengths t0 < t1, its ends interpolated."""
    inner = line[(s > t0) & (s < t1)]
    ends = [np.array([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])]) for t in (t0, t1)]
    return np.vstack([ends[0], inner, ends[1]])


def _arc_length(line: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])


@dataclass
class StreetGraph:
    """The street network of one region: junctions anywhere, streets as polylines between them.

    It answers what ``drivers_mock.routes.plan_routes`` asks of a network (``edges``, ``neighbours``,
    ``edge_length``, ``lane_path``), as the grid's ``Network`` does. Nodes are grid indices ``(i, j)``, and
    ``(i, j, 1)`` for the second junction of an offset crossing."""

    name: str
    bounds: tuple[float, float, float, float]
    nodes: dict = field(default_factory=dict)
    roads: dict = field(default_factory=dict)  # (a, b) -> Road, the streets a vehicle drives
    footpaths: dict = field(default_factory=dict)  # (a, b) -> Road, where a street was dropped

    @property
    def edges(self) -> set:
        return set(self.roads)

    def node_xy(self, n) -> np.ndarray:
        return self.nodes[n]

    def neighbours(self, n) -> list:
        return sorted(b if a == n else a for a, b in self.roads if n in (a, b))

    def degree(self, n) -> int:
        return sum(1 for e in self.roads if n in e)

    def edge_length(self, a, b) -> float:
        return self.roads[_edge(a, b)].length

    def lane(self, a, b) -> np.ndarray:
        """The left-lane line driving from node a to node b."""
        road = self.roads[_edge(a, b)]
        line = road.line if (a, b) == (road.a, road.b) else road.line[::-1]
        return _offset(line, road.section.width / 4)

    def lane_path(self, nodes: list, f0: float, f_end: float) -> tuple[np.ndarray | None, list[str]]:
        """The lane line of a walk from fraction ``f0`` of its first street to ``f_end`` of its last, PATH_STEP_M
        apart, and its turn at each junction passed; the path is None when a corner does not fit in its
        streets' straight ends (the planner then draws another walk)."""
        lanes = [self.lane(a, b) for a, b in zip(nodes[:-1], nodes[1:])]
        s0, s1 = _arc_length(lanes[0]), _arc_length(lanes[-1])
        if len(lanes) == 1:
            return None, []
        lanes[0] = _sub(lanes[0], s0, f0 * s0[-1], s0[-1])
        lanes[-1] = _sub(lanes[-1], s1, 0.0, f_end * s1[-1])
        out = [lanes[0]]
        turns = []
        for k in range(1, len(lanes)):
            l_in, l_out = out[-1], lanes[k]
            d_in = _unit(l_in[-1] - l_in[-3 if len(l_in) > 2 else 0])
            d_out = _unit(l_out[2 if len(l_out) > 2 else -1] - l_out[0])
            turn = _turn(d_in, d_out)
            turns.append(turn)
            z = float(d_in[0] * d_out[1] - d_in[1] * d_out[0])
            if abs(z) < 0.05:  # (nearly) parallel: a straight join of the two lanes
                c = None
                keep_in = l_in[np.dot(l_in - l_in[-1], d_in) < -2.0]
                keep_out = l_out[np.dot(l_out - l_out[0], d_out) > 2.0]
            else:
                # the corner where the two lane lines meet, rounded with the radius of its kind
                s, _ = np.linalg.solve(np.array([d_in, -d_out]).T, l_out[0] - l_in[-1])
                c = l_in[-1] + d_in * s
                R = {"L": LEFT_TURN_RADIUS_M, "R": RIGHT_TURN_RADIUS_M}.get(turn, STRAIGHT_RADIUS_M)
                theta = math.acos(float(np.clip(np.dot(d_in, d_out), -1, 1)))
                T = R * math.tan(theta / 2) + 0.5
                keep_in = l_in[np.dot(l_in - c, d_in) < -T]
                keep_out = l_out[np.dot(l_out - c, d_out) > T]
            if len(keep_in) < 2 or len(keep_out) < 2:
                return None, turns
            # the kept parts must be the straight ends next to the corner, not points beyond a bend
            if np.linalg.norm(keep_in[-1] - l_in[-1]) > 20 or np.linalg.norm(keep_out[0] - l_out[0]) > 20:
                return None, turns
            joint = [keep_in[-1], keep_out[0]] if c is None else fillet(np.array([keep_in[-1], c, keep_out[0]]),
                                                                      [R], PATH_STEP_M)
            out[-1] = keep_in[:-1]
            out.append(np.asarray(joint))
            out.append(keep_out[1:])
        path = np.vstack([p for p in out if len(p)])
        keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-3])
        return resample(path[keep], PATH_STEP_M), turns


def _bend_m(line: np.ndarray) -> float:
    """How far a centre line leaves the chord between its ends."""
    return float(np.max(np.abs((line - line[0]) @ _left(_unit(line[-1] - line[0])))))


def _thinned(line: np.ndarray) -> list:
    """Every other point of a centre line and its end: the ground drawn along it, at half the points."""
    return line[::2].tolist() + [line[-1]]


def _circle(c, r, n=24) -> list:
    return [(c[0] + r * math.cos(a), c[1] + r * math.sin(a)) for a in np.linspace(0, 2 * math.pi, n, endpoint=False)]


class VariedTownBuilder(TownBuilder):
    """``drivers_mock.town.TownBuilder`` with a varied street network; blocks' contents and everything outside the
    regions are the grid town's."""

    GENERATOR = f"drivers_mock.town_varied {GENERATOR_VERSION}"

    def __init__(self, seed: int):
        super().__init__(seed)
        self.planned: dict[str, list] = {}  # region -> its routes, planned as soon as its network is drawn
        self.blocks: list[tuple[str, str, tuple]] = []  # (region, what was built, rect), for pictures and tests

    # -- the street network --------------------------------------------------------------------------------------
    def _section(self, main: bool) -> Section:
        st = self._street("v", 0.0, main)  # the grid town's draw of widths, sidewalks and verges
        return Section(st.width, st.sidewalk, st.verge)

    def _network(self, name, bounds) -> StreetGraph:
        """A network whose routes can be planned: a draw whose streets do not give the region its routes of the
        right lengths and turns (a small region's graph can be too small) is drawn again."""
        for _ in range(MAX_NETWORK_DRAWS):
            g = self._draw_network(name, bounds)
            try:
                self.planned[name] = TownBuilder._routes(self, g)
            except RuntimeError:
                continue
            return g
        raise RuntimeError(f"world seed {self.seed}: no street network of region {name} in {MAX_NETWORK_DRAWS} "
                           f"draws gave its {ROUTES_PER_REGION[name]} routes")

    def _routes(self, net: StreetGraph) -> list:
        return self.planned[net.name]

    def _draw_network(self, name, bounds) -> StreetGraph:
        rng = self.rng
        x0, y0, x1, y1 = bounds
        pad = 14.0  # the perimeter street's outer sidewalk stays inside the region
        nx, ny = int(rng.integers(4, 6)), int(rng.integers(3, 5))
        wx, wy = rng.uniform(0.6, 1.4, nx - 1), rng.uniform(0.6, 1.4, ny - 1)
        xs = x0 + pad + np.concatenate([[0], np.cumsum(wx / wx.sum() * (x1 - x0 - 2 * pad))])
        ys = y0 + pad + np.concatenate([[0], np.cumsum(wy / wy.sum() * (y1 - y0 - 2 * pad))])
        g = StreetGraph(name, bounds)
        for i in range(nx):
            for j in range(ny):
                # perimeter junctions stay on the perimeter line; interior ones move off the grid
                dx = 0.0 if i in (0, nx - 1) else float(rng.uniform(-6, 6))
                dy = 0.0 if j in (0, ny - 1) else float(rng.uniform(-6, 6))
                g.nodes[(i, j)] = np.array([xs[i] + dx, ys[j] + dy])
        main_v = {0, nx - 1, int(rng.integers(1, nx - 1))}
        main_h = {0, ny - 1, int(rng.integers(1, ny - 1))}
        line_style = {("v", i): self._section(i in main_v) for i in range(nx)}
        line_style.update({("h", j): self._section(j in main_h) for j in range(ny)})
        # edges as (a, b, grid line, perimeter?) before they get their shapes
        edges = []
        for i in range(nx):
            for j in range(ny):
                if i + 1 < nx:
                    edges.append(((i, j), (i + 1, j), ("h", j), j in (0, ny - 1)))
                if j + 1 < ny:
                    edges.append(((i, j), (i, j + 1), ("v", i), i in (0, nx - 1)))
        edges = self._offset_crossings(g, edges, nx, ny)
        for a, b, key, perimeter in edges:
            sec = line_style[key]
            if rng.random() < 0.2:  # the street changes part-way along its line
                sec = self._section(rng.random() < 0.4)
            if key[0] == "h":  # seen from the low (west) node, left is north: the line's high side
                sec = Section(sec.width, sec.sidewalk[::-1], sec.verge[::-1])
            g.roads[(a, b)] = Road(a, b, self._shape(g.nodes[a], g.nodes[b], perimeter, g), sec)
        if max(_bend_m(r.line) for r in g.roads.values()) < 2.0:  # no draw bent a street: bend the longest inner one
            inner = {(a, b) for a, b, _, perimeter in edges if not perimeter}
            r = max((g.roads[e] for e in sorted(inner)), key=lambda r: r.length)
            g.roads[(r.a, r.b)] = Road(r.a, r.b, self._shape(g.nodes[r.a], g.nodes[r.b], False, g, bend=True),
                                       r.section)
        self._drop_streets(g, nx, ny)
        return g

    def _offset_crossings(self, g: StreetGraph, edges, nx, ny):
        """Staggers one or two interior crossings: the cross street meets the through street at two junctions."""
        rng = self.rng
        inner = [(i, j) for i in range(1, nx - 1) for j in range(1, ny - 1)]
        if not inner:
            return edges
        picks = rng.permutation(len(inner))[: int(rng.integers(1, 3))]
        for k in sorted(int(p) for p in picks):
            n = inner[k]
            i, j = n
            if any(abs(n[0] - m[0]) + abs(n[1] - m[1]) == 1 for m in g.nodes if len(m) == 3):
                continue  # never two staggered crossings side by side
            through = "v" if rng.random() < 0.5 else "h"
            lo, hi = ((i, j - 1), (i, j + 1)) if through == "v" else ((i - 1, j), (i + 1, j))
            u = _unit(g.nodes[hi] - g.nodes[lo])
            half = float(rng.uniform(*OFFSET_CROSSING_M))
            p = g.nodes[n].copy()
            second = (i, j, 1)
            g.nodes[n], g.nodes[second] = p - u * half, p + u * half
            flip = rng.random() < 0.5  # which side of the cross street meets the first junction
            out = []
            for a, b, key, per in edges:
                if n not in (a, b):
                    out.append((a, b, key, per))
                    continue
                other = b if a == n else a
                if key[0] == through:  # the through street: lo..n stays, n..hi moves to the second junction
                    if other == hi:
                        out.append((*sorted((second, other)), key, per))
                    else:
                        out.append((a, b, key, per))
                else:
                    low_side = other < n
                    to_second = low_side == flip
                    m = second if to_second else n
                    out.append((*sorted((m, other)), key, per))
            out.append((n, second, (through, i if through == "v" else j), False))
            edges = out
        return edges

    def _shape(self, pa, pb, perimeter: bool, g: StreetGraph, bend: bool | None = None) -> np.ndarray:
        """A street's centre line: straight, or a C or S bend between straight ends (``bend``: whether; None:
        at random, for about a third of the streets long enough)."""
        rng = self.rng
        L = float(np.linalg.norm(pb - pa))
        n = max(2, int(math.ceil(L / LINE_STEP_M)))
        u = np.linspace(0.0, 1.0, n + 1)
        line = pa + (pb - pa) * u[:, None]
        if L < 2 * STUB_M + 18 or not (bend if bend is not None else rng.random() <= 0.35):
            return line
        left = _left((pb - pa) / L)
        v = np.clip((u * L - STUB_M) / (L - 2 * STUB_M), 0.0, 1.0)
        if perimeter:  # bend inward only, so the street keeps inside its region
            centre = np.mean([g.bounds[:2], g.bounds[2:]], axis=0)
            inward = 1.0 if np.dot(centre - pa, left) > 0 else -1.0
            amp = inward * float(rng.uniform(3.0, 6.0))
            profile = np.sin(math.pi * v) ** 2
        elif rng.random() < 0.5:
            amp = float(rng.choice([-1, 1]) * rng.uniform(3.0, 8.0))
            profile = np.sin(math.pi * v) ** 2
        else:  # S bend: one way, then the other
            amp = float(rng.choice([-1, 1]) * rng.uniform(3.0, 6.0))
            profile = np.sin(2 * math.pi * v) * np.sin(math.pi * v) / 0.77
        # a radius of curvature of MIN_BEND_RADIUS_M at least: the profile's sharpest bend, per metre of amplitude
        k = float(np.max(np.abs(np.gradient(np.gradient(profile, u * L), u * L))))
        amp = float(np.sign(amp) * min(abs(amp), 1.0 / (MIN_BEND_RADIUS_M * max(k, 1e-9))))
        return line + left * (amp * profile)[:, None]

    def _drop_streets(self, g: StreetGraph, nx, ny):
        """Drops up to three interior streets (keeping every junction on a loop); footpaths take their place."""
        rng = self.rng
        interior = [e for e in sorted(g.roads) if len(e[0]) == 2 and len(e[1]) == 2
                    and not (e[0][0] == e[1][0] in (0, nx - 1) or e[0][1] == e[1][1] in (0, ny - 1))]
        dropped = 0
        for k in rng.permutation(len(interior)):
            e = interior[int(k)]
            if dropped >= 3:
                break
            if rng.random() < 0.5 and g.degree(e[0]) > 2 and g.degree(e[1]) > 2:
                road = g.roads.pop(e)
                if _connected(g):
                    g.footpaths[e] = road
                    dropped += 1
                else:
                    g.roads[e] = road

    # -- blocks ------------------------------------------------------------------------------------------------------
    def _blocks(self, g: StreetGraph):
        rng = self.rng
        nx = 1 + max(n[0] for n in g.nodes)
        ny = 1 + max(n[1] for n in g.nodes)
        kinds = ["buildings"] * 5 + ["park"] * 2 + ["parking"] * 2 + ["field", "compound"]
        pts, res = self._corridors(g)
        plaza_at = (int(rng.integers(nx - 1)), int(rng.integers(ny - 1)))
        for i in range(nx - 1):
            for j in range(ny - 1):
                corners = [g.nodes[m] for m in g.nodes if m[:2] in ((i, j), (i + 1, j), (i, j + 1), (i + 1, j + 1))]
                mx, my = np.mean(corners, axis=0)
                west = max(c[0] for c in corners if c[0] < mx)
                east = min(c[0] for c in corners if c[0] > mx)
                south = max(c[1] for c in corners if c[1] < my)
                north = min(c[1] for c in corners if c[1] > my)
                rect = _fit_rect([west, south, east, north], pts, res)
                if rect is None:
                    continue
                bx0, by0, bx1, by1 = rect
                small = bx1 - bx0 < MIN_BLOCK_M or by1 - by0 < MIN_BLOCK_M
                kind = kinds[int(rng.integers(len(kinds)))]
                if (i, j) == plaza_at and not small:
                    kind = "plaza"
                elif small:
                    kind = "lawn"
                elif kind == "parking" and min(bx1 - bx0, by1 - by0) < 26:
                    kind = "buildings"  # a lot needs its rows of bays and a driveway
                self.blocks.append((g.name, kind, rect))
                getattr(self, f"_block_{kind}")(rect)
        for e in sorted(g.footpaths):
            road = g.footpaths[e]
            self.area("sidewalk", "brick_paving", line=_thinned(road.line), width=3.0)
            for t in np.arange(12, road.length - 10, 11.0):
                p, _, n = road.at(t)
                for s in (-1, 1):
                    self._tree(*(p + n * s * 3.2))

    @staticmethod
    def _corridors(g: StreetGraph) -> tuple[np.ndarray, np.ndarray]:
        """Every street's and footpath's centre-line points, and how far from each a block must keep."""
        pts, res = [], []
        for road in g.roads.values():
            pts.append(road.line)
            res.append(np.full(len(road.line), road.section.corridor + 0.6))
        for road in g.footpaths.values():
            pts.append(road.line)
            res.append(np.full(len(road.line), FOOTPATH_RESERVE_M + 0.6))
        return np.vstack(pts), np.concatenate(res)

    def _block_lawn(self, b):
        """A plot too small to build on: grass and a few trees."""
        x0, y0, x1, y1 = b
        for p in self._scatter((x0 + 1.5, y0 + 1.5, x1 - 1.5, y1 - 1.5), int(self.rng.integers(1, 5)), 5.0):
            self._tree(*p)

    def _block_plaza(self, b):
        """An open square: paving, planters and trees round its edge, lights, people standing about."""
        rng = self.rng
        x0, y0, x1, y1 = b
        self.area("sidewalk", "tiles", rect=b)
        c = ((x0 + x1) / 2, (y0 + y1) / 2)
        r = min(x1 - x0, y1 - y0) * float(rng.uniform(0.12, 0.2))
        self.area("vegetation", "flowerbed", polygon=_circle(c, r))
        self.obj("tree", at=c, trunk_radius=0.25, crown_radius=float(min(r, 3.5)), crown_base=3.0,
                 crown_top=float(rng.uniform(8.0, 10.0)), style=int(rng.integers(3)))
        for k in range(int(rng.integers(4, 9))):
            a = 2 * math.pi * k / 8 + float(rng.uniform(-0.2, 0.2))
            q = (c[0] + (r + 2.5) * math.cos(a), c[1] + (r + 2.5) * math.sin(a))
            self.obj("bush", at=q, radius=0.6, height=float(rng.uniform(0.6, 0.9)))
        for t in np.arange(x0 + 4, x1 - 3, 9.0):
            for y in (y0 + 2.0, y1 - 2.0):
                self._tree(t, y)
        for q in ((x0 + 1.5, y0 + 1.5), (x1 - 1.5, y0 + 1.5), (x0 + 1.5, y1 - 1.5), (x1 - 1.5, y1 - 1.5)):
            self.obj("pole", at=q, radius=0.08, height=float(rng.uniform(4.5, 5.5)), style=0)
        for p in self._scatter((x0 + 4, y0 + 4, x1 - 4, y1 - 4), int(rng.integers(6, 14)), 2.5,
                               avoid=[(c[0] - r - 3.5, c[1] - r - 3.5, c[0] + r + 3.5, c[1] + r + 3.5)], margin=0.5):
            self.person_slots.append({"at": _pt(*p), "yaw_deg": _r(float(rng.uniform(0, 360)))})

    # -- streets: ground, paint, furniture and variation slots ----------------------------------------------------
    def _streets(self, g: StreetGraph):
        rng = self.rng
        nodes = sorted(n for n in g.nodes if g.degree(n) > 0)
        roads = [g.roads[e] for e in sorted(g.roads)]
        # sidewalks and curbs first, then the junctions' paving, then roads and junctions on top
        for road in roads:
            self._road_sides(road)
        for n in nodes:
            secs = [g.roads[_edge(n, m)].section for m in g.neighbours(n)]
            if any(max(s.sidewalk) > 0 for s in secs):
                rad = max(s.corridor for s in secs)
                self.area("sidewalk", "tiles", polygon=_circle(g.nodes[n], rad))
            else:
                self.area("sidewalk", "curb", polygon=_circle(g.nodes[n], max(s.width for s in secs) / 2 + 1.2))
        for road in roads:
            self.area("road", "asphalt", line=_thinned(road.line), width=road.section.width)
            if rng.random() < 0.3 and road.length > 30:  # a patch of older, lighter asphalt
                t = float(rng.uniform(8, road.length - 20))
                patch = road.offset(-road.section.width * 0.2, t, min(road.length - 8, t + rng.uniform(5, 12)))
                self.area("road", "asphalt_old", line=patch, width=road.section.width * 0.6)
        for n in nodes:
            w = max(g.roads[_edge(n, m)].section.width for m in g.neighbours(n))
            self.area("road", "asphalt", polygon=_circle(g.nodes[n], w / 2 + 0.8))
        four_way = [n for n in nodes if g.degree(n) == 4]
        signal = four_way[int(rng.integers(len(four_way)))] if four_way else None
        for road in roads:
            self._road_paint(g, road)
        for n in nodes:
            self._junction_furniture(g, n, signal=(n == signal))
        for road in roads:
            self._road_furniture(g, road)

    @staticmethod
    def _ends(g: StreetGraph, road: Road, reserve: bool) -> tuple[float, float]:
        """How far from each end the junction reaches along a street: the other streets' half widths (or their
        whole corridors, ``reserve``)."""
        out = []
        for n in (road.a, road.b):
            others = [g.roads[_edge(n, m)].section for m in g.neighbours(n) if _edge(n, m) != (road.a, road.b)]
            if not others:
                out.append(0.0)
            elif reserve:
                out.append(max(s.corridor for s in others))
            else:
                out.append(max(s.width for s in others) / 2)
        return out[0], road.length - out[1]

    def _road_sides(self, road: Road):
        sec = road.section
        for sign, side in ((1, 0), (-1, 1)):
            r = sec.width / 2
            self.area("sidewalk", "curb", line=road.offset(sign * (r + CURB_M / 2)), width=CURB_M)
            sw = sec.sidewalk[side]
            if sw > 0:
                o = r + CURB_M + sec.verge[side] + sw / 2
                self.area("sidewalk", "tiles" if sec.width > 6.2 else "concrete", line=road.offset(sign * o), width=sw)

    def _road_paint(self, g: StreetGraph, road: Road):
        sec = road.section
        ta, tb = self._ends(g, road, reserve=False)
        c0, c1 = ta + 3.5, tb - 3.5
        if c1 - c0 > 6:
            if sec.width >= 6.5:  # centre line and edge lines
                self.paint("white", line=road.offset(0.0, c0, c1), width=0.15)
                for s in (-1, 1):
                    self.paint("white", line=road.offset(s * (sec.width / 2 - 0.3), c0, c1), width=0.15)
            elif sec.width >= 6.0:  # a dashed centre line, one marking per dash so that it follows a bend
                for t in np.arange(c0, c1 - 1.0, 6.0):
                    self.paint("white", line=road.offset(0.0, t, min(c1, t + 3.0)), width=0.12)
        if road.length < 20:
            return  # the short link of an offset crossing: no stop lines inside it
        # stop lines across the lane that approaches each end (keeping left, the lane toward b is on the left)
        for t, lane_sign in ((ta + 3.0, -1), (tb - 3.0, 1)):
            p, _, n = road.at(t)
            self.paint("white", line=[p, p + n * lane_sign * (sec.width / 2 - 0.2)], width=0.35)

    def _junction_furniture(self, g: StreetGraph, node, signal: bool):
        rng = self.rng
        deg = g.degree(node)
        crosswalks = deg >= 3 and (signal or rng.random() < 0.45)
        for m in g.neighbours(node):
            road = g.roads[_edge(node, m)]
            sec = road.section
            from_a = node == road.a
            ta, tb = self._ends(g, road, reserve=False)
            jr = ta if from_a else road.length - tb
            if road.length < 20:
                continue
            if crosswalks:
                t0, t1 = jr + 0.6, jr + 3.6
                p0, d, n = _away_from(road, from_a, t0)
                for s in np.arange(-sec.width / 2 + 0.5, sec.width / 2 - 0.4, 0.9):
                    q = p0 + n * (s + 0.225)
                    self.paint("white", line=[q, q + d * (t1 - t0)], width=0.45)
                for side in (-1, 1):  # people waiting to cross
                    q = p0 + d * 1.5 + n * side * (sec.width / 2 + CURB_M + 0.8)
                    self.person_slots.append({"at": _pt(*q),
                                              "yaw_deg": _r(math.degrees(math.atan2(-side * n[1], -side * n[0])))})
            p, d, n = _away_from(road, from_a, jr + 0.7)
            q = p + n * (sec.width / 2 + CURB_M + 0.5)  # the kerb of the lane that leaves the junction here
            if signal:  # facing the traffic that crosses the junction toward it
                self.obj("traffic_light", at=q, yaw_deg=math.degrees(math.atan2(-d[1], -d[0])),
                         height=float(rng.uniform(2.8, 3.2)))
            elif rng.random() < 0.3:
                self.obj("traffic_sign", at=q, yaw_deg=float(rng.choice([0, 90, 180, 270])),
                         height=float(rng.uniform(2.0, 2.4)), style=int(rng.integers(4)))

    def _road_furniture(self, g: StreetGraph, road: Road):
        rng = self.rng
        sec = road.section
        L = road.length
        ra, rb = self._ends(g, road, reserve=True)
        ta, tb = ra + 1.0, rb - 1.0
        light_side = int(rng.integers(2))
        utility = rng.random() < 0.45
        # a narrow street has parking on one side only: two cars face to face would leave no way between them
        parking_sides = (0, 1) if sec.width >= NARROW_M else (int(rng.integers(2)),)
        for k, (sgn, side) in enumerate(((1, 0), (-1, 1))):
            edge_off = sec.width / 2 + CURB_M
            vg, sw = sec.verge[side], sec.sidewalk[side]
            put = _beside(road, sgn)
            if k == light_side:  # street lights on one side, at the outer edge of the verge or sidewalk
                off = edge_off + (vg / 2 if vg > 0 else (sw - 0.35 if sw > 0 else 0.5))
                for t in np.arange(ta + 4, tb - 2, float(rng.uniform(24, 30))):
                    self.obj("pole", at=put(t, off)[0], radius=0.08, height=float(rng.uniform(5.5, 7.0)), style=0)
            elif utility:
                off = edge_off + (vg / 2 if vg > 0 else (sw - 0.3 if sw > 0 else 0.45))
                for t in np.arange(ta + 10, tb - 2, float(rng.uniform(28, 34))):
                    self.obj("pole", at=put(t, off)[0], radius=0.16, height=float(rng.uniform(9.5, 11.5)), style=1)
            if vg >= 1.0:
                for t in np.arange(ta + 7, tb - 4, float(rng.uniform(8, 11))):
                    if rng.random() < 0.85:
                        self.obj("tree", at=put(t, edge_off + vg / 2)[0], trunk_radius=0.14,
                                 crown_radius=float(rng.uniform(1.3, 2.0)), crown_base=float(rng.uniform(2.4, 3.0)),
                                 crown_top=float(rng.uniform(5.0, 7.5)), style=int(rng.integers(3)))
            for t in np.arange(ta + 4, tb - 2, 11.0):  # people on the sidewalk, or at the road's edge
                t_j = float(np.clip(t + rng.uniform(-3, 3), 0, L))
                if sw > 0:
                    p, _ = put(t_j, edge_off + vg + sw / 2)
                    self.person_slots.append({"at": _pt(*p), "yaw_deg": _r(float(rng.uniform(0, 360)))})
                elif rng.random() < 0.4:
                    p, d = put(t_j, sec.width / 2 - 0.45)
                    along = math.degrees(math.atan2(d[1], d[0])) + (180 if rng.random() < 0.5 else 0)
                    self.person_slots.append({"at": _pt(*p), "yaw_deg": _r(along),
                                              "kinds": ["person", "rider"], "jitter_m": 0.15})
            # roadside parking places along the curb, away from junctions, facing the traffic of their lane
            for t in np.arange(ra + 12, rb - 12, 7.5) if side in parking_sides else ():
                p, d = put(t, sec.width / 2 - 0.2 - 0.9)
                heading = d if sgn > 0 else -d
                self.car_slots.append({"center": _pt(*p),
                                       "yaw_deg": _r(math.degrees(math.atan2(heading[1], heading[0]))),
                                       "kinds": ["car", "car", "car", "car", "truck", "motorcycle"]})


def _away_from(road: Road, from_a: bool, t: float):
    """Point, direction away from the junction at one end of a street (``from_a``: its node a) and that
    direction's left normal, ``t`` metres from that end."""
    p, d, n = road.at(t if from_a else road.length - t)
    return (p, d, n) if from_a else (p, -d, -n)


def _beside(road: Road, sign: int):
    """``put(t, off)``: the point ``off`` metres to one side of a street (sign 1 left, -1 right) ``t`` metres
    along it, and the street's direction there."""
    def put(t: float, off: float):
        p, d, n = road.at(t)
        return p + n * sign * off, d
    return put


def _fit_rect(rect, pts: np.ndarray, res: np.ndarray):
    """Shrinks ``rect`` (x0, y0, x1, y1) until every corridor point lies at least its reserve outside it: each point
    inside pushes the side it lies toward, seen from the rect's centre. None when too little is left."""
    x0, y0, x1, y1 = (float(v) for v in rect)
    for _ in range(8):
        if x1 - x0 <= 4 or y1 - y0 <= 4:
            return None
        inside = (pts[:, 0] > x0 - res) & (pts[:, 0] < x1 + res) & (pts[:, 1] > y0 - res) & (pts[:, 1] < y1 + res)
        if not inside.any():
            return (x0, y0, x1, y1)
        p, r = pts[inside], res[inside]
        dx = (p[:, 0] - (x0 + x1) / 2) / ((x1 - x0) / 2)
        dy = (p[:, 1] - (y0 + y1) / 2) / ((y1 - y0) / 2)
        across = np.abs(dx) >= np.abs(dy)  # toward the west or east side rather than the south or north
        west, east, south, north = across & (dx < 0), across & (dx >= 0), ~across & (dy < 0), ~across & (dy >= 0)
        if west.any():
            x0 = max(x0, float(np.max(p[west, 0] + r[west])))
        if east.any():
            x1 = min(x1, float(np.min(p[east, 0] - r[east])))
        if south.any():
            y0 = max(y0, float(np.max(p[south, 1] + r[south])))
        if north.any():
            y1 = min(y1, float(np.min(p[north, 1] - r[north])))
    return None
