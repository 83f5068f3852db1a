"""Disparity of a rectified pair: OpenCV SGBM, SGBM + WLS, or our census cost with SGM (``sgm.py``);
one post-processing for all: left–right consistency, occlusion and mismatch filling, median filter.

d = x_left − x_right in pixels of the left view; float32, ``inf`` where unknown.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from recon.stereo.sgm import census_sgm

METHODS = ("sgbm", "sgbm-wls", "census-sgm")


@dataclass
class DisparityOptions:
    method: str = "census-sgm"
    num_disparities: int = 64      # search range [min_disparity, min_disparity + num_disparities)
    min_disparity: int = 0
    block_size: int = 5            # SGBM matching window (odd)
    p1: int = 7                    # census-sgm penalties (cost units: census bits)
    p2: int = 100
    uniqueness: float = 0.05       # census-sgm: best cost at least this fraction below the runner-up
    lr_max_diff: float = 1.0       # left–right consistency tolerance (px)
    min_texture: float = 1.0       # grey-level std over a 7×9 window below which a pixel has no match
    fill: bool = True              # fill occlusions and mismatches (dense output)
    median: int = 5                # median filter size after filling (0: none)


@dataclass
class DisparityResult:
    disparity: np.ndarray   # float32 H×W, inf where unknown
    consistent: np.ndarray  # bool H×W: passed the left–right check (the trustworthy pixels)


def _gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img


def sgbm_matcher(min_disparity: int, num_disparities: int, block_size: int, channels: int = 1,
                 lr_max_diff: int = -1, uniqueness: int = 10, speckle_window: int = 100, speckle_range: int = 2,
                 pre_filter_cap: int = 0):
    """OpenCV's SGBM (3-way) with the usual penalties P1 = 8·c·b², P2 = 32·c·b² for ``channels`` c and
    window b; ``lr_max_diff`` −1 turns OpenCV's left–right check off, ``pre_filter_cap`` 0 is OpenCV's
    default. Its disparities are fixed point (× 16), −16 where unknown."""
    bs = block_size
    return cv2.StereoSGBM_create(
        minDisparity=min_disparity, numDisparities=num_disparities, blockSize=bs, P1=8 * channels * bs * bs,
        P2=32 * channels * bs * bs, disp12MaxDiff=lr_max_diff, preFilterCap=pre_filter_cap,
        uniquenessRatio=uniqueness, speckleWindowSize=speckle_window, speckleRange=speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def _sgbm(options: DisparityOptions, channels: int):
    """Our own left–right check, occlusion filling and median follow (``compute_disparity``)."""
    return sgbm_matcher(options.min_disparity, options.num_disparities, options.block_size, channels,
                        pre_filter_cap=63)


def _last_valid_left(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    w = d.shape[1]
    idx = np.where(valid, np.arange(w)[None, :], -1)
    np.maximum.accumulate(idx, axis=1, out=idx)
    out = np.take_along_axis(d, np.maximum(idx, 0), 1)
    out[idx < 0] = np.inf
    return out


def _first_valid_right(d: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return _last_valid_left(d[:, ::-1], valid[:, ::-1])[:, ::-1]


def textured(gray: np.ndarray, min_std: float) -> np.ndarray:
    """Pixels whose 7×9 neighbourhood varies by more than ``min_std`` grey levels (std)."""
    g = gray.astype(np.float32)
    mean = cv2.boxFilter(g, -1, (9, 7))
    var = cv2.boxFilter(g * g, -1, (9, 7)) - mean * mean
    return var > min_std**2


def consistency(left_disp: np.ndarray, right_disp: np.ndarray, max_diff: float) -> np.ndarray:
    """Pixels whose disparity the right view confirms: |d_R(x − d_L) − d_L| ≤ max_diff."""
    w = left_disp.shape[1]
    finite = np.isfinite(left_disp)
    xr = np.arange(w)[None, :] - np.where(finite, left_disp, 0)
    back = np.take_along_axis(right_disp, np.clip(np.round(xr).astype(int), 0, w - 1), 1)
    with np.errstate(invalid="ignore"):  # inf − inf where neither view has a disparity
        return finite & (xr >= 0) & (np.abs(back - left_disp) <= max_diff)


def fill_disparity(disparity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Dense disparity from the valid pixels, along each row:
    - near the left border, where a pixel at the disparity of its right neighbour would fall outside
      the right image, that neighbour's disparity (the match cannot be seen; extend the surface);
    - elsewhere the smaller of the nearest valid disparities to the left and right (an occluded or
      unmatched pixel most often belongs to the background)."""
    d = np.where(valid, disparity, np.inf).astype(np.float32)
    left, right = _last_valid_left(d, valid), _first_valid_right(d, valid)
    border = np.isfinite(right) & (np.arange(d.shape[1])[None, :] < right + 1)
    fill = np.where(border, right, np.minimum(left, right))
    return np.where(valid, d, fill)


def compute_disparity(left: np.ndarray, right: np.ndarray, options: DisparityOptions) -> DisparityResult:
    """Disparity of a rectified pair (BGR or grey uint8 images of one size)."""
    if options.method not in METHODS:
        raise ValueError(f"unknown disparity method {options.method!r}; choose from {', '.join(METHODS)}")
    if left.shape != right.shape:
        raise ValueError(f"left {left.shape} and right {right.shape} images differ in size")
    if options.method == "census-sgm":
        if options.min_disparity:
            raise ValueError("census-sgm searches from disparity 0")
        dl, dr = census_sgm(_gray(left), _gray(right), options.num_disparities, options.p1, options.p2,
                            options.uniqueness)
    else:
        if options.num_disparities % 16:
            raise ValueError(f"SGBM needs num_disparities divisible by 16, not {options.num_disparities}")
        channels = 1 if left.ndim == 2 else left.shape[2]
        matcher = _sgbm(options, channels)
        raw_l = matcher.compute(left, right)
        raw_r = cv2.ximgproc.createRightMatcher(matcher).compute(right, left)
        dr = -raw_r.astype(np.float32) / 16
        dr[raw_r >= 0] = np.inf  # the right matcher returns negated disparities; ≥ 0 means none
        if options.method == "sgbm-wls":
            wls = cv2.ximgproc.createDisparityWLSFilter(matcher)
            wls.setLambda(8000.0)
            wls.setSigmaColor(1.5)
            raw_l = wls.filter(raw_l, left, disparity_map_right=raw_r)
        dl = raw_l.astype(np.float32) / 16
        dl[raw_l < options.min_disparity * 16] = np.inf
    ok = consistency(dl, dr, options.lr_max_diff) & textured(_gray(left), options.min_texture)
    if not options.fill:
        return DisparityResult(np.where(ok, dl, np.inf).astype(np.float32), ok)
    dense = fill_disparity(dl, ok)
    if options.median:
        finite = np.isfinite(dense)
        smoothed = cv2.medianBlur(np.where(finite, dense, 0).astype(np.float32), options.median)
        dense = np.where(finite, smoothed, dense)
    return DisparityResult(dense.astype(np.float32), ok)
