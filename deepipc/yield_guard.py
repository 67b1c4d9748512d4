"""The yield guard: the vehicle stops for a person or a vehicle in its way, as the model itself sees them.

Why a rule beside the learned policy: DeepIPC's speed comes only from its waypoints, and imitation has not taught
it to shorten them for a pedestrian about to cross (three fine-tunes among moving agents kept the plan at cruise
on the expert's stops, 3.3-3.5 m against the expert's 1.3-1.6 m, even on the drives they were taught on), so the
safety driver took over for pedestrians in every intervention of those online runs. A vehicle that carries a person
cannot lean on that. The guard reads what the network already computes for its BEV map (the segmentation class of
every pixel and that pixel's point from the depth camera), tracks the people and vehicles among those points, and
cuts the throttle while one of them is, or is about to be, in the corridor the plan drives through within the
distance the vehicle needs to stop. It adds no sensor and no ground truth: what the model does not segment, it does
not see.

Conventions (those of :mod:`deepipc.control`): points and waypoints in the local frame, x right, forward y (the
camera's Z), metres; speeds in m/s; yaw rates positive to the left; throttle in [0, 1], 0 stops the WHILL.

1. **Objects.** The points of the yielded classes are grouped into blobs (8-connected cells of ``cell_m``); a blob
   of fewer than ``min_points`` points is noise (a few mislabelled pixels never stop the vehicle). A blob is a
   centroid (the median of its points), its shape (up to ``OUTLINE_POINTS`` of its points) and its most common
   class.
2. **Tracks.** Each plan carries the tracks into the vehicle's new frame by wheel odometry, moves them by their
   velocity, and matches the blobs to them (nearest first, within a gate of ``max_speed_mps`` over the time since the
   track was last seen). A matched track's velocity is the smoothed displacement since its last sighting, when both
   show the object alike: a sighting of another apparent size (pixels x distance^2, ``size_change``) shows another
   part of it (it came into view, or went out of it at the image's border), and its centroid moves without it (a
   track that stands keeps standing; one without a velocity keeps none), unless it lies farther from where the track
   was believed to be than the two parts' extents explain: then it moved otherwise than believed, and its velocity
   is unknown again (it may walk anywhere). A track known to stand stays where it is
   when out of sight; one that moves coasts on its velocity. A track not seen again is kept for ``memory_s``: a
   person who walked out of the camera's view at the side of the road (its field of view ends ~2.7 m aside at 3.7 m
   ahead) is still walking towards the path. One believed within ``near_m`` ahead of the camera, which the vehicle
   has come nearer to since, stays until it is behind the vehicle or ``hidden_memory_s`` has passed: the camera
   does not see low things that close.
3. **The way.** The corridor is the plan's polyline (the vehicle, then waypoints +1, +2, +3 s) continued straight on
   along its last leg to ``lookahead_m``; where the plan is shorter than ``short_plan_m`` (the model is stopping, or
   stands still) or ends behind the vehicle, the local route points give the way instead, so a vehicle halted by
   the guard still looks where it will go. A track is in the way at time t (0 to ``horizon_s``) when its shape,
   moved to its predicted centre, comes within ``half_width_m`` (``standing_half_width_m``, the vehicle's own
   outline and clearance, for one standing) + an uncertainty of the corridor, beyond the vehicle's front
   (``front_m``):
   ``speed_sigma_mps`` * t for a track with a velocity, ``unknown_speed_mps`` * t for one first seen now (it may
   walk anywhere), none for one standing (slower than ``standing_mps``, ``parked_standing_mps`` for a parked
   class, over ``standing_sightings`` sightings: a parked car or a waiting person stays where it is, and if it sets
   off the next plans see it move), and that rate more per second it has been out of sight. For one standing that
   time counts up to ``memory_s`` only, and not at all for a parked class: a hidden track, kept longer, would
   otherwise swell over the way it stands beside and hold a vehicle that cannot see it for good (a parked truck's
   side 0.77 m from the plan, out of sight 2.5 s, held the vehicle 15 s until the safety driver took over, measured
   in the training town among moving agents), and a car that sets off is large and is seen moving. A time counts
   only up to ``arrival_margin_s`` after the vehicle, at cruise, would reach that place (where a parked car's
   uncertain edge will be after the vehicle has passed it does not matter). Its distance is how far along the
   corridor the first such place lies; the guard takes the nearest over the tracks.
4. **Stop and go.** For a person, a rider or anything moving, the guard stops when that distance is below

       need(v) = standoff_m + v * reaction_s + v^2 / (2 * decel_mps2)

   (v the measured speed), and lets the throttle through again only after ``resume_plans`` plans in a row found the
   way clear out to need(``resume_speed_mps``) + ``resume_margin_m``: the distance it needs at cruise, so the vehicle
   does not creep up to a person, stop, and creep again. A parked thing (a car, a bicycle: ``parked``) standing in
   the way is the model's to steer round, as it was taught: within need(``resume_speed_mps``) the guard only caps
   the speed at ``creep_mps`` so that it has the time, and stops ``standing_standoff_m`` short of it if it does not
   (looking again every plan). Holding the vehicle behind a parked car, as a stop would, left it there for good.

Flagged: the prediction is a constant velocity, and a track that crosses the corridor before the vehicle gets there
counts as much as one that arrives with it: the guard yields to a person crossing well ahead that a driver would
pass behind. That costs time, not safety. A track's velocity comes from its centroid, which moves
when the visible part of a person changes (a person half out of view): ``velocity_smoothing`` damps it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from vehicle.whill import BODY_FRONT_M, BODY_HALF_WIDTH_M, CAMERA_FORWARD_M

from .classes import CLASS_NAMES

YIELD_CLASS_NAMES: tuple[str, ...] = ("person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle")
# Things that stand parked: passed at a creep when standing in the way (a person standing there is waited for).
PARKED_CLASS_NAMES: tuple[str, ...] = ("car", "truck", "bus", "train", "motorcycle", "bicycle")


@dataclass(frozen=True)
class YieldGuardConfig:
    classes: tuple[int, ...] = tuple(CLASS_NAMES.index(n) for n in YIELD_CLASS_NAMES)
    parked: tuple[int, ...] = tuple(CLASS_NAMES.index(n) for n in PARKED_CLASS_NAMES)
    # half the WHILL's width (vehicle.whill, 0.31 m), the safety driver's 0.05 m clearance and a margin: 0.45 m
    half_width_m: float = BODY_HALF_WIDTH_M + 0.14
    # a thing standing beside the plan: in the way only when the WHILL's outline would touch it (its half width,
    # the 0.05 m clearance a safety driver keeps, drivers_mock.safety, and 0.02 m: 0.38 m), not within the margin
    # kept for things that move: slowing for one the plan already passes changes the model's line (its plans at a
    # creep are shorter, and bent towards the side it is passing on, measured in an unseen town) and led it into
    # what it was passing
    standing_half_width_m: float = BODY_HALF_WIDTH_M + 0.07
    lookahead_m: float = 8.0
    # the WHILL's front is this far ahead of the camera (0.78 m ahead of its axle, the camera 0.40 m: 0.38 m): what
    # is nearer is beside the vehicle, not in its way (a person standing beside its front, found "0.1 m ahead" of the
    # camera, held it for good)
    front_m: float = BODY_FRONT_M - CAMERA_FORWARD_M
    short_plan_m: float = 1.0
    standoff_m: float = 1.5
    reaction_s: float = 0.5  # a plan period (0.25 s), the network's time and the command's way to the wheels
    decel_mps2: float = 1.0  # below the WHILL's 1.5 m/s^2: a firm stop, not an emergency one
    min_points: int = 12  # pixels of the network's input in one blob
    cell_m: float = 0.25
    horizon_s: float = 2.5
    step_s: float = 0.25
    speed_sigma_mps: float = 0.2
    standing_mps: float = 0.3  # slower than this, seen standing_sightings times: standing
    # the same for a parked class: a car's centroid wanders as more of it comes into view (0.3-0.5 m/s measured
    # for parked cars passed at cruise), and a car that moves at all moves faster than this
    parked_standing_mps: float = 1.0
    standing_sightings: int = 3
    unknown_speed_mps: float = 1.4  # a walking pace, any direction
    max_speed_mps: float = 4.0
    velocity_smoothing: float = 0.5  # weight of the new measurement
    # a sighting whose apparent size (pixels x distance^2, which stays put as a whole object nears) differs from
    # the last one's by more than this factor shows another part of the object (more came into view, some left it,
    # its segmentation changed): its centroid's shift is not motion (a person standing 0.4 m beside the path grew
    # 45 -> 3352 pixels over 1.5 s of approach, 14x its growth in view, and seemed to walk at 0.3 m/s, measured)
    size_change: float = 1.5
    arrival_margin_s: float = 0.5  # a track counts where it is until this long after the vehicle would get there
    memory_s: float = 2.0
    # a track not seen whose centre is this near ahead (and as near aside), and that the vehicle has come at least
    # hidden_approach_m nearer to since it was last seen, is kept until it is behind the vehicle or hidden_memory_s:
    # the crop's lower edge meets the ground 3 m ahead (a 1.10 m high camera), so a low thing the vehicle drives up
    # to goes out of view, and not seeing it says nothing of whether it went. One no nearer than where it was last
    # seen is where the camera saw it: not seeing it there is seeing it gone (a truck the safety driver had moved the
    # vehicle past, held as "0.8 m ahead" for 15 s, measured)
    near_m: float = 1.5
    hidden_approach_m: float = 0.1
    hidden_memory_s: float = 20.0
    resume_plans: int = 2
    resume_speed_mps: float = 1.25  # the WHILL's speed setting (vehicle.whill)
    resume_margin_m: float = 0.5
    # a standing object in the way: stop this short of it (from the camera, as every distance along the corridor):
    # 0.62 m ahead of the WHILL's front, beyond where a creep's next 1.2 s would take it (0.48 m) and the 0.05 m
    # a safety driver keeps clear (drivers_mock.safety): at 0.5 m (0.12 m from the front) a creep past a parked car
    # the model did not steer round enough was taken over, measured in an unseen town
    standing_standoff_m: float = 1.0
    creep_mps: float = 0.4  # and pass it no faster than this within need(resume_speed_mps)

    def __post_init__(self) -> None:
        for name in ("half_width_m", "lookahead_m", "short_plan_m", "decel_mps2", "cell_m", "horizon_s", "step_s",
                     "max_speed_mps", "resume_speed_mps", "creep_mps", "standing_half_width_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"YieldGuardConfig.{name} must be a positive number, got {v!r}")
        for name in ("standoff_m", "reaction_s", "speed_sigma_mps", "standing_mps", "parked_standing_mps",
                     "unknown_speed_mps", "memory_s", "resume_margin_m", "arrival_margin_s", "standing_standoff_m",
                     "near_m", "hidden_approach_m", "hidden_memory_s", "front_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"YieldGuardConfig.{name} must be a number >= 0, got {v!r}")
        if not (isinstance(self.size_change, (int, float)) and 1 < self.size_change < math.inf):
            raise ValueError(f"YieldGuardConfig.size_change must be a number > 1, got {self.size_change!r}")
        if not (isinstance(self.velocity_smoothing, (int, float)) and 0 < self.velocity_smoothing <= 1):
            raise ValueError(f"YieldGuardConfig.velocity_smoothing must be in (0, 1], got {self.velocity_smoothing!r}")
        for name in ("min_points", "resume_plans", "standing_sightings"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"YieldGuardConfig.{name} must be an integer >= 1, got {v!r}")
        for name, may_be_empty in (("classes", False), ("parked", True)):
            v = getattr(self, name)
            if (not v and not may_be_empty) or any(not (isinstance(c, int) and 0 <= c < len(CLASS_NAMES)) for c in v):
                raise ValueError(f"YieldGuardConfig.{name} must be class indices in [0, {len(CLASS_NAMES) - 1}], "
                                 f"got {v!r}")

    def need_m(self, speed_mps: float, standoff_m: float | None = None) -> float:
        """How much clear way the vehicle needs at this speed to stop short of the standoff (default
        ``standoff_m``)."""
        v = max(0.0, float(speed_mps))
        return (self.standoff_m if standoff_m is None else standoff_m) + v * self.reaction_s \
            + v * v / (2.0 * self.decel_mps2)


def corridor_path(waypoints, route_points, cfg: YieldGuardConfig) -> np.ndarray:
    """(K, 2) polyline from the vehicle (origin) through the plan, continued straight to ``cfg.lookahead_m``; the
    route points stand in for a plan shorter than ``cfg.short_plan_m`` or one whose end is not ahead (the WHILL
    does not reverse on our commands); straight ahead when neither will do."""
    pts = [np.zeros(2)]
    for candidate in (waypoints, route_points):
        c = np.asarray(candidate, dtype=np.float64).reshape(-1, 2) if candidate is not None else np.zeros((0, 2))
        ahead = len(c) and np.isfinite(c).all() and c[-1, 1] > 0.0
        if ahead and _length(np.vstack([pts[0], c])) >= cfg.short_plan_m:
            pts = [pts[0], *c]
            break
    path = np.array(pts)
    if len(path) == 1:
        path = np.array([[0.0, 0.0], [0.0, 1.0]])
    done = _length(path)
    last = path[-1] - path[-2]
    n = float(np.hypot(*last))
    if n < 1e-6:  # a plan that ends standing still: continue along its overall direction
        last, n = path[-1] - path[0], float(np.hypot(*(path[-1] - path[0])))
    direction = last / n if n > 1e-6 else np.array([0.0, 1.0])
    if done < cfg.lookahead_m:
        path = np.vstack([path, path[-1] + direction * (cfg.lookahead_m - done)])
    return path


def _length(path: np.ndarray) -> float:
    return float(np.hypot(*np.diff(path, axis=0).T).sum()) if len(path) > 1 else 0.0


def along_and_aside(points: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each (x, y) point: how far along ``path`` its nearest foot lies (s, m) and how far from the path it is
    (d, m)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    best_d = np.full(len(p), np.inf)
    best_s = np.full(len(p), np.inf)
    s0 = 0.0
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        L2 = float(ab @ ab)
        if L2 < 1e-12:
            continue
        t = np.clip(((p - a) @ ab) / L2, 0.0, 1.0)
        foot = a + t[:, None] * ab
        d = np.hypot(*(p - foot).T)
        closer = d < best_d
        best_d[closer] = d[closer]
        best_s[closer] = s0 + t[closer] * math.sqrt(L2)
        s0 += math.sqrt(L2)
    return best_s, best_d


def ego_motion(points_xy: np.ndarray, v_mps: float, omega_radps: float, dt_s: float) -> np.ndarray:
    """Points fixed in the world, in the vehicle's frame after it drove ``dt_s`` at ``v_mps`` turning at
    ``omega_radps`` (positive = left, counter-clockwise from above): p' = R(-dtheta) (p - t), t the chord of the
    arc."""
    dth = omega_radps * dt_s
    arc = v_mps * dt_s
    chord = arc * (math.sin(dth / 2.0) / (dth / 2.0) if abs(dth) > 1e-9 else 1.0)
    t = chord * np.array([-math.sin(dth / 2.0), math.cos(dth / 2.0)])
    return rotate(np.asarray(points_xy, dtype=np.float64).reshape(-1, 2) - t, -dth)


def rotate(vectors: np.ndarray, angle_rad: float) -> np.ndarray:
    """Vectors (N, 2) turned counter-clockwise by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    v = np.asarray(vectors, dtype=np.float64).reshape(-1, 2)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


@dataclass(frozen=True)
class Blob:
    centre: np.ndarray  # (2,)
    radius_m: float
    cls: int
    points: int
    shape: np.ndarray  # (K, 2) up to OUTLINE_POINTS of its points, relative to the centre

    @property
    def range_m(self) -> float:
        """How far its centre is from the camera."""
        return float(np.hypot(*self.centre))

    @property
    def size(self) -> float:
        """Its apparent size: pixels x distance^2 (m^2 x pixels per m^2 at 1 m: constant for a whole object)."""
        return self.points * float(self.centre @ self.centre)


OUTLINE_POINTS = 48  # a blob's points kept for its shape (evenly over the pixels): a car is long, not round


def blobs(points_xy: np.ndarray, classes: np.ndarray, cfg: YieldGuardConfig) -> list[Blob]:
    """The objects among the points: 8-connected groups of occupied ``cfg.cell_m`` cells within reach of the
    corridor, each of at least ``cfg.min_points`` points."""
    p = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(classes).reshape(-1)
    if len(c) != len(p):
        raise ValueError(f"{len(p)} points and {len(c)} classes: one class per point")
    reach = cfg.lookahead_m + cfg.half_width_m + cfg.unknown_speed_mps * cfg.horizon_s
    ok = np.isfinite(p).all(axis=1) & (np.abs(p[:, 0]) <= reach) & (p[:, 1] > -reach) & (p[:, 1] <= reach)
    p, c = p[ok], c[ok]
    if len(p) < cfg.min_points:
        return []
    ij = np.floor((p + reach) / cfg.cell_m).astype(np.int64)
    n = int(math.ceil(2 * reach / cfg.cell_m)) + 1
    grid = np.zeros((n, n), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    labels, count = ndimage.label(grid, structure=np.ones((3, 3), dtype=bool))
    of_point = labels[ij[:, 0], ij[:, 1]]
    out = []
    for k in range(1, count + 1):
        mine = of_point == k
        if mine.sum() < cfg.min_points:
            continue
        q = p[mine]
        centre = np.median(q, axis=0)
        radius = float(np.percentile(np.hypot(*(q - centre).T), 90))
        shape = q[np.linspace(0, len(q) - 1, min(len(q), OUTLINE_POINTS)).astype(np.int64)] - centre
        out.append(Blob(centre, max(radius, cfg.cell_m / 2), int(np.bincount(c[mine].astype(np.int64)).argmax()),
                        int(mine.sum()), shape))
    return out


@dataclass
class Track:
    centre: np.ndarray  # (2,), where it is believed to be now
    radius_m: float
    cls: int
    velocity: np.ndarray | None  # (2,) m/s in the vehicle's frame; None until seen twice
    seen_ns: int  # when last seen
    seen_at: np.ndarray = field(default_factory=lambda: np.zeros(2))  # where it was then, in the frame of now
    shape: np.ndarray = field(default_factory=lambda: np.zeros((1, 2)))  # its points about the centre, as last seen
    turned_rad: float = 0.0  # how far the vehicle turned since: the shape is turned back by it
    sightings: int = 1
    size: float = 0.0  # the last sighting's Blob.size
    seen_range_m: float = math.inf  # how far from the camera it was when last seen

    def hidden(self, cfg: YieldGuardConfig) -> bool:
        """Believed to be where the camera does not see low things (``cfg.near_m``), having gone there as the
        vehicle drove up to it."""
        return bool(0.0 <= self.centre[1] <= cfg.near_m and abs(self.centre[0]) <= cfg.near_m
                    and float(np.hypot(*self.centre)) <= self.seen_range_m - cfg.hidden_approach_m)


class Tracker:
    """The objects' tracks across plans (see the module's step 2)."""

    def __init__(self, cfg: YieldGuardConfig) -> None:
        self.cfg = cfg
        self.tracks: list[Track] = []
        self.stamp_ns: int | None = None

    def clear(self) -> None:
        self.tracks, self.stamp_ns = [], None

    def update(self, points_xy: np.ndarray, classes: np.ndarray, stamp_ns: int, v_mps: float,
               omega_radps: float) -> list[Track]:
        """This frame's points (seen at ``stamp_ns``; the vehicle moving at ``v_mps``, ``omega_radps`` since the
        last frame) into the tracks, which it returns. Only a sighting of the object as it was last seen measures
        motion: one of another apparent size (``size_change``: a part came into view or left it) moves the track
        and keeps its velocity (none yet: it still may walk anywhere), because the centroid of the part in view
        moves without the object. A stamp that goes back or jumps over ``memory_s`` (a
        restarted camera, a stall), or an odometry that is not finite, forgets every track."""
        cfg = self.cfg
        dt = 0.0
        if self.stamp_ns is not None:
            dt = (stamp_ns - self.stamp_ns) / 1e9
            if not (0.0 <= dt <= cfg.memory_s) or not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
                self.tracks, dt = [], 0.0
        self.stamp_ns = stamp_ns
        if dt > 0.0 and self.tracks:
            dth = omega_radps * dt
            for t in self.tracks:
                t.turned_rad += dth
                t.centre = ego_motion(t.centre, v_mps, omega_radps, dt)[0]
                t.seen_at = ego_motion(t.seen_at, v_mps, omega_radps, dt)[0]
                if t.velocity is not None:
                    t.velocity = rotate(t.velocity, -dth)[0]
                    if not standing(t, cfg):  # what stands stays put out of sight (its velocity is noise)
                        t.centre = t.centre + t.velocity * dt
        found = blobs(points_xy, classes, cfg)
        pairs = sorted((float(np.hypot(*(b.centre - t.centre))), i, j) for i, b in enumerate(found)
                       for j, t in enumerate(self.tracks))
        used_b, used_t = set(), set()
        for dist, i, j in pairs:
            if i in used_b or j in used_t:
                continue
            t, b = self.tracks[j], found[i]
            since = (stamp_ns - t.seen_ns) / 1e9
            if since <= 0 or dist > t.radius_m + b.radius_m + cfg.max_speed_mps * since:
                continue
            measured = (b.centre - t.seen_at) / since
            s = cfg.velocity_smoothing
            if 1 / cfg.size_change <= b.size / max(t.size, 1e-9) <= cfg.size_change:  # the same part in view
                t.velocity = measured if t.velocity is None else s * measured + (1 - s) * t.velocity
            elif dist > t.radius_m + b.radius_m + cfg.speed_sigma_mps * since:
                # another part, farther from where the track was believed to be than the two parts' extents
                # explain: it moved otherwise than its velocity says (a person waiting at the kerb, lost from view
                # at the side, came back 2 m nearer the path, still "standing", and was yielded to 1.2 s before
                # the collision, measured in the training town): it may walk anywhere again
                t.velocity = None
            t.centre, t.seen_at, t.radius_m, t.cls, t.seen_ns = b.centre, b.centre.copy(), b.radius_m, b.cls, stamp_ns
            t.shape, t.turned_rad, t.size, t.seen_range_m = b.shape, 0.0, b.size, b.range_m
            t.sightings += 1
            used_b.add(i)
            used_t.add(j)
        self.tracks = [t for j, t in enumerate(self.tracks)
                       if j in used_t or (stamp_ns - t.seen_ns) / 1e9 <= cfg.memory_s
                       or (t.hidden(cfg) and (stamp_ns - t.seen_ns) / 1e9 <= cfg.hidden_memory_s)]
        self.tracks += [Track(b.centre, b.radius_m, b.cls, None, stamp_ns, b.centre.copy(), b.shape, size=b.size,
                              seen_range_m=b.range_m)
                        for i, b in enumerate(found) if i not in used_b]
        return self.tracks


def standing(track: Track, cfg: YieldGuardConfig) -> bool:
    """Seen often enough, and slowly enough, to be taken as standing still."""
    slow = cfg.parked_standing_mps if track.cls in cfg.parked else cfg.standing_mps
    return (track.velocity is not None and track.sightings >= cfg.standing_sightings
            and float(np.hypot(*track.velocity)) < slow)


@dataclass(frozen=True)
class YieldView:
    """What the guard saw on one plan: how far along the corridor the nearest moving (or not yet known) track is,
    or will be, in the way (inf if none), how many tracks are in the way, the nearest one's class (-1: none) and
    speed (NaN: not known yet); and the same distance and class for the standing parked tracks."""

    clear_m: float
    tracks_in_way: int
    nearest_class: int
    nearest_speed_mps: float = math.nan
    standing_m: float = math.inf
    standing_class: int = -1


def look(tracks: list[Track], waypoints, route_points, cfg: YieldGuardConfig, now_ns: int) -> YieldView:
    """Where the way is blocked (the module's step 3)."""
    if not tracks:
        return YieldView(math.inf, 0, -1)
    path = corridor_path(waypoints, route_points, cfg)
    t = np.arange(0.0, cfg.horizon_s + 1e-9, cfg.step_s)
    best, best_track, hits = math.inf, None, 0
    still, still_track = math.inf, None
    for tr in tracks:
        unseen = max(0.0, (now_ns - tr.seen_ns) / 1e9)
        stands = standing(tr, cfg)
        if tr.velocity is None:  # (only a track first seen now, or coasting since its single sighting)
            centres = np.repeat(tr.centre[None], len(t), axis=0)
            slack = cfg.unknown_speed_mps * (t + unseen)
        elif stands:
            centres = np.repeat(tr.centre[None], len(t), axis=0)
            grown = 0.0 if tr.cls in cfg.parked else cfg.speed_sigma_mps * min(unseen, cfg.memory_s)
            slack = np.full(len(t), grown)
        else:
            centres = tr.centre + t[:, None] * tr.velocity
            slack = cfg.speed_sigma_mps * (t + unseen)
        parked = stands and tr.cls in cfg.parked
        shape = rotate(tr.shape, -tr.turned_rad) if tr.turned_rad else tr.shape
        pts = (centres[:, None, :] + shape[None]).reshape(-1, 2)
        s, d = along_and_aside(pts, path)
        when = np.repeat(t, len(shape))
        half = cfg.standing_half_width_m if stands else cfg.half_width_m
        inside = ((d <= half + np.repeat(slack, len(shape))) & (s <= cfg.lookahead_m) & (pts[:, 1] > cfg.front_m)
                  & (when <= s / cfg.resume_speed_mps + cfg.arrival_margin_s))
        if inside.any():
            hits += 1
            first = float(s[inside].min())
            if parked:
                if first < still:
                    still, still_track = first, tr
            elif first < best:
                best, best_track = first, tr
    standing_class = still_track.cls if still_track is not None else -1
    if best_track is None:
        return YieldView(math.inf, hits, -1, math.nan, still, standing_class)
    speed = float(np.hypot(*best_track.velocity)) if best_track.velocity is not None else math.nan
    return YieldView(best, hits, best_track.cls, speed, still, standing_class)


class YieldGuard:
    """The guard's state across plans: the tracks, whether it holds the vehicle, and for how many clear plans."""

    def __init__(self, cfg: YieldGuardConfig | None = None) -> None:
        self.cfg = cfg or YieldGuardConfig()
        self.holding = False
        self.clear_plans = 0
        self.tracker = Tracker(self.cfg)

    def step(self, view: YieldView, speed_mps: float, throttle: float) -> tuple[float, str]:
        """The throttle to send and why it was cut ("" when it was not). A moving (or not yet known) track in the
        way holds the vehicle until the way is clear (the module's step 4); a standing one slows it to
        ``creep_mps`` within need(``resume_speed_mps``), so the model can steer past it as it was taught, and stops
        it ``standing_standoff_m`` short (no hold: the next plan looks again)."""
        cfg = self.cfg
        if view.clear_m < cfg.need_m(speed_mps):
            self.holding, self.clear_plans = True, 0
        elif self.holding:
            if view.clear_m >= cfg.need_m(cfg.resume_speed_mps) + cfg.resume_margin_m:
                self.clear_plans += 1
                if self.clear_plans >= cfg.resume_plans:
                    self.holding, self.clear_plans = False, 0
            else:
                self.clear_plans = 0
        if self.holding:
            if view.nearest_class < 0:
                return 0.0, "yielding: the way just cleared"
            moving = "" if not math.isfinite(view.nearest_speed_mps) else \
                (" standing" if view.nearest_speed_mps < cfg.standing_mps else
                 f" moving {view.nearest_speed_mps:.1f} m/s")
            return 0.0, f"yielding to a {CLASS_NAMES[view.nearest_class]}{moving}, {view.clear_m:.1f} m ahead"
        if view.standing_class < 0:
            return throttle, ""
        what = f"a standing {CLASS_NAMES[view.standing_class]}, {view.standing_m:.1f} m ahead"
        if view.standing_m < cfg.need_m(speed_mps, cfg.standing_standoff_m):
            return 0.0, f"stopped short of {what}"
        creep = cfg.creep_mps / cfg.resume_speed_mps  # throttle 1 drives at the speed setting (vehicle.whill)
        if view.standing_m < cfg.need_m(cfg.resume_speed_mps) and throttle > creep:
            return creep, f"slowing past {what}"
        return throttle, ""
