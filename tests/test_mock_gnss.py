"""Mock RTK-GNSS: noise statistics of a fixed and a float solution, fields, rate, outages."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers_mock.geo import C_EQUATORIAL_M, C_MERIDIONAL_M, GeoOrigin
from drivers_mock.gnss import GnssOptions, MockGnss
from bus.core import Core, Out
from bus.lockstep import Lockstep, decoded
from units import NS

ORIGIN = GeoOrigin(34.7, 137.4, 30.0)
TRUE_XY = (120.0, -35.0)


class StillPose(Core):
    """A vehicle standing at TRUE_XY (the plant, reduced to what the GNSS reads)."""

    name = "pose"
    inputs: dict = {}
    outputs = ("sim.pose",)
    rate_hz = 10.0

    def step(self, inp, now_ns):
        return [Out("sim.pose", {"x_m": TRUE_XY[0], "y_m": TRUE_XY[1], "yaw_rad": 0.3, "v_mps": 0.0,
                                 "omega_radps": 0.0, "collision": False, "off_road": False, "sim_time_ns": now_ns})]


def fixes(options: GnssOptions, seconds: float, seed: int = 0):
    ls = Lockstep()
    out = []
    ls.tap(lambda m, t: out.append((t / NS, decoded(m))) if m.name == "gnss.fix" else None)
    ls.add(StillPose())
    ls.add(MockGnss(ORIGIN, options, seed=seed))
    ls.run_for(seconds)
    return out


def to_metres(lat, lon):
    """The paper's equations, relative to the origin."""
    return ((lon - ORIGIN.lon_deg) * C_EQUATORIAL_M * math.cos(math.radians(ORIGIN.lat_deg)) / 360,
            (lat - ORIGIN.lat_deg) * C_MERIDIONAL_M / 360)


@pytest.fixture(scope="module")
def rtk():
    return fixes(GnssOptions(), 300.0)


def test_rtk_fixed_noise_is_centimetre_level(rtk):
    err = np.array([to_metres(m["lat_deg"], m["lon_deg"]) for _, m in rtk]) - np.array(TRUE_XY)
    std = err.std(axis=0)
    assert np.all((0.006 < std) & (std < 0.016)), std  # ~1 cm per axis, as an RTK fixed solution
    assert np.abs(err.mean(axis=0)).max() < 0.006, "no bias beyond the slow wander"
    assert np.linalg.norm(err, axis=1).max() < 0.07
    # the slow part is correlated over seconds: neighbouring fixes are alike, far apart ones are not
    e = err[:, 0] - err[:, 0].mean()
    lag1 = np.corrcoef(e[:-1], e[1:])[0, 1]
    lag300 = np.corrcoef(e[:-300], e[300:])[0, 1]
    assert lag1 > 0.3 and abs(lag300) < 0.2


def test_fix_fields_and_rate(rtk):
    assert len(rtk) == pytest.approx(10 * 300, abs=2)
    m = rtk[-1][1]
    assert m.valid and m["fix_quality"] == 4 and m["rtk"] == "fixed"
    assert 0.008 < m["h_acc_m"] < 0.02 and m["v_acc_m"] > m["h_acc_m"]
    assert 16 <= m["num_sv"] <= 28
    assert m["alt_m"] == pytest.approx(ORIGIN.alt_m + GnssOptions().antenna_height_m, abs=0.1)


def test_float_fix_is_decimetre_level():
    out = fixes(GnssOptions(float_fix=True), 200.0)
    err = np.array([to_metres(m["lat_deg"], m["lon_deg"]) for _, m in out]) - np.array(TRUE_XY)
    assert np.linalg.norm(err, axis=1).mean() > 0.05
    assert all(m["fix_quality"] == 5 and m["rtk"] == "float" for _, m in out)
    assert out[0][1]["h_acc_m"] > 0.2


def test_outages_report_no_fix_or_go_silent():
    opt = GnssOptions(dropout_per_min=6.0, dropout_s=2.0)
    out = fixes(opt, 120.0, seed=3)
    bad = [m for _, m in out if not m.valid]
    assert bad, "some outages in two minutes at 6 per minute"
    assert all(m["fix_quality"] == 0 and m["rtk"] == "none" and math.isnan(m["lat_deg"]) for m in bad)
    # an outage lasts dropout_s: runs of about 20 messages at 10 Hz
    flags = np.array([m.valid for _, m in out])
    starts = np.nonzero(flags[:-1] & ~flags[1:])[0]
    ends = np.nonzero(~flags[:-1] & flags[1:])[0]
    runs = [e - s for s, e in zip(starts, ends[ends > starts[0]])]
    assert runs and all(18 <= r <= 22 for r in runs)
    silent = fixes(GnssOptions(dropout_per_min=6.0, dropout_s=2.0, dropout_silent=True), 120.0, seed=3)
    assert all(m.valid for _, m in silent) and len(silent) == len(out) - len(bad)


def test_no_fix_until_the_pose_arrives():
    ls = Lockstep()
    out = []
    ls.tap(lambda m, t: out.append(decoded(m)))
    ls.add(MockGnss(ORIGIN))
    ls.run_for(0.5)
    assert out and all(not m.valid and m["fix_quality"] == 0 for m in out)
