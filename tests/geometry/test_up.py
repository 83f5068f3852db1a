"""The up direction of a scene: from the cameras, and from a ground under them."""

from __future__ import annotations

import numpy as np

from recon.geometry import camera_up, ground_up


def _ring(n: int = 12, radius: float = 3.0, height: float = 1.5, tilt_deg: float = 0.0):
    """Upright cameras on a ring around the origin, looking at it (z up), the whole rig tilted by
    ``tilt_deg`` about x: (rotations, centres, the rig's true up)."""
    from recon.synthetic.scenes import look_at

    a = np.radians(tilt_deg)
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    rotations, centres = [], []
    for k in range(n):
        c = np.array([radius * np.cos(2 * np.pi * k / n), radius * np.sin(2 * np.pi * k / n), height])
        R, _ = look_at(c, np.zeros(3), up=(0.0, 0.0, 1.0))
        rotations.append(R @ Rx.T)
        centres.append(Rx @ c)
    return rotations, np.array(centres), Rx @ [0.0, 0.0, 1.0]


def _angle(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_the_ground_under_the_cameras_gives_up_and_an_object_alone_does_not():
    rng = np.random.default_rng(0)
    rotations, centres, true_up = _ring(tilt_deg=7.0)
    up = camera_up(rotations)
    assert _angle(up, true_up) < 1
    ground = np.c_[rng.uniform(-2, 2, (600, 2)), rng.normal(0, 0.002, 600)]  # z = 0, 2 mm of noise
    box = rng.uniform(-0.4, 0.4, (400, 3)) + [0, 0, 0.45]
    tilt = np.array([[1, 0, 0], [0, np.cos(np.radians(7)), -np.sin(np.radians(7))],
                     [0, np.sin(np.radians(7)), np.cos(np.radians(7))]])
    points = np.r_[ground, box] @ tilt.T
    # a camera-up guess 15° off still finds the ground, whose normal is the true up
    off = np.array([np.sin(np.radians(15)), 0, np.cos(np.radians(15))])
    off = tilt @ off
    assert _angle(ground_up(points, centres, off), true_up) < 0.5
    assert ground_up(box @ tilt.T, centres, up) is None  # no ground: an object on a black background
    assert ground_up(points, -centres, up) is None  # the cameras under the plane: not a ground
    side = np.array([1.0, 0, 0])
    assert ground_up(points, centres, side) is None  # a plane far from the cameras' up is a wall
