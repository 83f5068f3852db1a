"""Calibrated two-view stereo: chessboard calibration, rectification, disparity, depth and clouds.

Conventions: OpenCV's for stereo rigs. (R, T) map left-camera coordinates to the right camera's,
X_right = R X_left + T, in the units of the chessboard square; the baseline is |T|. Disparities are
float32 pixels of the rectified left view, d = x_left − x_right, ``inf`` where unknown.
"""
