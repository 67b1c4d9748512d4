"""The camera draws moving agents where they are at the frame's simulated time: colour, depth and their classes."""

from __future__ import annotations

import numpy as np

from drivers_mock import classes as C
from drivers_mock import testing
from drivers_mock.render import ZED_HD720, Renderer, RenderOptions
from drivers_mock.scene import Scene

EXACT = RenderOptions(sensor_noise=False, depth_artifacts=False)
# a pedestrian crossing 8 m ahead (in the middle of the picture at t = 4 s, well off to the left at t = 0) and a
# car driving across 15 m ahead (in the middle at t = 5 s)
AGENTS = [{"kind": "person", "path": [[8.0, 6.0], [8.0, -6.0]], "speed_mps": 1.5, "start_s": 0.0},
          {"kind": "car", "path": [[15.0, 18.0], [15.0, -18.0]], "speed_mps": 4.0, "start_s": 0.0, "leaves": True}]


def _renderer(agents="moving", world_agents=AGENTS):
    scene = Scene(testing.tiny_world(agents=world_agents, extent=(-20.0, -20.0, 60.0, 20.0)), agents=agents,
                  cache_dir=testing.cache_dir())
    return Renderer(scene, "noon", options=EXACT)


def _middle(f):
    h, w = f.labels.shape
    return f.labels[h // 3:, w // 2 - 60:w // 2 + 60], f.depth[h // 3:, w // 2 - 60:w // 2 + 60]


def test_a_crossing_pedestrian_and_a_car_are_drawn_where_they_are_at_the_frames_time():
    r = _renderer()
    early = r.render(0.0, 0.0, 0.0, frame_index=0, t_s=0.0)
    lab, _ = _middle(early)
    assert not (lab == C.ID["person"]).any() and not (lab == C.ID["car"]).any()
    person = r.render(0.0, 0.0, 0.0, frame_index=0, t_s=4.0)
    lab, dep = _middle(person)
    on = lab == C.ID["person"]
    assert on.sum() > 500
    assert 6.5 < float(np.median(dep[on])) < 8.0  # depth along the optical axis: 8 m less the camera's mount
    assert (person.bgr != early.bgr).any()
    car = r.render(0.0, 0.0, 0.0, frame_index=0, t_s=4.5)
    lab, dep = _middle(car)
    assert (lab == C.ID["car"]).sum() > 500
    # the car drives off the end of its path and is gone; the pedestrian stands on the far side
    gone = r.render(0.0, 0.0, 0.0, frame_index=0, t_s=30.0)
    assert not (gone.labels == C.ID["car"]).any()


def test_static_agents_stand_still_and_no_agents_draw_as_before():
    still = _renderer("static")
    a = still.render(0.0, 0.0, 0.0, frame_index=0, t_s=0.0)
    b = still.render(0.0, 0.0, 0.0, frame_index=0, t_s=4.0)
    np.testing.assert_array_equal(a.bgr, b.bgr)
    none = _renderer(world_agents=[])
    c, d = none.render(0.0, 0.0, 0.0, frame_index=0), none.render(0.0, 0.0, 0.0, frame_index=0, t_s=4.0)
    np.testing.assert_array_equal(c.bgr, d.bgr)
    np.testing.assert_array_equal(c.labels, d.labels)
