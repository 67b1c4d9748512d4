"""The benchmark over unseen towns (``study.towns``): which towns, the causes of take-overs, the one table."""

from __future__ import annotations

import math

import pytest

from study.towns import CAUSES, cause_of, causes, town_seeds, towns_markdown, towns_table


def test_the_towns_driven():
    assert town_seeds(None, None, 0) == [0]  # neither: the one --world-seed, as before
    assert town_seeds(3, None, 0) == [1, 2, 3]  # not 0: the shipped checkpoints' training town
    assert town_seeds(None, "7, 2,11", 0) == [7, 2, 11]
    for towns, seeds, what in ((0, None, ">= 1"), (2, "3", "not both"), (None, "1,x", "'x' is not an integer"),
                               (None, "1,-2", "negative"), (None, "4,4", "given twice"), (None, ",", "empty")):
        with pytest.raises(ValueError, match=what):
            town_seeds(towns, seeds, 0)


def test_every_reason_the_safety_driver_gives_has_a_cause():
    # the strings drivers_mock.safety writes
    assert cause_of("collided") == "collided"
    assert cause_of("collision in 1.2 s") == "imminent collision"
    assert cause_of("leaving the drivable area in 0.8 s") == "leaving the drivable area"
    assert cause_of("2.1 m off the route") == "off the route"
    assert cause_of("collision with a pedestrian in 1.2 s") == "imminent collision with a moving agent"
    assert cause_of("collision with a vehicle in 0.4 s") == "imminent collision with a moving agent"
    assert cause_of("stood still for 15 s") == "stood still"
    assert cause_of("a goose") == "other"  # counted, never dropped
    assert causes([{"reason": "collision in 1.0 s"}, {"reason": "repositioned"}, {"reason": "collided"}]) == \
        {"collided": 1, "imminent collision": 1, "imminent collision with a moving agent": 0,
         "leaving the drivable area": 0, "off the route": 0, "stood still": 0, "other": 0}


def _rec(ws, cond, seed, route, interventions, progress=1.0, length=100.0, reasons=(), collisions=0):
    return {"world_seed": ws, "condition": cond, "run_seed": seed, "route": route, "interventions": interventions,
            "progress": progress, "route_length_m": length, "completed": progress >= 1.0, "collisions": collisions,
            "events": [{"reason": r} for r in reasons]}


def test_the_table_per_town_and_over_all_towns():
    recs = [_rec(1, "noon", 1, "a", 1, reasons=["collision in 1.0 s"]), _rec(1, "noon", 1, "b", 0),
            _rec(1, "noon", 2, "a", 0), _rec(1, "noon", 2, "b", 0, progress=0.5, collisions=1),
            _rec(2, "noon", 1, "a", 2, reasons=["collided", "3.0 m off the route", "repositioned"]),
            _rec(2, "noon", 1, "b", 0)]
    rows = towns_table(recs)
    assert [(r["town"], r["condition"]) for r in rows] == [(1, "noon"), (2, "noon"), ("all", "noon")]
    t1, t2, every = rows
    assert t1["runs"] == 2 and t1["interventions_per_run_mean"] == 0.5 and t1["interventions_per_run_std"] == 0.5
    assert t1["km"] == pytest.approx(0.35) and t1["interventions_per_km"] == pytest.approx(1 / 0.35)
    assert t1["completed_fraction"] == 0.75 and t1["collisions"] == 1 and t1["cause_imminent_collision"] == 1
    assert t2["cause_collided"] == 1 and t2["cause_off_the_route"] == 1 and t2["repositioned"] == 1
    assert every["towns"] == 2 and every["runs"] == 3 and every["interventions"] == 3
    assert every["interventions_per_run_mean"] == pytest.approx(1.0)  # runs (1,1)=1, (1,2)=0, (2,1)=2
    assert sum(every[f"cause_{c.replace(' ', '_')}"] for c in CAUSES) == every["interventions"]
    md = towns_markdown(rows, "m")
    assert md.count("\n| ") == 4 and "| **all** | noon | 3 | 1.00 +- 0.82 |" in md


def test_a_town_with_nothing_driven_gives_nan_not_a_crash():
    rows = towns_table([_rec(1, "noon", 1, "a", 0, progress=0.0)])
    assert math.isnan(rows[0]["interventions_per_km"]) and rows[0]["km"] == 0.0


def test_a_drive_the_expert_cannot_complete_is_blocked_and_kept_out_of_the_scores():
    recs = [_rec(3, "noon", 1, "a", 0), _rec(3, "noon", 1, "b", 1, progress=0.8, reasons=["2.5 m off the route"])]
    recs[0]["expert_completed"] = True
    recs[1]["expert_completed"] = False  # a run's parked cars block route b for everyone
    row = towns_table(recs)[0]
    assert row["blocked"] == 1 and row["blocked_drives"] == "town 3 b r1"
    assert row["route_drives"] == 1 and row["interventions"] == 0 and row["completed_fraction"] == 1.0
    assert row["cause_off_the_route"] == 0 and row["km"] == pytest.approx(0.1)
    unchecked = towns_table([_rec(3, "noon", 1, "b", 1, progress=0.8)])[0]  # no check made: scored as driven
    assert unchecked["blocked"] == 0 and unchecked["interventions"] == 1
