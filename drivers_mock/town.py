"""Procedural town: a seed in, a world file (a dict, see ``drivers_mock.world``) out.

The town imitates the paper's experiment area, a university campus: two separate regions (train-val to the west,
test to the east, a park strip between them), each a grid of campus roads around blocks of buildings, lawns,
parks, parking lots, sports fields and walled compounds, with sidewalks, grass verges, street trees, street
lights, utility poles, signs, a signalised crossing, crosswalks and road paint. Roadside parking places and places
where people stand are written as *variation slots*: each run fills some of them (``drivers_mock.scene``), so
three test runs meet different obstacles, as the paper's three test days did.

Routes are walks through the region's street graph along the left lane (traffic keeps left in Japan), with
rounded corners and both left and right turns, resampled to route points 12 m apart.

This grid is world seed 0's, the training town's; every other seed's streets come from ``drivers_mock.town_varied``
(``layout_for_seed``), and ``generate(seed, layout)`` makes either for any seed.

Everything comes from one ``numpy.random.Generator`` seeded with the world seed, so a seed always gives the same
file. ``GENERATOR_VERSION`` names the algorithm in the cache path: change it when the output of a seed changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers_mock import materials as MAT
from drivers_mock.geo import GeoOrigin
from drivers_mock.primitives import compile_objects
from drivers_mock.routes import LENGTH_RANGE_M, TEST_LENGTH_RANGE_M, lane_polyline, plan_routes, round_corners
from drivers_mock.world import FORMAT, VERSION

GENERATOR_VERSION = "t3"  # t3: shorter test routes

# World (0, 0) lies just south-west of Toyohashi University of Technology, where the paper's data were recorded.
ORIGIN = {"lat_deg": 34.6995, "lon_deg": 137.4050, "alt_m": 32.0}
# Geomagnetic field there (IGRF, rounded): what the mock magnetometer measures.
MAGNETIC = {"declination_deg": -7.6, "inclination_deg": 48.9, "total_uT": 46.9}

MARGIN_M = 32.0
REGION_W, REGION_H, GAP_M = 236.0, 184.0, 48.0
CELL_M = 0.1
CURB_M = 0.2
ROUTES_PER_REGION = {"trainval": 12, "test": 6}


def _r(v: float) -> float:
    return round(float(v), 3)


def _pt(x: float, y: float) -> list[float]:
    return [_r(x), _r(y)]


def _rect(x0, y0, x1, y1) -> list[float]:
    return [_r(min(x0, x1)), _r(min(y0, y1)), _r(max(x0, x1)), _r(max(y0, y1))]


@dataclass
class Street:
    """A straight street line of a region: vertical ('v', at x = pos) or horizontal ('h', at y = pos)."""

    axis: str
    pos: float
    width: float
    sidewalk: tuple[float, float]  # (low side, high side) widths; low = west / south
    verge: tuple[float, float]

    def reserve(self, side: int) -> float:
        """Half width of the corridor on one side (0 low, 1 high): road, curb, verge, sidewalk."""
        return self.width / 2 + CURB_M + self.verge[side] + self.sidewalk[side]


@dataclass
class Network:
    """The street graph of one region: nodes (i, j) at (xs[i], ys[j]), edges between grid neighbours."""

    name: str
    bounds: tuple[float, float, float, float]
    vstreets: list[Street]
    hstreets: list[Street]
    edges: set[tuple[tuple[int, int], tuple[int, int]]] = field(default_factory=set)

    def node_xy(self, n: tuple[int, int]) -> np.ndarray:
        return np.array([self.vstreets[n[0]].pos, self.hstreets[n[1]].pos])

    def street_of(self, e) -> Street:
        (i0, j0), (i1, j1) = e
        return self.hstreets[j0] if j0 == j1 else self.vstreets[i0]

    def neighbours(self, n) -> list[tuple[int, int]]:
        out = []
        for e in self.edges:
            if n in e:
                out.append(e[0] if e[1] == n else e[1])
        return sorted(out)

    def degree(self, n) -> int:
        return sum(1 for e in self.edges if n in e)

    def edge_length(self, a, b) -> float:
        return float(np.linalg.norm(self.node_xy(b) - self.node_xy(a)))

    def lane_path(self, nodes: list, f0: float, f_end: float) -> tuple[np.ndarray, list[str]]:
        """The left-lane line of a walk (``drivers_mock.routes``) and its turn at each junction passed."""
        corners, turns = lane_polyline(self, nodes, f0, f_end)
        return round_corners(corners, [t for t in turns if t != "S"]), turns


def _edge(a, b):
    return (a, b) if a <= b else (b, a)


class TownBuilder:
    GENERATOR = f"drivers_mock.town {GENERATOR_VERSION}"  # the world file's "generator"

    def __init__(self, seed: int):
        self.seed = seed
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x70E1]))
        self.ground: list[dict] = []
        self.markings: list[dict] = []
        self.objects: list[dict] = []
        self.car_slots: list[dict] = []
        self.person_slots: list[dict] = []
        self.networks: list[Network] = []

    # -- output helpers ------------------------------------------------------------------------------------------
    def area(self, cls: str, material: str, rect=None, polygon=None, line=None, width=None):
        g: dict = {"class": cls, "material": material}
        if rect is not None:
            g["rect"] = _rect(*rect)
        elif polygon is not None:
            g["polygon"] = [_pt(*p) for p in polygon]
        else:
            g["line"] = [_pt(*p) for p in line]
            g["width"] = _r(width)
        self.ground.append(g)

    def paint(self, color: str, rect=None, line=None, width=None, dash=None):
        m: dict = {"color": color}
        if rect is not None:
            m["rect"] = _rect(*rect)
        else:
            m["line"] = [_pt(*p) for p in line]
            m["width"] = _r(width)
            if dash:
                m["dash"] = [_r(dash[0]), _r(dash[1])]
        self.markings.append(m)

    def barrier(self, kind: str, a, b, height: float, style: int, thickness: float | None = None):
        """A wall or fence from a to b, with its footprint on the ground grid."""
        t = thickness or (0.2 if kind == "wall" else 0.06)
        self.obj(kind, **{"from": a, "to": b}, height=float(height), thickness=t, style=style)
        self.area(kind, kind, line=[a, b], width=max(t, 0.1))

    def obj(self, kind: str, **kw):
        o = {"kind": kind}
        for k, v in kw.items():
            if isinstance(v, (tuple, list, np.ndarray)):
                o[k] = [_r(a) for a in v]
            elif isinstance(v, float):
                o[k] = _r(v)
            else:
                o[k] = v
        self.objects.append(o)
        return o

    # -- the whole town ----------------------------------------------------------------------------------------------
    def build(self) -> dict:
        W = 2 * MARGIN_M + 2 * REGION_W + GAP_M
        H = 2 * MARGIN_M + REGION_H
        self.area("terrain", "grass", rect=(0, 0, W, H))
        regions = {
            "trainval": (MARGIN_M, MARGIN_M, MARGIN_M + REGION_W, MARGIN_M + REGION_H),
            "test": (MARGIN_M + REGION_W + GAP_M, MARGIN_M, MARGIN_M + 2 * REGION_W + GAP_M, MARGIN_M + REGION_H),
        }
        self._surroundings(W, H, regions)
        for name, bounds in regions.items():
            net = self._network(name, bounds)
            self.networks.append(net)
            self._blocks(net)
            self._streets(net)
        routes = []
        origin = GeoOrigin(**ORIGIN)
        for net in self.networks:
            for r in self._routes(net):
                latlon = origin.to_latlon(r.points)
                routes.append({
                    "name": r.name, "region": net.name,
                    "points": [[round(float(a), 9), round(float(b), 9)] for a, b in latlon],
                    "path": [_pt(*p) for p in r.path],
                    "turns": r.turns,
                })
        return {
            "format": FORMAT, "version": VERSION, "seed": self.seed,
            "generator": self.GENERATOR,
            "origin": ORIGIN, "magnetic": MAGNETIC,
            "extent_m": _rect(0, 0, W, H), "cell_m": CELL_M,
            "regions": {k: _rect(*v) for k, v in regions.items()},
            "ground": self.ground, "markings": self.markings, "objects": self.objects,
            "variation": {
                "parked_cars": {"probability": 0.1, "slots": self.car_slots},
                "people": {"probability": 0.35, "jitter_m": 0.8, "slots": self.person_slots},
            },
            "routes": routes,
        }

    def _routes(self, net: Network) -> list:
        """The region's routes (``drivers_mock.routes.plan_routes``)."""
        lengths = TEST_LENGTH_RANGE_M if net.name == "test" else LENGTH_RANGE_M
        return plan_routes(net, ROUTES_PER_REGION[net.name], self.rng, length_range_m=lengths)

    # -- outside the regions: a tree line around the map and a park strip between the regions -----------------------
    def _surroundings(self, W, H, regions):
        rng = self.rng
        ring = []
        for x in np.arange(6, W - 5, 7.0):
            ring += [(x, 7.0), (x, H - 7.0)]
        for y in np.arange(13, H - 12, 7.0):
            ring += [(7.0, y), (W - 7.0, y)]
        for x, y in ring:
            self._tree(x + rng.uniform(-1.5, 1.5), y + rng.uniform(-1.5, 1.5), big=True)
        gx0 = regions["trainval"][2] + 10
        gx1 = regions["test"][0] - 10
        for y in np.arange(MARGIN_M + 8, MARGIN_M + REGION_H - 6, 9.0):
            for x in np.linspace(gx0 + 4, gx1 - 4, 3):
                if rng.random() < 0.8:
                    self._tree(x + rng.uniform(-2, 2), y + rng.uniform(-2, 2))
        self.area("terrain", "dirt", rect=(gx0 + 9, MARGIN_M + 30, gx1 - 9, MARGIN_M + 60))

    # -- street network ----------------------------------------------------------------------------------------------
    def _street(self, axis, pos, main: bool) -> Street:
        rng = self.rng
        width = float(rng.choice([6.5, 7.0, 7.5])) if main else float(rng.choice([5.5, 6.0, 6.5]))
        sw, vg = [], []
        for _ in range(2):
            sw.append(float(rng.choice([2.0, 2.5, 3.0])) if (main or rng.random() < 0.6) else 0.0)
            vg.append(float(rng.choice([1.2, 1.6])) if rng.random() < (0.6 if main else 0.3) else 0.0)
        return Street(axis, pos, width, (sw[0], sw[1]), (vg[0], vg[1]))

    def _network(self, name, bounds) -> Network:
        rng = self.rng
        x0, y0, x1, y1 = bounds
        pad = 14.0  # the perimeter street's outer sidewalk stays inside the region
        nx, ny = 5, 4
        wx = rng.uniform(0.75, 1.25, nx - 1)
        wy = rng.uniform(0.8, 1.2, ny - 1)
        xs = x0 + pad + np.concatenate([[0], np.cumsum(wx / wx.sum() * (x1 - x0 - 2 * pad))])
        ys = y0 + pad + np.concatenate([[0], np.cumsum(wy / wy.sum() * (y1 - y0 - 2 * pad))])
        main_v = {0, nx - 1, int(rng.integers(1, nx - 1))}
        main_h = {0, ny - 1, int(rng.integers(1, ny - 1))}
        net = Network(name, bounds, [self._street("v", x, i in main_v) for i, x in enumerate(xs)],
                      [self._street("h", y, j in main_h) for j, y in enumerate(ys)])
        for i in range(nx):
            for j in range(ny):
                if i + 1 < nx:
                    net.edges.add(((i, j), (i + 1, j)))
                if j + 1 < ny:
                    net.edges.add(((i, j), (i, j + 1)))
        # drop some interior edges (T-junctions, footpaths instead of roads), keeping every node on a loop
        interior = [e for e in sorted(net.edges)
                    if not (e[0][0] == e[1][0] in (0, nx - 1) or e[0][1] == e[1][1] in (0, ny - 1))]
        order = rng.permutation(len(interior))
        dropped = 0
        for k in order:
            e = interior[k]
            if dropped >= 4:
                break
            if rng.random() < 0.5 and net.degree(e[0]) > 2 and net.degree(e[1]) > 2:
                net.edges.discard(e)
                if _connected(net):
                    dropped += 1
                else:
                    net.edges.add(e)
        return net

    # -- blocks ------------------------------------------------------------------------------------------------------
    def _blocks(self, net: Network):
        rng = self.rng
        nx, ny = len(net.vstreets), len(net.hstreets)
        kinds = ["buildings"] * 5 + ["park"] * 2 + ["parking"] * 2 + ["field", "compound"]
        for i in range(nx - 1):
            for j in range(ny - 1):
                bx0 = net.vstreets[i].pos + net.vstreets[i].reserve(1) + 0.6
                bx1 = net.vstreets[i + 1].pos - net.vstreets[i + 1].reserve(0) - 0.6
                by0 = net.hstreets[j].pos + net.hstreets[j].reserve(1) + 0.6
                by1 = net.hstreets[j + 1].pos - net.hstreets[j + 1].reserve(0) - 0.6
                kind = kinds[int(rng.integers(len(kinds)))]
                getattr(self, f"_block_{kind}")((bx0, by0, bx1, by1))
        # footpaths where a street was dropped
        for i in range(nx):
            for j in range(ny):
                for a, b in (((i, j), (i + 1, j)), ((i, j), (i, j + 1))):
                    if b[0] >= nx or b[1] >= ny or (a, b) in net.edges:
                        continue
                    pa, pb = net.node_xy(a), net.node_xy(b)
                    self.area("sidewalk", "brick_paving", line=[pa, pb], width=3.0)
                    d = (pb - pa) / np.linalg.norm(pb - pa)
                    n = np.array([-d[1], d[0]])
                    for t in np.arange(12, np.linalg.norm(pb - pa) - 10, 11.0):
                        for s in (-1, 1):
                            p = pa + d * t + n * s * 3.2
                            self._tree(*p)

    def _tree(self, x, y, big=False):
        rng = self.rng
        r = rng.uniform(2.0, 3.2) if big else rng.uniform(1.4, 2.4)
        base = rng.uniform(2.3, 3.2)
        top = base + rng.uniform(2.5, 5.5) * (1.3 if big else 1.0)
        self.obj("tree", at=(x, y), trunk_radius=float(rng.uniform(0.12, 0.22)), crown_radius=float(r),
                 crown_base=float(base), crown_top=float(top), style=int(rng.integers(3)))

    def _scatter(self, rect, n, min_gap, avoid=(), margin=1.5):
        """Up to ``n`` random points in ``rect`` at least ``min_gap`` apart and ``margin`` outside the ``avoid``
        rects."""
        rng = self.rng
        x0, y0, x1, y1 = rect
        pts: list[tuple[float, float]] = []
        for _ in range(n * 8):
            if len(pts) >= n or x1 - x0 < 1 or y1 - y0 < 1:
                break
            p = (rng.uniform(x0, x1), rng.uniform(y0, y1))
            if any(math.dist(p, q) < min_gap for q in pts):
                continue
            if any(a[0] - margin < p[0] < a[2] + margin and a[1] - margin < p[1] < a[3] + margin for a in avoid):
                continue
            pts.append(p)
        return pts

    def _block_buildings(self, b):
        rng = self.rng
        x0, y0, x1, y1 = b
        horizontal = (x1 - x0) >= (y1 - y0)
        n = int(rng.integers(1, 4))
        long0, long1 = (x0, x1) if horizontal else (y0, y1)
        cuts = np.linspace(long0, long1, n + 1)
        footprints = []
        for k in range(n):
            a, c = cuts[k] + rng.uniform(2.5, 7), cuts[k + 1] - rng.uniform(2.5, 7)
            s0 = (y0 if horizontal else x0) + rng.uniform(3, 9)
            s1 = (y1 if horizontal else x1) - rng.uniform(3, 9)
            if c - a < 10 or s1 - s0 < 10:
                continue
            fx0, fx1, fy0, fy1 = (a, c, s0, s1) if horizontal else (s0, s1, a, c)
            floors = int(rng.integers(2, 7))
            self.obj("building", center=((fx0 + fx1) / 2, (fy0 + fy1) / 2), size=(fx1 - fx0, fy1 - fy0),
                     height=float(floors * MAT.FLOOR_M + rng.uniform(0.4, 1.2)), style=int(rng.integers(8)))
            self.area("building", "building", rect=(fx0, fy0, fx1, fy1))
            footprints.append((fx0, fy0, fx1, fy1))
            # an entrance apron toward the low street, with bicycles parked beside it
            ex = rng.uniform(fx0 + 3, max(fx0 + 3.1, fx1 - 9)) if horizontal else fx0 - 5
            ey = fy0 - 5 if horizontal else rng.uniform(fy0 + 3, max(fy0 + 3.1, fy1 - 9))
            apron = (ex, ey, ex + (6 if horizontal else 5), ey + (5 if horizontal else 6))
            self.area("sidewalk", "concrete", rect=apron)
            if horizontal:
                self.area("sidewalk", "concrete", rect=(ex + 2, y0 - 1.0, ex + 4.5, ey))
            else:
                self.area("sidewalk", "concrete", rect=(x0 - 1.0, ey + 2, ex, ey + 4.5))
            if rng.random() < 0.7:
                nb = int(rng.integers(3, 8))
                if horizontal:
                    self.area("sidewalk", "concrete", rect=(ex - 1.9 - nb * 0.75, fy0 - 2.8, ex, fy0))
                else:
                    self.area("sidewalk", "concrete", rect=(fx0 - 2.8, ey - 1.9 - nb * 0.75, fx0, ey))
                for q in range(nb):
                    if horizontal:
                        self.obj("bicycle", center=(ex - 1.5 - q * 0.75, fy0 - 1.6), yaw_deg=90.0,
                                 color=int(rng.integers(3)))
                    else:
                        self.obj("bicycle", center=(fx0 - 1.6, ey - 1.5 - q * 0.75), yaw_deg=0.0,
                                 color=int(rng.integers(3)))
            for q in range(int(rng.integers(0, 4))):
                side = rng.integers(4)
                bx = rng.uniform(fx0 + 1, fx1 - 1) if side < 2 else (fx0 - 1.2 if side == 2 else fx1 + 1.2)
                by = (fy0 - 1.2 if side == 0 else fy1 + 1.2) if side < 2 else rng.uniform(fy0 + 1, fy1 - 1)
                self.obj("bush", at=(bx, by), radius=float(rng.uniform(0.6, 1.0)),
                         height=float(rng.uniform(0.8, 1.4)))
        for p in self._scatter((x0 + 2, y0 + 2, x1 - 2, y1 - 2), int(rng.integers(3, 9)), 6.0,
                               avoid=footprints, margin=3.0):
            self._tree(*p)
        if rng.random() < 0.5:
            self._hedge_ring(b, gap_side=0 if horizontal else 2)

    def _hedge_ring(self, b, gap_side):
        """Hedges along a block's edges, with gaps where the entrance paths come through."""
        rng = self.rng
        x0, y0, x1, y1 = b
        h = float(rng.uniform(0.7, 1.1))
        for side in range(4):
            if side == gap_side:
                continue
            if side < 2:
                y = y0 + 0.5 if side == 0 else y1 - 0.5
                self.obj("hedge", center=((x0 + x1) / 2, y), size=(x1 - x0 - 2, 0.8), height=h)
                self.area("vegetation", "flowerbed", rect=(x0 + 1, y - 0.45, x1 - 1, y + 0.45))
            else:
                x = x0 + 0.5 if side == 2 else x1 - 0.5
                self.obj("hedge", center=(x, (y0 + y1) / 2), size=(y1 - y0 - 2, 0.8), yaw_deg=90.0, height=h)
                self.area("vegetation", "flowerbed", rect=(x - 0.45, y0 + 1, x + 0.45, y1 - 1))

    def _block_park(self, b):
        rng = self.rng
        x0, y0, x1, y1 = b
        if rng.random() < 0.5:
            self.area("terrain", "grass_dry", rect=b)
        self.area("sidewalk", "gravel", line=[(x0, y0), (x1, y1)] if rng.random() < 0.5 else [(x0, y1), (x1, y0)],
                  width=2.5)
        for _ in range(int(rng.integers(1, 4))):
            cx, cy = rng.uniform(x0 + 6, x1 - 6), rng.uniform(y0 + 6, y1 - 6)
            rx, ry = rng.uniform(2, 4), rng.uniform(2, 4)
            self.area("vegetation", "flowerbed", polygon=[(cx + rx * math.cos(a), cy + ry * math.sin(a))
                                                         for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)])
            self.obj("bush", at=(cx, cy), radius=float(min(rx, ry) * 0.5), height=float(rng.uniform(0.8, 1.5)))
        for p in self._scatter((x0 + 2, y0 + 2, x1 - 2, y1 - 2), int(rng.integers(10, 22)), 5.5):
            self._tree(*p)

    def _block_parking(self, b):
        rng = self.rng
        x0, y0, x1, y1 = b
        lot = (x0 + 2, y0 + 2, x1 - 2, y1 - 2)
        self.area("road", "asphalt_old", rect=lot)
        horizontal = (x1 - x0) >= (y1 - y0)
        # a driveway through the low-side sidewalk to the street
        if horizontal:
            dx = rng.uniform(x0 + 8, x1 - 14)
            self.area("road", "asphalt_old", rect=(dx, y0 - 8, dx + 6, y0 + 2.5))
        else:
            dy = rng.uniform(y0 + 8, y1 - 14)
            self.area("road", "asphalt_old", rect=(x0 - 8, dy, x0 + 2.5, dy + 6))
        # bays in rows 5 m deep, 2.5 m wide, an aisle of 6 m between row pairs
        long0, long1 = (lot[0] + 1, lot[2] - 1) if horizontal else (lot[1] + 1, lot[3] - 1)
        s = (lot[1] if horizontal else lot[0]) + 1
        s_end = lot[3] if horizontal else lot[2]
        rows = []
        while s + 5 <= s_end - 1:
            rows.append(s)
            s += 5 if len(rows) % 2 == 1 else 11
        for r0 in rows:
            for a in np.arange(long0, long1 - 2.5, 2.5):
                if horizontal:
                    self.paint("white", line=[(a, r0), (a, r0 + 5)], width=0.12)
                else:
                    self.paint("white", line=[(r0, a), (r0 + 5, a)], width=0.12)
                if rng.random() < 0.6:
                    c = (a + 1.25, r0 + 2.5) if horizontal else (r0 + 2.5, a + 1.25)
                    yaw = 90.0 if horizontal else 0.0
                    kind = "car" if rng.random() < 0.92 else "truck"
                    if kind == "truck" and a + 6.5 > long1:
                        kind = "car"
                    if kind == "car":
                        self.obj("car", center=c, yaw_deg=yaw + (180 if rng.random() < 0.5 else 0),
                                 color=int(rng.integers(len(MAT.CAR_COLORS))))
        if rng.random() < 0.6:  # a low fence along the far side of the lot
            if horizontal:
                self.barrier("fence", (x0, lot[3] + 0.8), (x1, lot[3] + 0.8), 1.2, 1)
            else:
                self.barrier("fence", (lot[2] + 0.8, y0), (lot[2] + 0.8, y1), 1.2, 1)

    def _block_field(self, b):
        rng = self.rng
        x0, y0, x1, y1 = b
        f = (x0 + 3, y0 + 3, x1 - 3, y1 - 3)
        self.area("terrain", "dirt", rect=f)
        h = float(rng.uniform(2.0, 3.5))
        corners = [(f[0], f[1]), (f[2], f[1]), (f[2], f[3]), (f[0], f[3])]
        for a, c in zip(corners, corners[1:] + corners[:1]):
            self.barrier("fence", a, c, h, 0)
        for p in self._scatter((x0 + 0.5, y0 + 0.5, x1 - 0.5, y1 - 0.5), 6, 6.0, avoid=[f], margin=2.5):
            self._tree(*p)

    def _block_compound(self, b):
        rng = self.rng
        x0, y0, x1, y1 = b
        w = (x0 + 1.0, y0 + 1.0, x1 - 1.0, y1 - 1.0)
        h = float(rng.uniform(1.6, 2.2))
        style = int(rng.integers(3))
        gx = (w[0] + w[2]) / 2  # a gate in the south wall
        for a, c in (((w[0], w[1]), (gx - 3, w[1])), ((gx + 3, w[1]), (w[2], w[1])), ((w[2], w[1]), (w[2], w[3])),
                     ((w[2], w[3]), (w[0], w[3])), ((w[0], w[3]), (w[0], w[1]))):
            self.barrier("wall", a, c, h, style)
        self.area("sidewalk", "tiles", rect=(gx - 3, y0 - 1, gx + 3, w[1] + 8))
        inner = (w[0] + 6, w[1] + 8, w[2] - 6, w[3] - 6)
        if inner[2] - inner[0] > 10 and inner[3] - inner[1] > 10:
            floors = int(rng.integers(1, 4))
            self.obj("building", center=((inner[0] + inner[2]) / 2, (inner[1] + inner[3]) / 2),
                     size=(inner[2] - inner[0], inner[3] - inner[1]),
                     height=float(floors * MAT.FLOOR_M + 0.8), style=int(rng.integers(8)))
            self.area("building", "building", rect=inner)
        for p in self._scatter((w[0] + 2.5, w[1] + 2.5, w[2] - 2.5, w[3] - 2.5), 5, 5.0, avoid=[inner], margin=3.0):
            self._tree(*p)

    # -- streets: paint, furniture and variation slots -------------------------------------------------------------
    def _streets(self, net: Network):
        rng = self.rng
        nx, ny = len(net.vstreets), len(net.hstreets)
        nodes = [(i, j) for i in range(nx) for j in range(ny) if net.degree((i, j)) > 0]
        edges = sorted(net.edges)
        # sidewalks, verges and curbs first, roads on top
        for e in edges:
            self._edge_sides(net, e)
        for n in nodes:
            self._corners(net, n)
        for e in edges:
            self._edge_road(net, e)
        for n in nodes:
            v, h = net.vstreets[n[0]], net.hstreets[n[1]]
            x, y = net.node_xy(n)
            self.area("road", "asphalt", rect=(x - v.width / 2, y - h.width / 2, x + v.width / 2, y + h.width / 2))
        signal = nodes[int(rng.integers(len(nodes)))] if nodes else None
        four_way = [n for n in nodes if net.degree(n) == 4]
        if four_way:
            signal = four_way[int(rng.integers(len(four_way)))]
        for n in nodes:
            self._node_furniture(net, n, signal=(n == signal))
        for e in edges:
            self._edge_furniture(net, e)

    def _edge_frame(self, net: Network, e):
        """Start, end, unit direction and unit left normal of an edge (low node to high node)."""
        a, b = net.node_xy(e[0]), net.node_xy(e[1])
        d = (b - a) / np.linalg.norm(b - a)
        return a, b, d, np.array([-d[1], d[0]])

    @staticmethod
    def _cross_streets(net: Network, e, st):
        """The streets that cross an edge's street at its two ends (low node, high node)."""
        if st.axis == "h":
            return net.vstreets[e[0][0]], net.vstreets[e[1][0]]
        return net.hstreets[e[0][1]], net.hstreets[e[1][1]]

    def _strip(self, a, b, d, n, off0, off1, t0=0.0, t1=None):
        """The rectangle between offsets off0..off1 along normal n, from t0 to t1 along the edge."""
        L = np.linalg.norm(b - a)
        t1 = L if t1 is None else t1
        p = [a + d * t0 + n * off0, a + d * t1 + n * off1]
        return (p[0][0], p[0][1], p[1][0], p[1][1])

    def _edge_sides(self, net, e):
        st = net.street_of(e)
        a, b, d, n = self._edge_frame(net, e)
        # normal n points to the high side for horizontal edges (north) and to the low side (west) for vertical
        for side_sign, side in ((1, 1), (-1, 0)) if st.axis == "h" else ((1, 0), (-1, 1)):
            r = st.width / 2
            self.area("sidewalk", "curb", rect=self._strip(a, b, d, n, side_sign * r, side_sign * (r + CURB_M)))
            sw = st.sidewalk[side]
            if sw > 0:
                o = r + CURB_M + st.verge[side]
                self.area("sidewalk", "tiles" if st.width > 6.2 else "concrete",
                          rect=self._strip(a, b, d, n, side_sign * o, side_sign * (o + sw)))

    def _corners(self, net, node):
        v, h = net.vstreets[node[0]], net.hstreets[node[1]]
        x, y = net.node_xy(node)
        for sx, vside in ((-1, 0), (1, 1)):
            for sy, hside in ((-1, 0), (1, 1)):
                rx, ry = v.reserve(vside), h.reserve(hside)
                if v.sidewalk[vside] > 0 or h.sidewalk[hside] > 0:
                    self.area("sidewalk", "tiles", rect=(x + sx * v.width / 2, y + sy * h.width / 2,
                                                          x + sx * rx, y + sy * ry))
                else:
                    c = CURB_M
                    self.area("sidewalk", "curb", rect=(x + sx * v.width / 2, y + sy * h.width / 2,
                                                         x + sx * (v.width / 2 + c), y + sy * (h.width / 2 + c)))

    def _edge_road(self, net, e):
        rng = self.rng
        st = net.street_of(e)
        a, b, d, n = self._edge_frame(net, e)
        L = float(np.linalg.norm(b - a))
        cross_a, cross_b = self._cross_streets(net, e, st)
        ta, tb = cross_a.width / 2, L - cross_b.width / 2
        self.area("road", "asphalt", rect=self._strip(a, b, d, n, -st.width / 2, st.width / 2))
        if rng.random() < 0.3:  # a patch of older, lighter asphalt
            t = rng.uniform(ta + 5, max(ta + 6, tb - 15))
            self.area("road", "asphalt_old", rect=self._strip(a, b, d, n, -st.width / 2, st.width / 2 * 0.2,
                                                              t, min(tb, t + rng.uniform(5, 12))))
        # centre line: dashed on narrow streets, solid on wide ones; edge lines on wide ones
        c0, c1 = a + d * (ta + 3.5), a + d * (tb - 3.5)
        if st.width >= 6.5:
            self.paint("white", line=[c0, c1], width=0.15)
            for s in (-1, 1):
                off = s * (st.width / 2 - 0.3)
                self.paint("white", line=[c0 + n * off, c1 + n * off], width=0.15)
        elif st.width >= 6.0:
            self.paint("white", line=[c0, c1], width=0.12, dash=(3.0, 3.0))
        # stop lines across the lane that approaches each end: keeping left, the lane toward the high node is on
        # the +n side, the lane toward the low node on the -n side
        for t, lane_sign in ((ta + 3.0, -1), (tb - 3.0, 1)):
            p = a + d * t
            self.paint("white", line=[p, p + n * lane_sign * (st.width / 2 - 0.2)], width=0.35)

    def _node_furniture(self, net, node, signal: bool):
        rng = self.rng
        v, h = net.vstreets[node[0]], net.hstreets[node[1]]
        x, y = net.node_xy(node)
        deg = net.degree(node)
        # crosswalks on the approaches of busy junctions
        if deg >= 3 and (signal or rng.random() < 0.45):
            for nb in net.neighbours(node):
                e = _edge(node, nb)
                st = net.street_of(e)
                p0 = net.node_xy(node)
                d = net.node_xy(nb) - p0
                d /= np.linalg.norm(d)
                n = np.array([-d[1], d[0]])
                cross = h if st.axis == "v" else v
                t0, t1 = cross.width / 2 + 0.6, cross.width / 2 + 3.6
                for s in np.arange(-st.width / 2 + 0.5, st.width / 2 - 0.4, 0.9):
                    q = p0 + n * (s + 0.225)
                    self.paint("white", line=[q + d * t0, q + d * t1], width=0.45)
                for side in (-1, 1):  # people waiting to cross
                    q = p0 + d * (t0 + t1) / 2 + n * side * (st.width / 2 + CURB_M + 0.8)
                    self.person_slots.append({"at": _pt(*q), "yaw_deg": _r(math.degrees(math.atan2(-side * n[1],
                                                                                                     -side * n[0])))})
        for sx, vside in ((-1, 0), (1, 1)):
            for sy, hside in ((-1, 0), (1, 1)):
                cx = x + sx * (v.width / 2 + CURB_M + 0.5)
                cy = y + sy * (h.width / 2 + CURB_M + 0.5)
                if signal:
                    # one light per approach, on the far side of the junction, facing the oncoming traffic
                    yaw = {(1, 1): 180.0, (1, -1): 90.0, (-1, -1): 0.0, (-1, 1): -90.0}[(sx, sy)]
                    self.obj("traffic_light", at=(cx, cy), yaw_deg=yaw, height=float(rng.uniform(2.8, 3.2)))
                elif rng.random() < 0.3:
                    self.obj("traffic_sign", at=(cx, cy), yaw_deg=float(rng.choice([0, 90, 180, 270])),
                             height=float(rng.uniform(2.0, 2.4)), style=int(rng.integers(4)))

    def _edge_furniture(self, net, e):
        rng = self.rng
        st = net.street_of(e)
        a, b, d, n = self._edge_frame(net, e)
        L = float(np.linalg.norm(b - a))
        cross_a, cross_b = self._cross_streets(net, e, st)
        ta = cross_a.reserve(1) + 1.0
        tb = L - cross_b.reserve(0) - 1.0
        sides = ((1, 1), (-1, 0)) if st.axis == "h" else ((1, 0), (-1, 1))
        light_side = int(rng.integers(2))
        utility = rng.random() < 0.45
        for k, (sgn, side) in enumerate(sides):
            edge_off = st.width / 2 + CURB_M
            vg, sw = st.verge[side], st.sidewalk[side]
            # street lights on one side, at the outer edge of the verge/sidewalk strip
            if k == light_side:
                off = edge_off + (vg / 2 if vg > 0 else (sw - 0.35 if sw > 0 else 0.5))
                for t in np.arange(ta + 4, tb - 2, float(rng.uniform(24, 30))):
                    p = a + d * t + n * sgn * off
                    self.obj("pole", at=p, radius=0.08, height=float(rng.uniform(5.5, 7.0)), style=0)
            elif utility:
                off = edge_off + (vg / 2 if vg > 0 else (sw - 0.3 if sw > 0 else 0.45))
                for t in np.arange(ta + 10, tb - 2, float(rng.uniform(28, 34))):
                    p = a + d * t + n * sgn * off
                    self.obj("pole", at=p, radius=0.16, height=float(rng.uniform(9.5, 11.5)), style=1)
            if vg >= 1.0:
                for t in np.arange(ta + 7, tb - 4, float(rng.uniform(8, 11))):
                    p = a + d * t + n * sgn * (edge_off + vg / 2)
                    if rng.random() < 0.85:
                        self.obj("tree", at=p, trunk_radius=0.14, crown_radius=float(rng.uniform(1.3, 2.0)),
                                 crown_base=float(rng.uniform(2.4, 3.0)), crown_top=float(rng.uniform(5.0, 7.5)),
                                 style=int(rng.integers(3)))
            # people: on the sidewalk, or walking at the road's edge where there is none
            for t in np.arange(ta + 4, tb - 2, 11.0):
                t_j = t + float(rng.uniform(-3, 3))
                if sw > 0:
                    p = a + d * t_j + n * sgn * (edge_off + vg + sw / 2)
                    self.person_slots.append({"at": _pt(*p), "yaw_deg": _r(float(rng.uniform(0, 360)))})
                elif rng.random() < 0.4:
                    p = a + d * t_j + n * sgn * (st.width / 2 - 0.45)
                    along = math.degrees(math.atan2(d[1], d[0])) + (180 if rng.random() < 0.5 else 0)
                    self.person_slots.append({"at": _pt(*p), "yaw_deg": _r(along), "kinds": ["person", "rider"],
                                              "jitter_m": 0.15})
            # roadside parking places along the curb, away from junctions; they face the traffic of their lane
            heading = d if sgn > 0 else -d  # keep left: the lane on the +n side runs along d
            yaw = math.degrees(math.atan2(heading[1], heading[0]))
            for t in np.arange(cross_a.reserve(1) + 12, L - cross_b.reserve(0) - 12, 7.5):
                p = a + d * t + n * sgn * (st.width / 2 - 0.2 - 0.9)
                self.car_slots.append({"center": _pt(*p), "yaw_deg": _r(yaw),
                                       "kinds": ["car", "car", "car", "car", "truck", "motorcycle"]})

    # -- cleaning up -------------------------------------------------------------------------------------------------
    @staticmethod
    def remove_conflicts(d: dict) -> None:
        """Drops variation slots that overlap a static object at their nominal place (a person inside a pole, a
        parked car in a tree trunk); a run re-checks what it places after its own jitter."""
        prims = compile_objects(d["objects"])
        for key, size, field_name in (("parked_cars", (4.6, 1.9), "center"), ("people", (0.5, 0.5), "at")):
            keep = []
            for s in d["variation"][key]["slots"]:
                x, y = s[field_name]
                yaw = math.radians(s.get("yaw_deg", 0.0))
                if not prims.overlaps_rect(x, y, yaw, size[0] / 2, size[1] / 2).any():
                    keep.append(s)
            d["variation"][key]["slots"] = keep


def _connected(net: Network) -> bool:
    nodes = {n for e in net.edges for n in e}
    if not nodes:
        return False
    start = min(nodes)
    seen, todo = {start}, [start]
    adj: dict = {}
    for a, b in net.edges:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    while todo:
        for m in adj.get(todo.pop(), []):
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen == nodes


LAYOUTS = ("grid", "varied")


def layout_for_seed(seed: int) -> str:
    """Seed 0, the training town, is the regular grid; every other seed's streets are varied
    (``drivers_mock.town_varied``)."""
    return "grid" if seed == 0 else "varied"


def generator_version(seed: int) -> str:
    """The version of the algorithm that makes a seed's town, as its cache path names it."""
    from drivers_mock import town_varied

    return GENERATOR_VERSION if layout_for_seed(seed) == "grid" else town_varied.GENERATOR_VERSION


def generate(seed: int, layout: str | None = None) -> dict:
    """The world file (as a dict) of a seed, with the seed's own layout unless ``layout`` names one."""
    from drivers_mock.town_varied import VariedTownBuilder

    layout = layout or layout_for_seed(seed)
    if layout not in LAYOUTS:
        raise ValueError(f"unknown town layout {layout!r}; one of: {', '.join(LAYOUTS)}")
    tb = TownBuilder(seed) if layout == "grid" else VariedTownBuilder(seed)
    d = tb.build()
    tb.remove_conflicts(d)
    return d
