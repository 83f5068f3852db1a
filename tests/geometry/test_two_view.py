"""Two-view relations: depths from a relative pose, and what they tell the epipolar geometry cannot."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from recon.geometry.two_view import depths, essential_from_pose, sampson_errors


def test_depths_are_the_points_depths_and_turn_negative_for_the_twisted_pair():
    """z2 x2 = z1 R x1 + t (cam2_from_cam1): exact for noise-free correspondences. The pose turned
    180° about the baseline has the same essential matrix (up to sign), so the same Sampson errors,
    but puts the points behind a camera."""
    rng = np.random.default_rng(0)
    R = Rotation.from_euler("xyz", [2, -5, 1], degrees=True).as_matrix()
    t = np.array([1.0, 0.1, -0.05])
    X1 = np.c_[rng.uniform(-2, 2, (50, 2)), rng.uniform(4, 8, 50)]  # in camera 1's frame
    X2 = X1 @ R.T + t
    n1, n2 = X1[:, :2] / X1[:, 2:], X2[:, :2] / X2[:, 2:]
    z1, z2 = depths(R, t, n1, n2)
    np.testing.assert_allclose(z1, X1[:, 2], rtol=1e-9)
    np.testing.assert_allclose(z2, X2[:, 2], rtol=1e-9)

    twist = Rotation.from_rotvec(np.pi * t / np.linalg.norm(t)).as_matrix()
    R_twisted = twist @ R
    np.testing.assert_allclose(np.abs(sampson_errors(essential_from_pose(R_twisted, t), n1, n2)), 0, atol=1e-12)
    z1, z2 = depths(R_twisted, t, n1, n2)
    assert not np.any((z1 > 0) & (z2 > 0))
