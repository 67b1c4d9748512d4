"""The yield guard (deepipc.yield_guard): what is in the way, when it stops and lets go, what it remembers, and the
inference node cutting the throttle with it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from deepipc.classes import CLASS_NAMES
from deepipc.yield_guard import Tracker, YieldGuard, YieldGuardConfig, blobs, corridor_path, ego_motion, look

PERSON, CAR, ROAD = (CLASS_NAMES.index(n) for n in ("person", "car", "road"))
STRAIGHT = np.array([[0.0, 1.25], [0.0, 2.5], [0.0, 3.75]])  # cruise: 1.25 m/s straight on
ROUTE = np.array([[0.0, 10.0], [0.0, 20.0]])
CFG = YieldGuardConfig()


def blob(x, y, n=40, cls=PERSON, r=0.15, seed=0):
    """n points of one class around (x, y), as a segmented person's pixels land."""
    rng = np.random.default_rng(seed)
    return np.array([x, y]) + rng.uniform(-r, r, (n, 2)), np.full(n, cls)


def seen(*objs, stamp_ns=0, tracker=None, v=0.0, omega=0.0):
    """Tracks after one frame showing these (x, y[, class]) objects."""
    tracker = tracker or Tracker(CFG)
    pts = [blob(o[0], o[1], cls=o[2] if len(o) > 2 else PERSON, seed=stamp_ns % 1000 + k) for k, o in enumerate(objs)]
    p = np.vstack([q for q, _ in pts]) if pts else np.zeros((0, 2))
    c = np.concatenate([k for _, k in pts]) if pts else np.zeros(0, dtype=int)
    return tracker.update(p, c, stamp_ns, v, omega), tracker


def walk(start, velocity, frames, *, v_ego=0.0, cls=PERSON, step_ns=250_000_000, visible=lambda k: True):
    """A tracker that watched one object walk at ``velocity`` (world-fixed frame axes) while the vehicle drove
    straight at ``v_ego``; returns (tracker, stamp of the last frame)."""
    tr = Tracker(CFG)
    for k in range(frames):
        t = k * step_ns / 1e9
        x, y = start[0] + velocity[0] * t, start[1] + velocity[1] * t - v_ego * t
        objs = [(x, y, cls)] if visible(k) else []
        seen(*objs, stamp_ns=k * step_ns, tracker=tr, v=v_ego)
    return tr, (frames - 1) * step_ns


def test_blobs_are_the_objects_among_the_points():
    p1, c1 = blob(0.0, 3.0, n=30)
    p2, c2 = blob(-2.0, 5.0, n=20, cls=CAR)
    found = blobs(np.vstack([p1, p2]), np.concatenate([c1, c2]), CFG)
    assert len(found) == 2
    a, b = sorted(found, key=lambda o: o.centre[1])
    assert np.allclose(a.centre, [0.0, 3.0], atol=0.1) and a.cls == PERSON and a.points == 30
    assert np.allclose(b.centre, [-2.0, 5.0], atol=0.1) and b.cls == CAR and 0.1 <= b.radius_m <= 0.25


def test_a_person_ahead_within_the_stopping_distance_stops_the_vehicle():
    g = YieldGuard()
    tracks, _ = seen((0.1, 2.5))
    view = look(tracks, STRAIGHT, ROUTE, CFG, 0)
    assert view.nearest_class == PERSON and 2.3 < view.clear_m < 2.7 and view.tracks_in_way == 1
    throttle, why = g.step(view, speed_mps=1.25, throttle=0.9)
    assert throttle == 0.0 and g.holding and why.startswith("yielding to a person, 2.") and why.endswith("m ahead")


def test_far_enough_ahead_it_lets_the_vehicle_drive_on():
    g = YieldGuard()
    view = look(seen((0.0, 6.0))[0], STRAIGHT, ROUTE, CFG, 0)
    assert math.isfinite(view.clear_m)
    assert g.step(view, 1.25, 0.9) == (0.9, "") and not g.holding
    assert CFG.need_m(0.0) == CFG.standoff_m < 6.0 and CFG.need_m(1.25) < 6.0


def lost_from_view(start, unseen_s, *, cls=CAR, approach_frames=2, wander=None, step_ns=250_000_000):
    """A thing seen standing at ``start`` while the vehicle approached at 0.5 m/s (not at all when
    ``approach_frames`` is 0), then not seen: the vehicle goes on for ``approach_frames`` frames and stands; the
    tracks after ``unseen_s`` out of sight and the tracker. ``wander``: the velocity its centroid seemed to have."""
    v_ego = 0.5 if approach_frames else 0.0
    tr, now = walk(start, (0.0, 0.0), CFG.standing_sightings, cls=cls, v_ego=v_ego, step_ns=step_ns)
    if wander is not None:
        tr.tracks[0].velocity = np.array(wander, dtype=np.float64)
    tracks = tr.tracks
    for k, t in enumerate(range(now + step_ns, now + int(unseen_s * 1e9) + 1, step_ns)):
        tracks = seen(stamp_ns=t, tracker=tr, v=v_ego if k < approach_frames else 0.0)[0]
    return tracks, tr


def test_someone_standing_beside_the_path_is_passed_once_tracked():
    # first seen, a person 1.3 m beside the path may walk anywhere: in the way
    assert math.isfinite(look(seen((-1.3, 3.0))[0], STRAIGHT, ROUTE, CFG, 0).clear_m)
    # watched for a second, standing: not in the way; nor a parked car 1.3 m aside
    for cls in (PERSON, CAR):
        tr, now = walk((-1.3, 3.0), (0.0, 0.0), 5, cls=cls)
        assert look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m == math.inf, cls
        assert np.hypot(*tr.tracks[0].velocity) < 0.3
    # a car parked along the path, its near side 1 m from it: its shape counts, not a circle round its centre
    rng = np.random.default_rng(3)
    side = np.stack([rng.uniform(-1.5, -1.0, 200), rng.uniform(1.0, 5.0, 200)], axis=1)
    tr = Tracker(CFG)
    for k in range(4):
        tr.update(side, np.full(200, CAR), k * 250_000_000, 0.0, 0.0)
    assert len(tr.tracks) == 1 and tr.tracks[0].radius_m > 1.0  # a circle of this radius would cover the path
    assert look(tr.tracks, STRAIGHT, ROUTE, CFG, 750_000_000).clear_m == math.inf
    # but a person standing in the path is, for as long as they stand there
    tr, now = walk((0.1, 3.0), (0.0, 0.0), 5)
    assert 2.5 < look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m < 3.0


def test_a_person_walking_towards_the_path_is_in_the_way_before_they_reach_it():
    # 2.5 m to the left, 4 m ahead, crossing to the right at 1.2 m/s: in the path in ~2 s
    tr, now = walk((-3.0, 4.0), (1.2, 0.0), 3)
    view = look(tr.tracks, STRAIGHT, ROUTE, CFG, now)
    assert 3.5 < view.clear_m < 4.5 and 0.9 < view.nearest_speed_mps < 1.5
    assert YieldGuard().step(view, 1.25, 1.0) == (1.0, "")  # 4 m: more than the 2.9 m needed at cruise
    tr, now = walk((-2.5, 2.6), (1.2, 0.0), 3)  # the same, nearer
    assert YieldGuard().step(look(tr.tracks, STRAIGHT, ROUTE, CFG, now), 1.25, 1.0)[1].startswith(
        "yielding to a person moving 1.")
    # the same person walking away from the path, or along the pavement: not in the way
    for velocity in ((-1.2, 0.0), (0.0, 1.2), (0.0, -1.2)):
        tr, now = walk((-2.5, 4.0), velocity, 3)
        assert look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m == math.inf, velocity


def test_a_standing_object_close_beside_the_path_is_passed_and_one_setting_off_is_not():
    # a parked car's corner 0.78 m beside the path, 1.6 m ahead (the model passes such corners): once standing,
    # no uncertainty is added to it
    tr, now = walk((-0.85, 1.6), (0.0, 0.0), CFG.standing_sightings, cls=CAR)
    assert look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m == math.inf
    tr, now = walk((-0.85, 1.6), (0.0, 0.0), CFG.standing_sightings - 1, cls=CAR)  # not yet known to stand
    assert math.isfinite(look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m)
    # a person who stood 1.2 m beside the path, 3 m ahead (in the way only when first seen: they might walk), and
    # sets off across it at 1.2 m/s after plan 5: in the way again by the second plan after
    tr = Tracker(CFG)
    free = []
    for k in range(8):
        x = -1.2 + (1.2 * (k - 5) * 0.25 if k > 5 else 0.0)
        seen((x, 3.0), stamp_ns=k * 250_000_000, tracker=tr)
        free.append(look(tr.tracks, STRAIGHT, ROUTE, CFG, k * 250_000_000).clear_m == math.inf)
    assert not free[0] and all(free[CFG.standing_sightings - 1:6]) and not free[7], free


def test_a_parked_car_in_the_way_is_passed_at_a_creep_and_never_hit():
    """The model steers round parked cars as it was taught; the guard gives it the time (a hold behind the car
    would last for ever) and stops short if it does not steer. A person standing in the way is waited for."""
    g = YieldGuard()
    tr, now = walk((0.2, 2.8), (0.0, 0.0), CFG.standing_sightings, cls=CAR)
    view = look(tr.tracks, STRAIGHT, ROUTE, CFG, now)
    assert view.clear_m == math.inf and view.standing_class == CAR
    assert CFG.need_m(1.25, CFG.standing_standoff_m) < view.standing_m < CFG.need_m(1.25)  # room to creep
    throttle, why = g.step(view, 1.25, 1.0)
    assert throttle == pytest.approx(CFG.creep_mps / CFG.resume_speed_mps)
    assert why.startswith("slowing past a standing car")
    assert not g.holding and g.step(view, 1.25, 0.2) == (0.2, "")  # already slower than a creep: left alone
    tr, now = walk((0.2, 0.7), (0.0, 0.0), CFG.standing_sightings, cls=CAR)
    throttle, why = g.step(look(tr.tracks, STRAIGHT, ROUTE, CFG, now), CFG.creep_mps, 0.3)
    assert throttle == 0.0 and why.startswith("stopped short of a standing car, 0.") and not g.holding
    tr, now = walk((0.2, 2.5), (0.0, 0.0), CFG.standing_sightings, cls=PERSON)
    view = look(tr.tracks, STRAIGHT, ROUTE, CFG, now)
    assert view.standing_class == -1 and 2.0 < view.clear_m < 2.6
    assert g.step(view, 1.25, 1.0)[1].startswith("yielding to a person standing, 2.") and g.holding


def test_what_stands_beside_the_path_the_plan_already_passes_is_not_slowed_for():
    """Only a standing thing the WHILL's outline would touch is in the way: slowing for one the plan clears (the
    margin kept for moving things) changed the model's line and led it into what it was passing. Not yet known
    to stand, or moving, the margin holds."""
    for cls in (CAR, PERSON):
        tr, now = walk((-0.55, 2.5), (0.0, 0.0), CFG.standing_sightings, cls=cls)  # nearest point ~0.41 m aside
        view = look(tr.tracks, STRAIGHT, ROUTE, CFG, now)
        assert view.standing_class == -1 and view.clear_m == math.inf
        assert YieldGuard().step(view, 1.25, 1.0) == (1.0, "")
        tr, now = walk((-0.55, 2.5), (0.0, 0.0), 2, cls=cls)  # seen twice: not yet known to stand
        assert math.isfinite(look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m)
    tr, now = walk((-0.45, 2.5), (0.0, 0.0), CFG.standing_sightings, cls=CAR)  # closer: the outline would touch it
    assert look(tr.tracks, STRAIGHT, ROUTE, CFG, now).standing_class == CAR


def test_a_standing_thing_lost_from_view_close_ahead_is_remembered_where_it_stands():
    """Close in front the camera does not see low things: one the vehicle drove up to and lost from view there stays
    (without drifting on a velocity it never had) until the vehicle is past it. One lost where it was seen, with no
    approach (the vehicle standing, or moved without its wheels turning), is gone; so is one lost further ahead."""
    step = 250_000_000

    def lost(y0, approach_frames, unseen_s):
        return lost_from_view((0.1, y0), unseen_s, approach_frames=approach_frames,
                              wander=(0.15, 0.3))  # the centroid's wander as the thing leaves the view

    tracks, tr = lost(1.25, 2, CFG.memory_s + 3.0)  # last seen 1.0 m ahead, then driven 0.25 m nearer
    assert len(tracks) == 1 and np.allclose(tracks[0].centre, [0.1, 0.75], atol=0.1)
    view = look(tracks, STRAIGHT, ROUTE, CFG, tr.stamp_ns)
    assert YieldGuard().step(view, 1.25, 1.0)[1].startswith("stopped short of a standing car")
    assert seen(stamp_ns=tr.stamp_ns + step, tracker=tr, v=4.0)[0] == []  # 1 m on: behind the vehicle, gone
    assert len(lost(1.25, 2, CFG.hidden_memory_s)[0]) == 1 and lost(1.25, 2, CFG.hidden_memory_s + 0.25)[0] == []
    assert len(lost(1.0, 0, CFG.memory_s)[0]) == 1 and lost(1.0, 0, CFG.memory_s + 0.25)[0] == []  # not approached
    assert lost(3.5, 2, CFG.memory_s + 0.25)[0] == []  # lost 3 m ahead, in view


def test_what_stands_hidden_beside_the_path_does_not_hold_the_vehicle_for_good():
    """A thing remembered out of sight (hidden, close in front) is kept for long; its uncertainty must not swell
    over the plan it stands beside while the vehicle waits, or it holds a vehicle that cannot see it for good. A
    parked class gets none (a car that sets off is large and seen moving), anything else grows for ``memory_s``."""
    def hidden_beside(x, cls, unseen_s):
        tracks, tr = lost_from_view((x, 1.25), unseen_s, cls=cls)
        assert len(tracks) == 1 and tracks[0].hidden(CFG), (x, cls)
        return look(tracks, STRAIGHT, ROUTE, CFG, tr.stamp_ns)

    for unseen_s in (CFG.memory_s + 1.0, 15.0):
        view = hidden_beside(-0.75, CAR, unseen_s)  # its side 0.6 m from the plan: clear of the WHILL's outline
        assert view.standing_m == math.inf and view.clear_m == math.inf, unseen_s
        assert hidden_beside(-1.0, PERSON, unseen_s).clear_m == math.inf, unseen_s  # 0.85 m: beyond 0.38 + 0.4
    # what stands in the plan is still stopped short of after as long
    assert YieldGuard().step(hidden_beside(-0.1, CAR, 15.0), 0.0, 1.0)[1].startswith("stopped short of a standing car")


def test_a_standing_person_seen_again_far_from_where_they_stood_may_walk_anywhere():
    """A person waiting at the kerb, lost from view, comes back nearer the path as another part of them (more in
    view): the size rule would keep their "standing" velocity, but the shift is more than any part of them explains:
    they set off, and are yielded to as one that may walk anywhere. A shift within their extent keeps them standing."""
    step = 250_000_000

    def back_at(x):
        tr, now = walk((3.0, 2.6), (0.0, 0.0), CFG.standing_sightings + 2)
        assert look(tr.tracks, STRAIGHT, ROUTE, CFG, now).clear_m == math.inf  # standing 2.8 m aside: passed
        for k in range(1, 6):  # 1.25 s out of sight
            seen(stamp_ns=now + k * step, tracker=tr)
        now += 6 * step
        p, c = blob(x, 2.6, n=160, seed=7)  # four times the pixels: another part in view
        tracks = tr.update(p, c, now, 0.0, 0.0)
        assert len(tracks) == 1 and tracks[0].sightings == CFG.standing_sightings + 3
        return tracks[0], look(tracks, STRAIGHT, ROUTE, CFG, now)

    track, view = back_at(1.2)  # 1.8 m nearer the path
    assert track.velocity is None and math.isfinite(view.clear_m)
    assert YieldGuard().step(view, 1.25, 1.0)[1].startswith("yielding to a person")
    track, view = back_at(2.8)  # 0.2 m: a part of them that was out of view
    assert track.velocity is not None and view.clear_m == math.inf


def test_a_sighting_of_part_of_the_object_does_not_measure_motion():
    """A person standing at the edge of the view as the vehicle passes: the part still in view (the far part), or
    the part coming into view, seems to walk ahead. Such sightings (of another apparent size) move the track but
    keep its velocity, so it stays standing."""
    def passing(grow=1.0):
        tr = Tracker(CFG)
        for k in range(8):
            seen_y = 3.0 - 1.25 * k * 0.25 + (0.4 * (k - 3) * 0.25 if k > 3 else 0.0)  # wanders ahead from plan 4
            # a whole object's pixels grow as 1/distance^2; a part coming into view grows them faster
            n = int(40 * (0.9 ** 2 + 3.0 ** 2) / (0.9 ** 2 + seen_y ** 2) * (grow ** (k - 3) if k > 3 else 1.0))
            p, c = blob(-0.9, seen_y, n=n, seed=k)
            tr.update(p, c, k * 250_000_000, 1.25, 0.0)
        return tr.tracks[0]
    whole = passing()
    assert float(np.hypot(*whole.velocity)) > CFG.standing_mps  # the wander, taken as motion
    for grow in (1.6, 1 / 1.6):  # coming into view, going out of it
        part = passing(grow)
        assert float(np.hypot(*part.velocity)) < 0.1 and part.sightings == 8
        assert np.allclose(part.centre, [-0.9, 3.0 - 1.25 * 7 * 0.25 + 0.4], atol=0.15)  # where it was seen
    with pytest.raises(ValueError, match="one class per point"):
        blobs(blob(0.0, 2.0)[0], np.zeros(3, dtype=int), CFG)


def test_a_few_mislabelled_pixels_never_stop_the_vehicle():
    pts, cls = blob(0.0, 2.0, n=CFG.min_points - 1)
    assert Tracker(CFG).update(pts, cls, 0, 0.0, 0.0) == []
    pts, cls = blob(0.0, 2.0, n=CFG.min_points)
    assert len(Tracker(CFG).update(pts, cls, 0, 0.0, 0.0)) == 1
    assert Tracker(CFG).update(np.full((50, 2), np.nan), np.full(50, PERSON), 0, 0.0, 0.0) == []


def test_the_corridor_follows_the_plan_round_a_bend():
    left_turn = np.array([[-0.3, 1.2], [-1.2, 2.2], [-2.4, 2.8]])
    path = corridor_path(left_turn, ROUTE, CFG)
    assert np.allclose(path[:4], np.vstack([[0, 0], left_turn])) and len(path) == 5
    tr, now = walk((-2.4, 2.8), (0.0, 0.0), 3)
    assert math.isfinite(look(tr.tracks, left_turn, ROUTE, CFG, now).clear_m)  # on the bend
    tr, now = walk((0.5, 6.5), (0.0, 0.0), 3)
    assert look(tr.tracks, left_turn, ROUTE, CFG, now).clear_m == math.inf  # straight on, where it does not go


def test_a_stopping_plan_looks_along_the_route_instead():
    stopping = np.array([[0.0, 0.1], [0.0, 0.15], [0.0, 0.2]])  # shorter than short_plan_m
    right = np.array([[4.0, 4.0], [8.0, 8.0]])
    assert np.allclose(corridor_path(stopping, right, CFG)[1], [4.0, 4.0])
    tr, now = walk((2.0, 2.0), (0.0, 0.0), 3)
    assert math.isfinite(look(tr.tracks, stopping, right, CFG, now).clear_m)
    # a plan that ends behind the vehicle (an untrained model's) is no way to go either
    backwards = np.array([[0.4, -0.4], [0.7, -0.8], [1.0, -1.3]])
    assert np.allclose(corridor_path(backwards, right, CFG)[1], [4.0, 4.0])
    # neither a plan nor a route with length: straight ahead
    assert np.allclose(corridor_path(np.zeros((3, 2)), np.zeros((2, 2)), CFG)[1], [0.0, 1.0])


def test_it_lets_go_only_after_plans_clear_for_the_distance_needed_at_cruise():
    g = YieldGuard()
    g.step(look(seen((0.0, 2.0))[0], STRAIGHT, ROUTE, CFG, 0), 1.0, 0.9)
    assert g.holding
    # stopped now; the person 2.5 m away, beyond the standstill need (1.5 m) but within cruise's (2.9 + 0.5 m)
    tr, now = walk((0.0, 2.5), (0.0, 0.0), 4)
    for _ in range(4):
        assert g.step(look(tr.tracks, STRAIGHT, ROUTE, CFG, now), 0.0, 0.9)[0] == 0.0
    clear = look([], STRAIGHT, ROUTE, CFG, now)
    throttle, why = g.step(clear, 0.0, 0.9)
    assert throttle == 0.0 and why == "yielding: the way just cleared"  # one clear plan is not enough
    assert g.step(clear, 0.0, 0.9) == (0.9, "") and not g.holding  # the second lets go
    # a person reappearing resets the count
    g.step(look(seen((0.0, 1.0))[0], STRAIGHT, ROUTE, CFG, 0), 0.0, 0.9)
    g.step(clear, 0.0, 0.9)
    g.step(look(seen((0.0, 3.0))[0], STRAIGHT, ROUTE, CFG, 0), 0.0, 0.9)
    assert g.step(clear, 0.0, 0.9)[0] == 0.0


def test_ego_motion_carries_world_points_into_the_new_frame():
    p = np.array([[0.0, 5.0], [1.0, 2.0]])
    assert np.allclose(ego_motion(p, 1.0, 0.0, 1.0), [[0.0, 4.0], [1.0, 1.0]])  # 1 m straight on
    # a quarter turn to the left on a 1 m radius: the vehicle ends at (-1, 1) facing -x; a point at (-1, 3)
    # is then 2 m to its right
    q = ego_motion(np.array([[-1.0, 3.0]]), math.pi / 2, math.pi / 2, 1.0)
    assert np.allclose(q, [[2.0, 0.0]], atol=1e-9)
    # a standing object watched while the vehicle drives and turns keeps a velocity near zero
    tr = Tracker(CFG)
    world = np.array([[-1.0, 3.0]])
    pose_pts = world
    for k in range(6):
        seen((*pose_pts[0],), stamp_ns=k * 250_000_000, tracker=tr, v=0.5, omega=0.4)
        pose_pts = ego_motion(pose_pts, 0.5, 0.4, 0.25)
    assert len(tr.tracks) == 1 and np.hypot(*tr.tracks[0].velocity) < 0.3


def test_a_person_who_walked_out_of_view_at_the_side_is_still_yielded_to():
    """The case behind the tracks' memory: a person crossing from the left at 1 m/s leaves the camera's view 2.7 m
    aside and 3.7 m ahead and steps into the path unseen, while the vehicle drives on at 1.25 m/s."""
    g = YieldGuard()
    step_ns = 250_000_000
    tr, now = walk((-3.3, 4.2), (1.0, 0.0), 3, v_ego=1.25)  # seen for half a second, then not at all
    stopped_at = None
    for k in range(3, 12):
        t = k * step_ns
        x_true, y_true = -3.3 + 1.0 * t / 1e9, 4.2 - 1.25 * t / 1e9
        tracks = seen(stamp_ns=t, tracker=tr, v=1.25)[0]
        assert len(tracks) == 1 and tracks[0].velocity is not None
        assert np.allclose(tracks[0].centre, [x_true, y_true], atol=0.35)  # it coasts where the person walks
        if g.step(look(tracks, STRAIGHT, ROUTE, CFG, t), 1.25, 1.0)[0] == 0.0:
            stopped_at = t / 1e9
            break
    assert stopped_at is not None and 4.2 - 1.25 * stopped_at > CFG.standoff_m, stopped_at
    # out of sight longer than memory_s, it is forgotten
    tr, now = walk((-3.3, 4.2), (1.0, 0.0), 3)
    assert len(seen(stamp_ns=now + int(CFG.memory_s * 1e9), tracker=tr)[0]) == 1
    assert seen(stamp_ns=now + int((CFG.memory_s + 0.25) * 1e9), tracker=tr)[0] == []


def test_the_tracks_are_forgotten_on_a_stamp_that_goes_back_or_jumps():
    for later, v in ((9 * 10**9, 0.0), (20 * 10**9, 0.0), (10 * 10**9 + 1, math.nan)):
        tr = Tracker(CFG)
        seen((0.0, 5.0), stamp_ns=10 * 10**9, tracker=tr)
        assert seen(stamp_ns=later, tracker=tr, v=v)[0] == [], (later, v)  # a restarted clock, a stall, bad odometry


@pytest.mark.parametrize("field,value,needle", [
    ("half_width_m", 0.0, "half_width_m must be a positive number"),
    ("decel_mps2", math.nan, "decel_mps2 must be a positive number"),
    ("standoff_m", -1.0, "standoff_m must be a number >= 0"),
    ("min_points", 0, "min_points must be an integer >= 1"),
    ("classes", (99,), "classes must be class indices"),
    ("classes", (), "classes must be class indices"),
    ("velocity_smoothing", 0.0, "velocity_smoothing must be in"),
    ("standing_half_width_m", -0.1, "standing_half_width_m must be a positive number"),
    ("hidden_memory_s", math.inf, "hidden_memory_s must be a number >= 0"),
    ("size_change", 1.0, "size_change must be a number > 1"),
])
def test_a_bad_config_is_refused_naming_the_field(field, value, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        dataclasses.replace(CFG, **{field: value})


# -- the inference node ----------------------------------------------------------------------------------------------
class PersonAhead:
    """A tiny untrained predictor whose segmentation is overwritten: a person in the middle columns of the lower
    half, on a depth of ``depth_m`` everywhere (the point cloud is the real one of the frame)."""

    def __init__(self):
        from deepipc.inference import Predictor

        self.inner = Predictor.untrained("tiny", backend="eager", seed=0)

    def __call__(self, obs):
        pred = self.inner(obs)
        seg = np.full_like(pred.seg_class_map, ROAD)
        h, w = seg.shape
        seg[h // 2:, w // 2 - 4:w // 2 + 4] = PERSON
        return dataclasses.replace(pred, seg_class_map=seg, throttle=0.8)

    def reset(self):
        self.inner.reset()


def _plan(guard, depth_m):
    from bus.codec import decode, encode
    from bus.core import CoreRunner
    from bus.messages import example
    from nodes.inference import InferenceCore, make_yield_guard
    from units import NS

    core = InferenceCore(PersonAhead(), model_name="untrained-tiny", publish_images=False,
                         yield_guard=make_yield_guard(guard))
    r = CoreRunner(core, start_ns=0)
    f, a = example("RGBD", height=720, width=1280)
    f.update(fx=700.0, fy=700.0, cx=640.0, cy=360.0, color_order="bgr")
    a["depth"][:] = depth_m
    r.receive("camera", *encode("RGBD", f, a, seq=1, stamp_ns=NS - 30_000_000, source="cam", gen=1), NS)
    rf, _ = example("LocalRoute")
    rf.update(rp1=[0.0, 10.0], rp2=[0.0, 20.0])
    r.receive("route", *encode("LocalRoute", rf, seq=1, stamp_ns=NS - 1, source="loc", gen=1), NS)
    wf, _ = example("WhillState")
    wf.update(left_radps=0.0, right_radps=0.0)
    r.receive("whill", *encode("WhillState", wf, seq=1, stamp_ns=NS - 2, source="w", gen=1), NS)
    out = r.step(NS + 1000)
    assert len(out) == 1
    return core, decode(out[0].payload, out[0].attachment, expect=("Prediction", 1))


def test_the_inference_node_cuts_the_throttle_for_a_person_in_the_way():
    core, m = _plan("on", depth_m=1.2)
    assert m["throttle"] == 0.0 and m["yielding"] and m["yield_reason"].startswith("yielding to a person, 1.")
    assert 1.0 < m["clear_m"] < 1.3 and core.counters["yield_stops"] == 1 and "yielding" in core.note
    core, m = _plan("on", depth_m=6.0)  # far enough: the model's throttle goes out
    assert m["throttle"] == pytest.approx(0.8) and not m["yielding"] and m["yield_reason"] == ""
    core, m = _plan("off", depth_m=1.2)  # --yield-guard off: the model's throttle, the fields absent
    assert m["throttle"] == pytest.approx(0.8) and "yielding" not in m.fields and "clear_m" not in m.fields


def test_a_bad_yield_guard_choice_is_refused():
    from nodes.inference import make_yield_guard

    with pytest.raises(ValueError, match="--yield-guard must be on or off"):
        make_yield_guard("maybe")
