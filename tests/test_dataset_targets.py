"""Waypoint targets against hand-computed trajectories, and the local frame convention (x right, y forward)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepipc.dataset import waypoint_targets, world_to_local


def test_world_to_local_axes():
    # Facing east: east is forward, north is to the left (x < 0).
    assert np.allclose(world_to_local(1.0, 0.0, 0.0), [0.0, 1.0])
    assert np.allclose(world_to_local(0.0, 1.0, 0.0), [-1.0, 0.0])
    # Facing north: east is to the right.
    assert np.allclose(world_to_local(1.0, 0.0, math.pi / 2), [1.0, 0.0])
    assert np.allclose(world_to_local(0.0, 2.0, math.pi / 2), [0.0, 2.0])


def test_straight_line_north():
    t = np.arange(0, 6.01, 0.02)
    poses = np.stack([np.full_like(t, 5.0), 10.0 + 1.25 * t, np.full_like(t, math.pi / 2)], axis=1)
    wp = waypoint_targets(t, poses, 1.0)
    assert np.allclose(wp, [[0, 1.25], [0, 2.5], [0, 3.75]], atol=1e-9)


def test_left_turn_on_a_circle():
    """Constant speed v and yaw rate w (a left turn): after h seconds the vehicle is R sin(wh) ahead and
    R (1 - cos(wh)) to the left (x = -that), R = v / w."""
    v, w, yaw0 = 1.2, 0.3, 0.7
    R = v / w
    t = np.arange(0, 8.0, 0.005)
    yaw = yaw0 + w * t
    cx, cy = -R * math.sin(yaw0), R * math.cos(yaw0)  # centre of the circle, start at the origin
    poses = np.stack([cx + R * np.sin(yaw), cy - R * np.cos(yaw), yaw], axis=1)
    t0 = 2.0
    wp = waypoint_targets(t, poses, t0)
    expected = [[-R * (1 - math.cos(w * h)), R * math.sin(w * h)] for h in (1.0, 2.0, 3.0)]
    assert np.allclose(wp, expected, atol=2e-4)
    assert np.all(wp[:, 0] < 0)  # a left turn has negative x


def test_no_target_beyond_the_recording():
    t = np.arange(0, 4.0, 0.1)
    poses = np.zeros((len(t), 3))
    assert waypoint_targets(t, poses, 0.5) is not None
    assert waypoint_targets(t, poses, 1.5) is None  # 1.5 + 3 > 3.9
    assert waypoint_targets(t, poses, -0.1) is None


def test_yaw_wraps():
    # Heading through +-pi (west): interpolation must not spin the frame.
    t = np.arange(0, 5.0, 0.1)
    yaw = np.where(t < 2.0, math.pi - 0.01, -math.pi + 0.01)
    poses = np.stack([-t, np.zeros_like(t), yaw], axis=1)
    wp = waypoint_targets(t, poses, 0.5)
    assert wp[0, 1] == pytest.approx(1.0, abs=0.02)
    assert abs(wp[0, 0]) < 0.05
