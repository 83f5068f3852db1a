"""Features, pairs, matching and two-view verification on synthetic data with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon import ReconError
from recon.config import FeatureOptions, GeometryOptions, MatchOptions
from recon.features import pairs as pairs_mod
from recon.features.extract import quantise_descriptors, sift_features
from recon.features.match import (
    BestMatches,
    coarse_to_fine_matches,
    epipole_inside,
    guided_matches,
    match_brute,
    match_descriptors,
    similarities,
    unit_descriptors,
)
from recon.geometry import quat_to_rotmat, rotation_angle_deg, rotmat_to_quat, skew
from recon.geometry.focal import self_calibrate_focal
from recon.geometry.two_view import refine_relative_pose, refine_relative_poses
from recon.geometry.verification import max_iterations, verify_matches
from recon.graph import connected_component_sizes
from recon.io.database import TwoViewConfig
from recon.io.pairs import read_pairs_file


def blobs_image(seed=0, w=320, h=240):
    import cv2

    rng = np.random.default_rng(seed)
    img = np.full((h, w), 128, np.uint8)
    for _ in range(120):
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(2, 9)),
                   int(rng.integers(0, 255)), -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


def test_keypoints_use_colmap_layout_and_full_size_coordinates():
    import cv2

    img = blobs_image()
    kps, desc = sift_features(img, FeatureOptions())
    assert kps.dtype == np.float32 and kps.shape[1] == 6 and desc.dtype == np.uint8 and desc.shape[1] == 128
    assert len(kps) > 50
    # the same image at twice the size, processed at the original size: same keypoints in full-size pixels
    big = cv2.resize(img, (640, 480), interpolation=cv2.INTER_CUBIC)
    kps2, _ = sift_features(big, FeatureOptions(max_image_size=320))
    d = np.linalg.norm(kps2[:, None, :2] / 2 - kps[None, :, :2], axis=2).min(axis=1)
    assert np.median(d) < 0.5
    scale = np.sqrt(np.abs(np.linalg.det(kps[:, 2:].reshape(-1, 2, 2))))
    assert np.all(scale > 0)


def test_rootsift_descriptors_are_unit_vectors_like_colmap():
    rng = np.random.default_rng(0)
    raw = rng.random((50, 128)).astype(np.float32) * 100
    q = quantise_descriptors(raw, root_sift=True).astype(float) / 512
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=0.02)
    expected = np.sqrt(raw / raw.sum(1, keepdims=True))
    assert np.abs(q - expected).max() < 1.0 / 512 + 1e-6


def test_upright_features_have_zero_orientation():
    kps, _ = sift_features(blobs_image(), FeatureOptions(upright=True))
    assert np.allclose(kps[:, 3], 0, atol=1e-5) and np.allclose(kps[:, 4], 0, atol=1e-5)


def test_max_num_features_caps_locations_keeping_the_largest_with_all_their_orientations():
    """As COLMAP's SIFT: at most ``max_num_features`` locations (OpenCV gives one keypoint per
    orientation), the largest scales, each with every orientation it has."""
    all_kps, _ = sift_features(blobs_image(), FeatureOptions())
    kps, desc = sift_features(blobs_image(), FeatureOptions(max_num_features=40))
    scale = lambda k: np.hypot(k[:, 2], k[:, 4])  # noqa: E731
    location = lambda k: np.c_[k[:, :2], np.round(scale(k), 3)]  # noqa: E731  (x, y exact: one detection)
    kept, per_location = np.unique(location(kps), axis=0, return_counts=True)
    every, per_location_all = np.unique(location(all_kps), axis=0, return_counts=True)
    assert len(kps) == len(desc) and len(kept) == 40 and len(every) > 40
    assert scale(kps).min() >= np.sort(every[:, 2])[::-1][39] - 1e-3  # none below the 40th largest
    for loc, n in zip(kept, per_location):  # every orientation of a kept location
        assert n == per_location_all[np.all(every == loc, axis=1)][0]
    assert per_location.max() >= 2


def test_a_large_image_with_enough_locations_at_half_size_is_detected_there():
    """Above 2 MP, when the image at half size has the cap's locations, the full size's doubled octave
    would be capped away: the keypoints come from the half-size image, in full-size pixels, at the
    same positions as the full size's largest ones."""
    import cv2

    from recon.features.extract import _large_image_features

    img = cv2.resize(np.tile(blobs_image(seed=3), (3, 3)), (2400, 1800), interpolation=cv2.INTER_CUBIC)
    kps, _ = sift_features(img, FeatureOptions(max_num_features=300))
    _, _, processed = _large_image_features(cv2.SIFT_create(), img, 300)
    assert processed.shape == (900, 1200)
    assert len(np.unique(kps[:, :2], axis=0)) == 300
    assert kps[:, 0].max() > 2000 and kps[:, 1].max() > 1500  # full-size pixels
    # most of the kept locations are found within a pixel among those of a full-size detection
    all_full, _ = sift_features(img, FeatureOptions(max_num_features=100_000))
    d = np.linalg.norm(kps[:, None, :2] - all_full[None, :, :2], axis=2).min(1)
    assert np.mean(d < 1.0) > 0.8, np.mean(d < 1.0)


@pytest.mark.parametrize("matcher", ["brute", "flann"])
def test_mutual_ratio_matching_recovers_a_permutation(matcher):
    rng = np.random.default_rng(1)
    d1 = rng.random((500, 128)).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    perm = rng.permutation(500)
    d2 = d1[perm] + rng.normal(0, 0.01, (500, 128)).astype(np.float32)
    q1 = np.minimum(255, np.round(d1 * 512)).astype(np.uint8)
    q2 = np.minimum(255, np.round(np.clip(d2, 0, None) / np.linalg.norm(np.clip(d2, 0, None), axis=1, keepdims=True) * 512)).astype(np.uint8)
    m = match_descriptors(unit_descriptors(q1), unit_descriptors(q2), MatchOptions(matcher=matcher))
    assert len(m) > 450
    assert np.all(perm[m[:, 1]] == m[:, 0])


def test_ratio_test_rejects_ambiguous_matches():
    rng = np.random.default_rng(2)
    d1 = rng.random((100, 128)).astype(np.float32)
    d2 = np.concatenate([d1, d1])  # every match has an identical twin: ambiguous
    q = lambda d: np.minimum(255, np.round(d / np.linalg.norm(d, axis=1, keepdims=True) * 512)).astype(np.uint8)
    u = lambda d: unit_descriptors(q(d))
    assert len(match_descriptors(u(d1), u(d2), MatchOptions())) == 0


_DUPLICATES_SCRIPT = """
import hashlib, sys
import numpy as np
from recon.config import MatchOptions
from recon.features.match import match_descriptors, unit_descriptors
rng = np.random.default_rng(2)
d = rng.random((300, 128))
q = np.minimum(255, np.round(d / np.linalg.norm(d, axis=1, keepdims=True) * 512)).astype(np.uint8)
twins = len(match_descriptors(unit_descriptors(q), unit_descriptors(np.concatenate([q, q])), MatchOptions()))
noisy = np.clip(q.astype(int) + rng.integers(-3, 4, q.shape), 0, 255).astype(np.uint8)[rng.permutation(300)]
found = match_descriptors(unit_descriptors(q), unit_descriptors(noisy), MatchOptions(matcher=sys.argv[1]))
print(twins, len(found), hashlib.sha256(found.tobytes()).hexdigest())
"""


@pytest.mark.parametrize("matcher", ["brute", "flann"])
def test_matching_is_exact_whatever_the_blas_thread_count(matcher):
    """Exact duplicates tie and are rejected, and the matches are bit-identical with 1 and 2 BLAS threads
    (a fresh interpreter each: the thread count is fixed when BLAS loads)."""
    import os
    import subprocess
    import sys

    outputs = set()
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        result = subprocess.run([sys.executable, "-c", _DUPLICATES_SCRIPT, matcher], env=env, capture_output=True,
                                text=True, check=True)
        twins, found, digest = result.stdout.split()
        assert twins == "0", f"{twins} matches among identical twins with {threads} BLAS thread(s)"
        assert int(found) > 250
        outputs.add(digest)
    assert len(outputs) == 1


def test_flann_rejects_identical_twins():
    rng = np.random.default_rng(4)
    d = rng.random((200, 128))
    q = np.minimum(255, np.round(d / np.linalg.norm(d, axis=1, keepdims=True) * 512)).astype(np.uint8)
    twins = np.concatenate([q, q])
    assert len(match_descriptors(unit_descriptors(q), unit_descriptors(twins), MatchOptions(matcher="flann"))) == 0
    assert len(match_descriptors(unit_descriptors(twins), unit_descriptors(q), MatchOptions(matcher="flann"))) == 0


def synthetic_pair(kind: str, n=400, seed=0, noise=0.3):
    """Pixel correspondences of two views: 'general' 3D points, 'planar' points, 'rotation' only."""
    rng = np.random.default_rng(seed)
    K = np.array([[800, 0, 320], [0, 800, 240], [0, 0, 1.0]])
    if kind == "planar":
        X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), np.full(n, 6.0)]
    else:
        X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)]
    R = Rotation.from_euler("xyz", [2, -8, 1], degrees=True).as_matrix()
    t = np.zeros(3) if kind == "rotation" else np.array([-1.0, 0.1, 0.05])
    x1 = X @ K.T
    x1 = x1[:, :2] / x1[:, 2:]
    x2 = (X @ R.T + t) @ K.T
    x2 = x2[:, :2] / x2[:, 2:]
    x1 += rng.normal(0, noise, x1.shape)
    x2 += rng.normal(0, noise, x2.shape)
    n_out = n // 5  # 20 % outliers
    x2[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    matches = np.c_[np.arange(n), np.arange(n)]
    return x1, x2, matches, K, R, t


def test_general_scene_is_calibrated_with_accurate_pose():
    x1, x2, m, K, R, t = synthetic_pair("general")
    g = verify_matches(x1, x2, m, K, K, GeometryOptions())
    assert g.config == TwoViewConfig.CALIBRATED
    outliers_kept = int((g.inliers[:, 0] < len(m) // 5).sum())  # a random point can lie on its epipolar line
    assert len(g.inliers) - outliers_kept >= 0.78 * len(m) and outliers_kept <= 3
    # 0.3 px noise, 44° field of view: rotation about y and translation along x trade off at ~0.1°
    assert rotation_angle_deg(quat_to_rotmat(g.qvec).T @ R) < 0.25
    assert np.degrees(np.arccos(np.clip(g.tvec @ t / np.linalg.norm(t), -1, 1))) < 1.0
    # without trusted intrinsics: F only
    g = verify_matches(x1, x2, m, None, None, GeometryOptions())
    assert g.config == TwoViewConfig.UNCALIBRATED and g.qvec is None and g.E is None
    F_true = np.linalg.inv(K).T @ skew(t) @ R @ np.linalg.inv(K)
    F = g.F / np.linalg.norm(g.F) * np.sign(g.F.ravel() @ F_true.ravel())
    assert np.abs(F - F_true / np.linalg.norm(F_true)).max() < 0.01


def test_ransac_iterations_suffice_for_the_fewest_inliers_a_pair_is_accepted_with():
    import math

    opts = GeometryOptions()
    # 25 matches: a pair needs 15 inliers; 7 of them are drawn with p = C(15, 7) / C(25, 7)
    p = math.comb(15, 7) / math.comb(25, 7)
    assert max_iterations(25, 7, opts) == math.ceil(math.log(1 - opts.confidence) / math.log(1 - p))
    assert max_iterations(15, 7, opts) == 1  # all of them must be inliers: any sample will do
    assert max_iterations(1000, 7, opts) == opts.max_iters  # 25 % inliers: the cap
    assert max_iterations(30, 4, opts) < max_iterations(30, 7, opts)
    # and so bounded, USAC finds such a model: 15 true correspondences among 25 matches
    for seed in range(8):
        x1, x2, m, K, *_ = synthetic_pair("general", n=25, seed=seed)
        x2[:10] = np.random.default_rng(seed).uniform([0, 0], [640, 480], (10, 2))
        g = verify_matches(x1, x2, m, None, None, opts)
        assert g.config == TwoViewConfig.UNCALIBRATED and (g.inliers[:, 0] >= 10).sum() == 15, seed


def test_planar_and_pure_rotation_scenes_are_classified():
    x1, x2, m, K, *_ = synthetic_pair("planar")
    assert verify_matches(x1, x2, m, K, K, GeometryOptions()).config == TwoViewConfig.PLANAR
    x1, x2, m, K, *_ = synthetic_pair("rotation")
    assert verify_matches(x1, x2, m, K, K, GeometryOptions()).config == TwoViewConfig.PANORAMIC


def test_too_few_matches_is_degenerate():
    x1, x2, m, K, *_ = synthetic_pair("general", n=10)
    assert verify_matches(x1, x2, m, K, K, GeometryOptions()).config == TwoViewConfig.DEGENERATE


def test_self_calibration_recovers_focal_and_detects_degeneracy():
    rng = np.random.default_rng(3)
    f, w, h = 900.0, 640, 480
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    Fs = []
    for _ in range(8):
        R = Rotation.from_rotvec(rng.normal(0, 0.15, 3)).as_matrix()
        t = rng.normal(0, 1, 3)
        Fs.append(np.linalg.inv(K).T @ skew(t) @ R @ np.linalg.inv(K))
    found = self_calibrate_focal(Fs, w, h, [1.0] * len(Fs))
    assert abs(found["focal"] - f) / f < 0.01 and found["sharpness"] > 3
    # cameras on a ring all looking at one point: the focal is not observable
    poses = []
    for angle in np.radians([0, 20, 40, 60, 80]):
        centre = np.array([np.sin(angle), 0.3, -np.cos(angle)]) * 5
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append((R, -R @ centre))
    Fs = []
    for (Ri, ti), (Rj, tj) in zip(poses, poses[1:]):
        Rij = Rj @ Ri.T
        Fs.append(np.linalg.inv(K).T @ skew(tj - Rij @ ti) @ Rij @ np.linalg.inv(K))
    assert self_calibrate_focal(Fs, w, h, [1.0] * 4)["sharpness"] < 1.5


def test_pair_selection_methods(tmp_path):
    names = [f"{i:02d}.jpg" for i in range(10)]
    assert len(pairs_mod.exhaustive_pairs(10)) == 45
    seq = pairs_mod.sequential_pairs(10, 3)
    assert (0, 3) in seq and (0, 4) not in seq and len(seq) == 24
    f = tmp_path / "pairs.txt"
    f.write_text("# comment\n00.jpg 01.jpg\n01.jpg\t05.jpg\n05.jpg 01.jpg\n")
    assert read_pairs_file(f, names) == [(0, 1), (1, 5)]
    f.write_text("00.jpg missing.jpg\n")
    with pytest.raises(ReconError, match="line 1: unknown image 'missing.jpg'"):
        read_pairs_file(f, names)


def test_retrieval_finds_images_that_share_descriptors():
    rng = np.random.default_rng(4)
    groups = [rng.random((300, 128)).astype(np.float32) for _ in range(3)]
    sets = []
    for g in groups:  # three places, three photographs of each
        for _ in range(3):
            d = g[rng.choice(300, 200, replace=False)] + rng.normal(0, 0.02, (200, 128)).astype(np.float32)
            d = np.clip(d, 0, None)
            sets.append(np.minimum(255, np.round(d / np.linalg.norm(d, axis=1, keepdims=True) * 512)).astype(np.uint8))
    pairs = pairs_mod.retrieval_pairs(sets, k=2, vocab_size=16)
    assert all(i // 3 == j // 3 for i, j in pairs) and len(pairs) == 9
    # the three places are three parts of the nearest-neighbour graph: cross_k links each image to
    # its most similar images in the other parts, and the graph becomes one
    assert pairs_mod.pair_graph_components(9, pairs).max() == 2
    linked = pairs_mod.retrieval_pairs(sets, k=2, vocab_size=16, cross_k=1)
    assert set(pairs) < set(linked) and pairs_mod.pair_graph_components(9, linked).max() == 0
    across = [(i, j) for i, j in linked if i // 3 != j // 3]
    assert all(any(i in p for p in across) for i in range(9)) and len(across) <= 9


def test_epipole_inside_the_image_means_forward_motion():
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    Ki = np.linalg.inv(K)

    def F(R, t):
        return Ki.T @ skew(t) @ R @ Ki

    size = (640, 480)
    forward = F(Rotation.from_euler("y", 3, degrees=True).as_matrix(), np.array([0.05, 0.0, 1.0]))
    sideways = F(Rotation.from_euler("y", 10, degrees=True).as_matrix(), np.array([1.0, 0.05, 0.1]))
    assert epipole_inside(forward, size, size, 0.5)
    assert not epipole_inside(sideways, size, size, 0.5)


def test_quaternions_agree_with_scipy():
    for seed in range(200):
        r = Rotation.random(random_state=seed)
        x, y, z, w = r.as_quat()
        q = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        assert np.allclose(quat_to_rotmat(q), r.as_matrix(), atol=1e-12)
        assert np.allclose(rotmat_to_quat(r.as_matrix()), q, atol=1e-9)
    for R in (np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1])):  # half turns: w = 0
        assert np.allclose(quat_to_rotmat(rotmat_to_quat(R)), R)


def test_relative_pose_refinement_recovers_the_pose_and_batches_agree():
    x1, x2, _, K, R, t = synthetic_pair("general")
    n1 = (x1 - K[:2, 2]) / K[0, 0]
    n2 = (x2 - K[:2, 2]) / K[0, 0]
    start = Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix() @ R
    R1, t1 = refine_relative_pose(n1, n2, start, t + np.array([0, 0.1, -0.1]), scale=1.0 / K[0, 0])
    assert rotation_angle_deg(R1.T @ R) < 0.25  # with 20 % outliers; see the test above for the bound
    assert np.degrees(np.arccos(t1 @ t / np.linalg.norm(t))) < 1.0
    # k problems at once: each as if alone
    Rs, ts = refine_relative_poses(np.stack([n1, n1 * 1.05]), np.stack([n2, n2 * 1.05]), start,
                                   t + np.array([0, 0.1, -0.1]), np.array([1.0, 1.05]) / K[0, 0])
    R2, t2 = refine_relative_pose(n1 * 1.05, n2 * 1.05, start, t + np.array([0, 0.1, -0.1]), 1.05 / K[0, 0])
    assert np.allclose(Rs[0], R1, atol=1e-7) and np.allclose(ts[1], t2, atol=1e-7)


def _epipolar_scene(n, t, seed=0, shared=0.7, noise=0.3):
    """Two 640 × 480 views of n random points (pixels), F, and descriptors: ``shared`` of the points
    have one in each view (with noise), the others unrelated ones; image 2's features shuffled."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R = Rotation.from_euler("xyz", [1, -4, 2], degrees=True).as_matrix()
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(5, 12, n)]
    x1 = X @ K.T
    x2 = (X @ R.T + t) @ K.T
    x1, x2 = x1[:, :2] / x1[:, 2:], x2[:, :2] / x2[:, 2:]
    x1 += rng.normal(0, noise, x1.shape)
    x2 += rng.normal(0, noise, x2.shape)
    d1 = rng.random((n, 128)).astype(np.float32) ** 4  # sparse-ish, like SIFT
    d2 = np.abs(d1 + rng.normal(0, 0.02, d1.shape).astype(np.float32))
    unrelated = rng.random(n) > shared
    d2[unrelated] = rng.random((int(unrelated.sum()), 128)).astype(np.float32) ** 4
    q = lambda d: np.minimum(255, np.round(512 * d / np.linalg.norm(d, axis=1, keepdims=True))).astype(np.uint8)
    perm = rng.permutation(n)  # feature perm[k] of image 2 is point k
    inverse = np.argsort(perm)
    F = np.linalg.inv(K).T @ skew(t) @ R @ np.linalg.inv(K)
    return x1, x2[inverse], q(d1), q(d2)[inverse], F, perm, ~unrelated


def _dense_guided(p1, p2, d1, d2, F, max_error, opts):
    """The definition guided_matches implements: every pair compared, those off the lines dropped."""
    h1, h2 = np.c_[p1, np.ones(len(p1))], np.c_[p2, np.ones(len(p2))]
    l2, l1 = h1 @ F.T, h2 @ F
    sampson2 = (l2 @ h2.T) ** 2 / (l2[:, :1] ** 2 + l2[:, 1:2] ** 2 + (l1[:, 0] ** 2 + l1[:, 1] ** 2)[None])
    s = similarities(d1, d2)
    s[sampson2 >= max_error**2] = -1
    best = BestMatches(len(d1), len(d2))
    best.add(slice(None), s)
    out = best.matches(opts)
    return out[best.best_s[out[:, 0]] > -1]


@pytest.mark.parametrize("motion", ["sideways", "parallel lines", "forward"])
def test_guided_matching_equals_comparing_every_pair_near_the_lines(motion):
    t = {"sideways": [-1.0, 0.2, 0.3], "parallel lines": [-1.0, 0, 0], "forward": [0.1, 0.05, 1.0]}[motion]
    x1, x2, q1, q2, F, *_ = _epipolar_scene(1500, np.array(t))
    d1, d2 = unit_descriptors(q1), unit_descriptors(q2)
    fast = {tuple(m) for m in guided_matches(x1, x2, d1, d2, F, 4.0, MatchOptions())}
    dense = {tuple(m) for m in _dense_guided(x1, x2, d1, d2, F, 4.0, MatchOptions())}
    assert len(dense) > 500 and len(fast ^ dense) <= 0.002 * len(dense)


def test_coarse_to_fine_matching_finds_the_matches_and_falls_back_to_all_against_all():
    x1, x2, q1, q2, F, perm, shared = _epipolar_scene(3000, np.array([-1.0, 0.2, 0.3]), shared=0.6)
    kps1 = np.c_[x1, np.ones((len(x1), 1)), np.zeros((len(x1), 2)), np.ones((len(x1), 1))].astype(np.float32)
    kps1[:, 2] = kps1[:, 5] = np.random.default_rng(1).uniform(1, 10, len(x1))  # scales
    kps2 = kps1.copy()
    kps2[:, :2] = x2
    kps2[perm] = kps2.copy()[np.arange(len(x1))]  # image 2's feature perm[k] keeps point k's scale
    kps2[:, :2] = x2
    opts = MatchOptions()
    d1, d2 = unit_descriptors(q1), unit_descriptors(q2)
    found = coarse_to_fine_matches(kps1, kps2, d1, d2, ((640, 480), (640, 480)), opts)
    right = perm[found[:, 0]] == found[:, 1]
    assert right.sum() >= 0.95 * shared.sum() and (~right).sum() <= 0.01 * len(found)
    # unrelated positions: no F, so every feature is compared with every other, as the brute force does
    shuffled = kps2.copy()
    shuffled[:, :2] = np.random.default_rng(2).uniform([0, 0], [640, 480], (len(x2), 2))
    fallback = coarse_to_fine_matches(kps1, shuffled, d1, d2, ((640, 480), (640, 480)), opts)
    brute = match_brute(d1, d2, opts)
    assert {tuple(m) for m in fallback} == {tuple(m) for m in brute}


def test_best_matches_merge_column_blocks():
    rng = np.random.default_rng(3)
    s = rng.random((50, 80)).astype(np.float32)
    whole, parts = BestMatches(50, 80), BestMatches(50, 80)
    whole.add(slice(None), s.copy())
    parts.add(slice(None), s[:, 50:].copy(), 50)
    parts.add(np.arange(50), s[:, :50].copy(), 0)
    for name in ("best_j", "best_s", "second_s", "col_best_s"):
        assert np.array_equal(getattr(whole, name), getattr(parts, name)), name


def test_connected_component_sizes():
    assert sorted(connected_component_sizes([1, 2, 3, 4, 5], [(1, 2), (2, 3), (5, 4)])) == [2, 3]
    assert connected_component_sizes([7], []) == [1]
