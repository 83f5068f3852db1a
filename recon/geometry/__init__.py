"""Rotations and small geometric helpers.

Poses are COLMAP's ``cam_from_world`` (R, t): a world point X maps to the camera as R @ X + t and to
pixels as K (R X + t). Quaternions are (w, x, y, z), as in COLMAP files.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def quat_to_rotmat(qvec) -> np.ndarray:
    w, x, y, z = np.asarray(qvec, float)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def rotmat_to_quat(R) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def rotation_angle_deg(R) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def skew(v) -> np.ndarray:
    x, y, z = v
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], float)
