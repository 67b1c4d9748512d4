"""Small pure cores for the process-replay tests (the pipeline cores join the registry as they land)."""

from __future__ import annotations

import math

from bus.core import Core, Out

EARTH_R = 6_378_137.0
ORIGIN = (35.0, 139.0)  # lat, lon of the toy route's frame
ROUTE = ((10.0, 20.0), (30.0, 45.0))  # two route points, metres east / north of ORIGIN


def enu(lat: float, lon: float) -> tuple[float, float]:
    return (math.radians(lon - ORIGIN[1]) * EARTH_R * math.cos(math.radians(ORIGIN[0])),
            math.radians(lat - ORIGIN[0]) * EARTH_R)


class ToyTracker(Core):
    """gnss.fix + imu.heading -> route.local (the two route points in the vehicle frame), on every fix."""

    name = "toytracker"
    inputs = {"gnss": "gnss.fix", "heading": "imu.heading"}
    outputs = ("route.local",)
    rate_hz = 0.0
    wake_on = ("gnss",)
    grace_s = 0.5

    def step(self, inp, now_ns):
        g, h = inp.fresh("gnss"), inp.fresh("heading")
        ok = g is not None and h is not None
        rps = [[0.0, 0.0], [0.0, 0.0]]
        dist = 0.0
        if ok:
            e, n = enu(g["lat_deg"], g["lon_deg"])
            b = h["bearing_rad"]
            fwd, right = (math.sin(b), math.cos(b)), (math.cos(b), -math.sin(b))
            for i, (pe, pn) in enumerate(ROUTE):
                d = (pe - e, pn - n)
                rps[i] = [d[0] * right[0] + d[1] * right[1], d[0] * fwd[0] + d[1] * fwd[1]]
            dist = math.hypot(ROUTE[1][0] - e, ROUTE[1][1] - n)
            self.note = "tracking"
        else:
            self.counters["not_ok"] += 1
            self.note = "; ".join(inp.failures())
        total = math.hypot(*ROUTE[1])
        return [Out("route.local", {
            "route": "toy", "rp1": rps[0], "rp2": rps[1], "index": 0, "count": 2,
            "progress": min(1.0, max(0.0, 1.0 - dist / total)) if ok else 0.0, "distance_to_go_m": dist,
            "arrived": ok and dist < 1.0,
            "gnss_stamp_ns": g.stamp_ns if g is not None else 0,
            "heading_stamp_ns": h.stamp_ns if h is not None else 0,
        }, valid=ok)]
