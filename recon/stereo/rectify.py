"""Rectification of a calibrated pair (OpenCV stereoRectify + initUndistortRectifyMap)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.stereo.calibrate import Calibration


@dataclass
class Rectification:
    P1: np.ndarray    # 3×4 projection of the rectified left camera
    P2: np.ndarray    # 3×4 of the rectified right camera; P2[0, 3] = −f·B
    Q: np.ndarray     # 4×4 disparity-to-depth matrix (cv2.reprojectImageTo3D)
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    size: tuple[int, int]  # width, height

    @property
    def focal(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline(self) -> float:
        return float(-self.P2[0, 3] / self.P2[0, 0])


def rectification(calib: Calibration, alpha: float = 0.0) -> Rectification:
    """Rectifying maps for the rig. ``alpha`` 0 keeps only valid pixels, 1 keeps every source pixel."""
    if calib.right is None:
        raise ValueError("a mono calibration cannot rectify a pair")
    size = (calib.left.width, calib.left.height)
    K1, D1 = np.array(calib.left.K), np.array(calib.left.dist)
    K2, D2 = np.array(calib.right.K), np.array(calib.right.dist)
    R, T = np.array(calib.R, float), np.array(calib.T, float).reshape(3, 1)  # OpenCV 5 rejects shape (3,)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K1, D1, K2, D2, size, R, T, alpha=alpha,
                                                flags=cv2.CALIB_ZERO_DISPARITY)
    maps_left = cv2.initUndistortRectifyMap(K1, D1, R1, P1, size, cv2.CV_32FC1)
    maps_right = cv2.initUndistortRectifyMap(K2, D2, R2, P2, size, cv2.CV_32FC1)
    return Rectification(P1, P2, Q, maps_left, maps_right, size)


def rectify_pair(rect: Rectification, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return (cv2.remap(left, *rect.maps_left, cv2.INTER_LINEAR),
            cv2.remap(right, *rect.maps_right, cv2.INTER_LINEAR))


def q_matrix(focal: float, baseline: float, cx: float, cy: float, doffs: float = 0.0) -> np.ndarray:
    """Q for an already rectified pair: [x y d 1] → [X Y Z W] with Z/W = f·B/(d + doffs)."""
    return np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, focal], [0, 0, 1 / baseline, doffs / baseline]])


def lines_picture(left: np.ndarray, right: np.ndarray, step: int = 32) -> np.ndarray:
    """The rectified pair side by side with horizontal lines every ``step`` rows (BGR)."""
    pair = np.hstack([left, right])
    if pair.ndim == 2:
        pair = cv2.cvtColor(pair, cv2.COLOR_GRAY2BGR)
    for y in range(step // 2, pair.shape[0], step):
        cv2.line(pair, (0, y), (pair.shape[1] - 1, y), (0, 255, 0), 1)
    return pair
