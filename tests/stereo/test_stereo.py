"""Calibrated two-view stereo: calibration on the chessboard set, rectification, disparity quality
on Middlebury pairs, depth and Q reprojection on a synthetic pair with known depth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.eval.stereo import evaluate_disparity
from recon.io.maps import read_disparity, read_pfm
from recon.io.ply import read_point_cloud
from recon.stereo.calibrate import Calibration, CalibrationOptions, calibrate
from recon.stereo.depth import (
    depth_from_disparity,
    depth_uncertainty,
    points_from_disparity,
)
from recon.stereo.disparity import DisparityOptions, compute_disparity, fill_disparity
from recon.stereo.rectify import q_matrix, rectification, rectify_pair
from tests.conftest import dataset


@pytest.fixture(scope="module")
def chessboard(data_dir):
    folder = dataset(data_dir, "chessboard_stereo_calib")
    left = sorted(folder.glob("left*.jpg"))
    return left, [folder / p.name.replace("left", "right") for p in left]


def test_stereo_calibration_rms_and_a_consistent_baseline(chessboard):
    left, right = chessboard
    options = CalibrationOptions(pattern=(9, 6), square_size=0.025)
    full = calibrate(left, right, options)
    assert full.rms < 0.5
    assert full.dropped == {"left02.jpg": full.dropped["left02.jpg"]}  # the one blurred view, by its RMS
    # Two disjoint halves of the views give the same baseline (within 1 %).
    halves = [calibrate(left[k::2], right[k::2], options) for k in (0, 1)]
    for half in halves:
        assert half.rms < 0.5
        assert half.baseline == pytest.approx(full.baseline, rel=0.01)
    assert full.baseline == pytest.approx(0.0833, rel=0.02)  # 25 mm squares: an ~8 cm rig


def test_rectified_rows_align(chessboard):
    left, right = chessboard
    calib = calibrate(left, right, CalibrationOptions(square_size=0.025))
    rect = rectification(calib)
    sift = cv2.SIFT_create()
    dy = []
    for lp, rp in zip(left[:6], right[:6]):
        a, b = rectify_pair(rect, cv2.imread(str(lp), 0), cv2.imread(str(rp), 0))
        ka, da = sift.detectAndCompute(a, None)
        kb, db = sift.detectAndCompute(b, None)
        for pair in cv2.BFMatcher().knnMatch(da, db, k=2):
            if len(pair) == 2 and pair[0].distance < 0.7 * pair[1].distance:
                dy.append(ka[pair[0].queryIdx].pt[1] - kb[pair[0].trainIdx].pt[1])
    dy = np.abs(np.array(dy))
    assert len(dy) > 200
    assert np.median(dy) < 0.5


def test_calibrate_cli_writes_json_yaml_and_pictures(chessboard, tmp_path, capsys):
    folder = chessboard[0][0].parent
    assert main(["calibrate", str(folder), "--square", "0.025", "--stereo", "left*.jpg", "right*.jpg",
                 "-o", str(tmp_path)]) == 0
    calib = Calibration.from_file(tmp_path / "calibration.json")
    assert calib.rms < 0.5 and len(calib.views) == 12
    fs = cv2.FileStorage(str(tmp_path / "calibration.yml"), cv2.FILE_STORAGE_READ)
    assert fs.getNode("baseline").real() == pytest.approx(calib.baseline)
    for picture in ("corners.png", "rectified.png"):
        assert cv2.imread(str(tmp_path / picture)) is not None
    assert "stereo RMS" in capsys.readouterr().out


def test_calibrate_reports_a_missing_pattern(tmp_path, capsys):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"blank{i}.png"), np.full((120, 160), 128, np.uint8))
    assert main(["calibrate", str(tmp_path), "-o", str(tmp_path / "out")]) == 1
    assert "chessboard was found in only 0 views" in capsys.readouterr().err


# Targets of the stereo issue: bad-2.0 over all GT pixels, a pixel without an estimate counting as bad.
MIDDLEBURY = [("stereo_teddy_cones", "teddy/im2.png", "teddy/im6.png", "teddy/disp2.pgm", 4, 64, 12.0),
              ("stereo_teddy_cones", "cones/im2.png", "cones/im6.png", "cones/disp2.pgm", 4, 64, 10.0),
              ("stereo_tsukuba", "scene1.row3.col3.ppm", "scene1.row3.col4.ppm", "truedisp.row3.col3.pgm", 16, 32, 6.0)]


@pytest.mark.parametrize("name, left, right, gt, scale, ndisp, target", MIDDLEBURY,
                         ids=["teddy", "cones", "tsukuba"])
def test_census_sgm_meets_the_bad2_targets(data_dir, tmp_path, capsys, name, left, right, gt, scale, ndisp, target):
    folder = dataset(data_dir, name)
    assert main(["stereo", str(folder / left), str(folder / right), "-o", str(tmp_path),
                 "--num-disparities", str(ndisp)]) == 0
    capsys.readouterr()
    assert main(["eval", "stereo", str(tmp_path / "disparity.pfm"), "--gt", str(folder / gt),
                 "--scale", str(scale), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["coverage"] == 1.0  # dense: occlusions filled
    assert metrics["bad_2"] <= target, metrics


def test_sgbm_methods_run_and_beat_nothing(data_dir):
    folder = dataset(data_dir, "stereo_tsukuba")
    left = cv2.imread(str(folder / "scene1.row3.col3.ppm"))
    right = cv2.imread(str(folder / "scene1.row3.col4.ppm"))
    gt = read_disparity(folder / "truedisp.row3.col3.pgm", 16)
    for method in ("sgbm", "sgbm-wls"):
        result = compute_disparity(left, right, DisparityOptions(method=method, num_disparities=32))
        assert evaluate_disparity(result.disparity, gt)["bad_2"] < 8.0
    sparse = compute_disparity(left, right, DisparityOptions(num_disparities=32, fill=False))
    assert np.isinf(sparse.disparity[~sparse.consistent]).all()


def test_fill_takes_the_background_and_extends_the_left_border():
    inf = np.inf
    row = [inf, inf] + [5.0] * 10 + [inf, inf] + [9.0] * 6 + [inf, inf] + [2.0] * 8
    d = np.array([row], np.float32)
    filled = fill_disparity(d, np.isfinite(d))
    # Columns 0, 1 (< 5 + 1): at the right neighbour's disparity the match leaves the right image, so
    # that neighbour's 5; columns 12, 13 and 20, 21: the smaller (background) neighbour.
    expected = [5.0] * 14 + [9.0] * 6 + [2.0] * 10
    assert filled.tolist() == [expected]


def test_depth_and_q_reprojection_formulas():
    f, B, doffs = 500.0, 0.1, 2.0
    d = np.array([[48.0, 98.0], [np.inf, -2.0]], np.float32)
    z = depth_from_disparity(d, f, B, doffs)
    assert z[0, 0] == pytest.approx(1.0) and z[0, 1] == pytest.approx(0.5)
    assert np.isinf(z[1]).all()
    assert depth_uncertainty(z, f, B, 0.5)[0, 0] == pytest.approx(1.0 / (f * B) * 0.5)
    Q = q_matrix(f, B, cx=0.5, cy=0.5, doffs=doffs)
    points, used = points_from_disparity(d, Q, np.ones(d.shape, bool))
    assert used.tolist() == [[True, True], [False, False]]  # unknown, and d + doffs = 0 (at infinity)
    assert points[0] == pytest.approx([(0 - 0.5) / f * 1.0, (0 - 0.5) / f * 1.0, 1.0])
    assert points[1][2] == pytest.approx(0.5)


def test_synthetic_pair_depth_and_cloud_match_the_truth(tmp_path, capsys):
    from recon.synthetic.scenes import build_mesh, cameras, stereo_pair

    B = 0.12
    view = cameras("object", 320, 240)[0]
    left, right, depth_gt = stereo_pair("object", view, B)
    K = view.K
    cv2.imwrite(str(tmp_path / "left.png"), left[..., ::-1])
    cv2.imwrite(str(tmp_path / "right.png"), right[..., ::-1])
    f = K[0, 0]
    ndisp = int(np.ceil(f * B / np.nanmin(depth_gt[np.isfinite(depth_gt)]) / 16 + 1) * 16)
    # K is in COLMAP's convention (pixel centres at +0.5): OpenCV's principal point is 0.5 less.
    assert main(["stereo", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "-o", str(tmp_path / "out"),
                 "--focal", str(f), "--baseline", str(B), "--cx", str(K[0, 2] - 0.5), "--cy", str(K[1, 2] - 0.5),
                 "--num-disparities", str(ndisp)]) == 0
    capsys.readouterr()
    depth = read_pfm(tmp_path / "out" / "depth.pfm")
    consistent = cv2.imread(str(tmp_path / "out" / "consistent.png"), 0) == 255
    seen = np.isfinite(depth_gt) & consistent
    rel = np.abs(depth[seen] - depth_gt[seen]) / depth_gt[seen]
    assert seen.mean() > 0.5
    assert np.median(rel) < 0.01
    # The cloud (left camera frame) lies on the mesh seen from the left camera.
    cloud = read_point_cloud(tmp_path / "out" / "cloud.ply")
    world = (cloud.points - view.t) @ view.R  # X_world = Rᵀ (X_cam − t)
    import open3d as o3d

    ray_scene = o3d.t.geometry.RaycastingScene()
    ray_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(build_mesh("object")))
    distance = ray_scene.compute_distance(o3d.core.Tensor(world.astype(np.float32))).numpy()
    assert np.median(distance) < 0.01 * np.median(depth_gt[seen])


def test_sequence_chains_frames_by_icp(tmp_path, capsys):
    """Three pairs from a camera moving 3° at a time around the object: the ICP chain recovers the
    motion and the merged cloud is written."""
    from recon.synthetic.scenes import View, look_at, stereo_pair

    B, f = 0.2, 544.0
    K = np.array([[f, 0, 320.0], [0, f, 240.0], [0, 0, 1]])
    views = []
    for i, angle in enumerate(np.deg2rad([0.0, 3.0, 6.0])):
        R, t = look_at((2.6 * np.cos(angle), 2.6 * np.sin(angle), 1.5), (0, 0, 0.4))
        views.append(View(f"{i}.png", K, R, t, 640, 480))
        left, right, _ = stereo_pair("object", views[-1], B)
        for side, img in (("left", left), ("right", right)):
            (tmp_path / side).mkdir(exist_ok=True)
            cv2.imwrite(str(tmp_path / side / f"{i:02d}.png"), img[..., ::-1])
    assert main(["stereo", "--sequence", str(tmp_path / "left"), str(tmp_path / "right"), "-o", str(tmp_path / "out"),
                 "--focal", str(f), "--baseline", str(B), "--cx", "319.5", "--cy", "239.5",
                 "--num-disparities", "80", "--voxel", "0.01"]) == 0
    capsys.readouterr()
    poses = json.loads((tmp_path / "out" / "poses.json").read_text())["frames"]
    assert len(poses) == 3
    first = views[0]
    for view, pose in zip(views, poses):
        T = np.array(pose["T"])
        # true first_from_frame: X_first = R0 Rᵢᵀ (X_i − tᵢ) + t0
        R_true = first.R @ view.R.T
        t_true = first.t - R_true @ view.t
        angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3] @ R_true.T) - 1) / 2, -1, 1)))
        assert angle < 0.5
        assert np.linalg.norm(T[:3, 3] - t_true) < 0.02
    assert len(read_point_cloud(tmp_path / "out" / "merged.ply")) > 1000
