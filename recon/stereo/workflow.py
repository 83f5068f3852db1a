"""The ``recon stereo`` workflow: a pair (or a sequence of pairs) → disparity, depth, cloud, pictures.

Outputs of one pair in OUT:
    disparity.pfm            float32 disparity of the left (rectified) view, inf = unknown
    consistent.png           255 where the disparity passed the left–right check, 0 where it was filled
    disparity.png            colour-mapped disparity (TURBO)
    depth.pfm                Z = f·B/(d + doffs), units of B (with a calibration, or --focal/--baseline)
    depth_uncertainty.pfm    ΔZ = Z²/(f·B)·Δd for Δd = disparity_sigma px
    cloud.ply                coloured points through Q from the consistent pixels whose relative depth
                             uncertainty Δd/(d + doffs) is at most max_relative_uncertainty (left camera frame)
    rectified.png            the rectified pair with horizontal lines (with a calibration)
    stereo.json              parameters, f, B, doffs, counts and timings
A sequence writes one such folder per frame under OUT/frames/, chains the frames by ICP (frame-to-frame
geometric, then coloured ICP) and writes OUT/merged.ply and OUT/poses.json (frame_from_first 4×4 per frame).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.geometry.cloud import voxel_down
from recon.io.atomic import write_json
from recon.io.images import write_png
from recon.io.maps import write_pfm
from recon.io.ply import PointCloud, write_ply
from recon.stereo.calibrate import Calibration
from recon.stereo.depth import (
    depth_from_disparity,
    depth_uncertainty,
    points_from_disparity,
)
from recon.stereo.disparity import DisparityOptions, compute_disparity
from recon.stereo.rectify import lines_picture, q_matrix, rectification, rectify_pair


@dataclass
class StereoOptions:
    disparity: DisparityOptions = field(default_factory=DisparityOptions)
    focal: float | None = None      # rectified input without calibration: f (px) ...
    baseline: float | None = None   # ... and B (output units) for depth and the cloud
    doffs: float = 0.0
    cx: float | None = None         # principal point (OpenCV pixels, centres at integers);
    cy: float | None = None         # default: the image centre
    disparity_sigma: float = 0.25   # px, for the uncertainty map
    max_relative_uncertainty: float = 0.05  # cloud: drop points whose ΔZ/Z = Δd/d exceeds this
    alpha: float = 0.0              # rectification: 0 only valid pixels, 1 all source pixels


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ReconError(f"{path}: not a readable image")
    return img


def colour_disparity(disparity: np.ndarray, max_disparity: float) -> np.ndarray:
    finite = np.isfinite(disparity)
    scaled = np.clip(np.where(finite, disparity, 0) / max(max_disparity, 1e-6) * 255, 0, 255).astype(np.uint8)
    colour = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    colour[~finite] = 0
    return colour


def run_pair(left_path: Path, right_path: Path, out: Path, options: StereoOptions,
             calib: Calibration | None = None) -> tuple[dict, PointCloud | None]:
    """Process one pair into ``out``; returns the stereo.json record and the cloud (None without depth)."""
    start = time.perf_counter()
    left, right = _read(left_path), _read(right_path)
    if left.shape != right.shape:
        raise ReconError(f"{right_path}: size {right.shape[1]}x{right.shape[0]} differs from "
                         f"{left_path.name}'s {left.shape[1]}x{left.shape[0]}")
    out.mkdir(parents=True, exist_ok=True)
    focal, baseline, doffs = options.focal, options.baseline, options.doffs
    h, w = left.shape[:2]
    Q = None
    if calib is not None:
        if (calib.left.width, calib.left.height) != (w, h):
            raise ReconError(f"{left_path}: size {w}x{h} differs from the calibration's "
                             f"{calib.left.width}x{calib.left.height}")
        rect = rectification(calib, options.alpha)
        left, right = rectify_pair(rect, left, right)
        focal, baseline, doffs, Q = rect.focal, rect.baseline, 0.0, rect.Q
        write_png(out / "rectified.png", lines_picture(left, right))
    elif focal and baseline:
        cx = (w - 1) / 2 if options.cx is None else options.cx
        cy = (h - 1) / 2 if options.cy is None else options.cy
        Q = q_matrix(focal, baseline, cx, cy, doffs)
    t0 = time.perf_counter()
    try:
        result = compute_disparity(left, right, options.disparity)
    except ValueError as exc:
        raise ReconError(f"{left_path.name}/{right_path.name}: {exc}") from None
    t_disp = time.perf_counter() - t0
    d = result.disparity
    write_pfm(out / "disparity.pfm", d)
    write_png(out / "consistent.png", result.consistent.astype(np.uint8) * 255)
    max_d = options.disparity.min_disparity + options.disparity.num_disparities
    write_png(out / "disparity.png", colour_disparity(d, max_d))
    record = {"left": str(left_path), "right": str(right_path), "width": w, "height": h,
              "options": asdict(options), "focal_px": focal, "baseline": baseline, "doffs": doffs,
              "consistent_fraction": float(result.consistent.mean()),
              "disparity_s": t_disp, "disparity_s_per_megapixel": t_disp / (w * h / 1e6)}
    cloud = None
    if Q is not None:
        depth = depth_from_disparity(d, focal, baseline, doffs)
        write_pfm(out / "depth.pfm", depth)
        write_pfm(out / "depth_uncertainty.pfm", depth_uncertainty(depth, focal, baseline, options.disparity_sigma))
        with np.errstate(divide="ignore", invalid="ignore"):
            precise = options.disparity_sigma / (d + doffs) <= options.max_relative_uncertainty
        mask = result.consistent & np.isfinite(depth) & precise
        points, used = points_from_disparity(d, Q, mask)
        colours = left[used][:, ::-1]  # BGR → RGB
        cloud = PointCloud(points, colours)
        write_ply(out / "cloud.ply", cloud)
        record["points"] = len(points)
    record["wall_s"] = time.perf_counter() - start
    write_json(out / "stereo.json", record)
    return record, cloud


def run_sequence(left_dir: Path, right_dir: Path, out: Path, options: StereoOptions,
                 calib: Calibration | None = None, voxel: float | None = None) -> dict:
    """Every pair of a sequence (matched by sorted order), each cloud chained to the previous frame by
    point-to-plane ICP, and merged (voxel-down-sampled) into OUT/merged.ply."""
    from recon import registration

    exts = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".tif", ".tiff", ".bmp"}
    lefts = sorted(p for p in Path(left_dir).iterdir() if p.suffix.lower() in exts)
    rights = sorted(p for p in Path(right_dir).iterdir() if p.suffix.lower() in exts)
    if not lefts or len(lefts) != len(rights):
        raise ReconError(f"{left_dir} has {len(lefts)} images and {right_dir} has {len(rights)}: "
                         "a sequence needs the same positive number on each side")
    if calib is None and not (options.focal and options.baseline):
        raise ReconError("a sequence needs depth: give --calib, or --focal and --baseline")
    poses, merged, frames = [np.eye(4)], [], []
    previous = None
    for i, (lp, rp) in enumerate(zip(lefts, rights)):
        record, cloud = run_pair(lp, rp, out / "frames" / f"{i:04d}", options, calib)
        if cloud is None or len(cloud) < 100:
            raise ReconError(f"{lp.name}: too few consistent pixels for a cloud")
        if previous is not None:
            # current frame → previous frame (small motion: ICP from the identity, correspondences
            # first sought up to a quarter of the cloud's spread), then into the first frame
            spread = float(np.sqrt(np.mean(np.sum((previous.points - previous.points.mean(0)) ** 2, axis=1))))
            step = registration.icp_sim3(cloud.points, previous.points, np.eye(4), with_scale=False,
                                         max_distance=spread / 4)
            # then coloured ICP at 2 %, 1 % and 0.5 % of the spread: texture fixes sliding on planes
            step = registration.icp_colored(cloud.points, cloud.colors, previous.points, previous.colors, step,
                                            voxels=(spread / 50, spread / 100, spread / 200))
            poses.append(poses[-1] @ step)
        merged.append(PointCloud(registration.apply(poses[-1], cloud.points), cloud.colors))
        frames.append(record)
        previous = cloud
    points = np.vstack([c.points for c in merged])
    colours = np.vstack([c.colors for c in merged]) if all(c.colors is not None for c in merged) else None
    cloud = PointCloud(points, colours)
    if voxel:
        cloud = voxel_down(cloud, voxel)
    write_ply(out / "merged.ply", cloud)
    write_json(out / "poses.json", {"convention": "first_from_frame: X_first = T X_frame",
                                    "frames": [{"left": f["left"], "T": p.tolist()} for f, p in zip(frames, poses)]})
    return {"frames": len(frames), "points": len(cloud)}

