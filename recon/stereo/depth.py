"""From disparity to depth and points: Z = f·B / (d + doffs), the Q matrix, depth uncertainty.

f: focal length of the rectified left view (px); B: baseline (the calibration's units, e.g. metres);
doffs: the difference of the principal points' x, x0_right − x0_left (px), 0 after OpenCV rectification
with CALIB_ZERO_DISPARITY; Middlebury states it per pair.
"""

from __future__ import annotations

import cv2
import numpy as np


def depth_from_disparity(disparity: np.ndarray, focal: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """Depth (units of B) per pixel; inf where the disparity is unknown or d + doffs ≤ 0."""
    denom = disparity.astype(np.float64) + doffs
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.isfinite(denom) & (denom > 0), focal * baseline / denom, np.inf)
    return z.astype(np.float32)


def depth_uncertainty(depth: np.ndarray, focal: float, baseline: float, disparity_sigma: float = 0.25) -> np.ndarray:
    """ΔZ = Z² / (f·B) · Δd: the depth error of a disparity error Δd px; it grows as Z²."""
    return (depth.astype(np.float64) ** 2 / (focal * baseline) * disparity_sigma).astype(np.float32)


def points_from_disparity(disparity: np.ndarray, Q: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3D points N×3 in the left rectified camera frame, the H×W mask of the pixels they come from):
    the ``mask`` pixels with a finite disparity, through Q (cv2.reprojectImageTo3D); OpenCV's pixel
    convention (pixel centres at integers)."""
    finite = np.where(np.isfinite(disparity), disparity, 0).astype(np.float32)
    xyz = cv2.reprojectImageTo3D(finite, Q.astype(np.float64), handleMissingValues=False)
    keep = mask & np.isfinite(disparity) & np.all(np.isfinite(xyz), axis=2)
    return xyz[keep].astype(np.float64), keep
