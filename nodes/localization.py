"""Localization: the route's two current points in the vehicle frame, from GNSS and the IMU bearing.

Paper eqs. 2-4 (``deepipc.geodesy``) and its switching rule (``deepipc.route.RouteProgress``): two route points are
given at a time, the first is dropped once the vehicle is within 4 m of it, the last stays until arrival. Runs on
every GNSS fix (10 Hz), using the latest heading. The output is ``valid`` only when both inputs are fresh and
valid and the fix is usable (``--min-fix``: RTK fixed by default would stop the vehicle on a float fix, so the
default accepts float too) and no worse than ``--max-h-acc`` by the receiver's own horizontal accuracy estimate
(a float fix wanders ~0.35 m, a multipath jump near buildings is metres and the receiver's estimate grows with
it: 1 m by default, where the first route point, at least 4 m ahead, turns by up to ~14 degrees; a fix that
reports no estimate, NMEA GGA without GST, is not checked); otherwise it still publishes (invalid) so consumers can tell a dead node from a
degraded one.

The route comes from a file (``--route-file FILE``, with ``--route NAME`` when the file holds several): GeoJSON
(a FeatureCollection of named LineStrings, one Feature or a LineString; coordinates [lon, lat]) or the project's
``{"name": ..., "points": [[lat, lon], ...]}`` (``deepipc.route_file``). The node knows nothing of the simulated
town, so it runs the same with a real GNSS: on a vehicle the file is a route of the real world; in the simulated
world the launcher gives it the town's routes, exported by ``deepipc world --export-routes`` before the run.

A restart does not send the vehicle back to the route's first point: run by a launcher (``DEEPIPC_RUN_DIR`` set),
the node keeps how far along the route it is (``route_progress.json`` in the run folder, written when a point is
dropped), and a new life (a restart, a promoted standby) resumes from there for the same route. Without it, a
restarted node gave the first route point again, behind a vehicle 40 m along, and the model turned back toward it
(measured: the safety driver took over 3 s after the node's kill -9).
"""

from __future__ import annotations

import argparse
import logging
import math

from deepipc.geodesy import route_points_to_local
from deepipc.route import PAPER_REACH_RADIUS_M, GeoRoute, RouteProgress
from deepipc.route_file import read_route
from bus.core import Core, Inputs, Out
from bus.files import RunState

PROGRESS_FILE = "route_progress.json"
DEFAULT_MAX_H_ACC_M = 1.0  # see the module docstring

log = logging.getLogger(__name__)
RTK_RANK = {"none": 0, "float": 1, "fixed": 2}


class LocalizationCore(Core):
    name = "localization"
    inputs = {"gnss": "gnss.fix", "heading": "imu.heading"}
    outputs = ("route.local",)
    rate_hz = 0.0
    wake_on = ("gnss",)

    def __init__(self, route: GeoRoute, *, reach_radius_m: float = PAPER_REACH_RADIUS_M, min_fix: str = "float",
                 mounting_bias_rad: float = 0.0, max_h_acc_m: float = DEFAULT_MAX_H_ACC_M):
        super().__init__()
        if min_fix not in RTK_RANK:
            raise ValueError(f"min_fix must be one of {', '.join(RTK_RANK)}, got {min_fix!r}")
        if not (math.isfinite(max_h_acc_m) and max_h_acc_m > 0):
            raise ValueError(f"max_h_acc_m must be a finite number of metres > 0, got {max_h_acc_m!r}")
        self.max_h_acc_m = max_h_acc_m
        self.route = route
        self.progress = RouteProgress(route.points, reach_radius_m)
        self.min_fix = min_fix
        self.mounting_bias_rad = mounting_bias_rad
        self.last: tuple[list, list] = ([0.0, 0.0], [0.0, 0.0])
        # Restart persistence (set by ``build`` under a launcher), applied at the first step: a standby is built
        # long before it runs.
        self.load_progress = None  # () -> dict | None
        self.persist = None  # (dict) -> None
        self._resumed = False
        self._saved_index: int | None = None

    def resume(self, saved: dict | None) -> str:
        """Continues from the route point an earlier life had reached, if it was on this route."""
        if saved is None:
            return "no earlier route progress: from the route's first point"
        if saved.get("route") != self.route.name or saved.get("count") != len(self.route.points):
            return "the earlier route progress is of another route: from the route's first point"
        i = saved.get("index")
        if type(i) is not int or not 0 <= i <= len(self.route.points):
            return f"the earlier route progress has no usable index ({i!r}): from the route's first point"
        self.progress.index = i
        return f"resumed the route at point {i}/{len(self.route.points)}"

    def step(self, inp: Inputs, now_ns: int) -> list[Out]:
        fix, heading = inp.latest.get("gnss"), inp.latest.get("heading")
        if not self._resumed and self.load_progress is not None:
            self._resumed = True
            log.info("localization: %s", self.resume(self.load_progress()))
        if fix is None:
            return []
        problems = inp.failures("gnss", "heading")
        if fix.valid and RTK_RANK[fix["rtk"]] < RTK_RANK[self.min_fix]:
            problems.append(f"gnss: fix {fix['rtk']} below the required {self.min_fix}")
        h_acc = fix["h_acc_m"]
        if fix.valid and math.isfinite(h_acc) and h_acc > self.max_h_acc_m:  # NaN: the receiver gave no estimate
            problems.append(f"gnss: horizontal accuracy {h_acc:.2f} m worse than the accepted {self.max_h_acc_m:g} m")
        usable = fix.valid and math.isfinite(fix["lat_deg"]) and math.isfinite(fix["lon_deg"])
        dist_to_go = self.route.length_m
        if usable:
            lat, lon = fix["lat_deg"], fix["lon_deg"]
            pair = self.progress.update(lat, lon)
            if self.persist is not None and self.progress.index != self._saved_index:
                self._saved_index = self.progress.index
                self.persist({"route": self.route.name, "count": len(self.route.points),
                              "index": self.progress.index})
            i = min(self.progress.index, len(self.route.points) - 1)
            dist_to_go = self.progress.distance_to(i, lat, lon) + float(self.route.remaining[i])
            if self.progress.reached_goal:
                dist_to_go = 0.0
            if heading is not None:
                local = route_points_to_local(pair, lat, lon, heading["bearing_rad"], self.mounting_bias_rad)
                self.last = (local[0].tolist(), local[1].tolist())
        valid = usable and heading is not None and not problems
        self.note = f"route {self.route.name}: point {self.progress.index}/{len(self.route.points)}" + (
            f"; {'; '.join(problems)}" if problems else "")
        if not valid:
            self.counters["invalid_outputs"] += 1
        progress = 1.0 - dist_to_go / self.route.length_m if self.route.length_m > 0 else 1.0
        return [Out("route.local", {
            "route": self.route.name, "rp1": self.last[0], "rp2": self.last[1],
            "index": min(self.progress.index, len(self.route.points) - 1), "count": len(self.route.points),
            "progress": min(1.0, max(0.0, progress)), "distance_to_go_m": max(0.0, dist_to_go),
            "arrived": self.progress.reached_goal,
            "gnss_stamp_ns": fix.stamp_ns, "heading_stamp_ns": heading.stamp_ns if heading is not None else 0,
        }, valid=valid, stamp_ns=fix.stamp_ns)]


def add_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("localization")
    g.add_argument("--route-file", required=True, metavar="FILE",
                   help="the route: GeoJSON (LineStrings, [lon, lat]) or the project's JSON "
                        "{\"name\": ..., \"points\": [[lat, lon], ...]}")
    g.add_argument("--route", default=None, metavar="NAME",
                   help="which route of the file (needed when it holds several; '' is none given)")
    g.add_argument("--reach-radius", type=float, default=PAPER_REACH_RADIUS_M,
                   help="drop a route point once within this many metres (paper: 4)")
    g.add_argument("--min-fix", default="float", choices=tuple(RTK_RANK), help="the worst GNSS fix accepted")
    g.add_argument("--max-h-acc", type=float, default=DEFAULT_MAX_H_ACC_M, metavar="M",
                   help=f"the worst horizontal accuracy (the receiver's own estimate, m) accepted "
                        f"(default {DEFAULT_MAX_H_ACC_M:g})")
    g.add_argument("--mounting-bias-deg", type=float, default=0.0,
                   help="IMU yaw mounting bias added to the bearing (the authors' vehicle: 7.5)")


def load_route(args: argparse.Namespace) -> GeoRoute:
    return read_route(args.route_file, args.route or None)


def build(args: argparse.Namespace) -> LocalizationCore:
    core = LocalizationCore(load_route(args), reach_radius_m=args.reach_radius, min_fix=args.min_fix,
                            mounting_bias_rad=math.radians(args.mounting_bias_deg), max_h_acc_m=args.max_h_acc)
    state = RunState.of_run(PROGRESS_FILE, log)
    if state is not None:
        core.load_progress, core.persist = state.load, state.save
    return core


def main(argv: list[str] | None = None) -> int:
    from bus.shell import node_main

    return node_main("localization", build, argv, add_args)


if __name__ == "__main__":
    raise SystemExit(main())
