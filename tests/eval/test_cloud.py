"""ETH3D-style cloud metrics on clouds with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from recon.cli import main
from recon.eval.cloud import evaluate_cloud
from recon.io.ply import PointCloud, read_point_cloud, write_ply


def plane(spacing: float, size: float = 0.5) -> np.ndarray:
    g = np.arange(0, size, spacing)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_itself_scores_one_everywhere():
    gt = plane(0.005)
    result = evaluate_cloud(gt, gt, tolerances=(0.001, 0.01, 0.1), voxel_size=0.01)
    assert result.accuracy == [1.0, 1.0, 1.0]
    assert result.completeness == [1.0, 1.0, 1.0]
    assert result.f1 == [1.0, 1.0, 1.0]


def test_gaussian_noise_matches_the_analytic_fraction():
    """Isotropic noise σ on points of a dense plane, away from its border: the distance to the GT is
    |normal component| (the GT spacing is σ/10), so the accuracy at τ is erf(τ / (σ√2))."""
    sigma = 0.01
    gt = plane(sigma / 10)
    rng = np.random.default_rng(0)
    interior = gt[np.all((gt[:, :2] > 0.1) & (gt[:, :2] < 0.4), axis=1)]
    noisy = interior + rng.normal(0, sigma, interior.shape)
    tolerances = (0.005, 0.01, 0.02)
    result = evaluate_cloud(noisy, gt, tolerances, voxel_size=None)  # per point, as the analytic value
    for tau, acc in zip(tolerances, result.accuracy):
        assert acc == pytest.approx(math.erf(tau / (sigma * math.sqrt(2))), abs=0.02)


def test_missing_half_gives_half_completeness_and_full_accuracy():
    gt = plane(0.005)
    half = gt[gt[:, 0] < 0.25]
    result = evaluate_cloud(half, gt, tolerances=(0.01, 0.02), voxel_size=0.01)
    assert result.accuracy == pytest.approx([1.0, 1.0])
    for c in result.completeness:
        assert c == pytest.approx(0.5, abs=0.05)


def test_outliers_count_against_accuracy_unless_outside_the_observed_radius():
    gt = plane(0.005)
    near = np.array([[0.2, 0.2, 0.3]] * 10)
    far = np.array([[5.0, 5.0, 5.0]] * 10)
    rec = np.vstack([gt, near, far])
    strict = evaluate_cloud(rec, gt, tolerances=(0.01,), voxel_size=None)
    assert strict.n_evaluated == len(rec)
    assert strict.accuracy[0] == pytest.approx(len(gt) / len(rec))
    observed = evaluate_cloud(rec, gt, tolerances=(0.01,), voxel_size=None, observed_radius=1.0)
    assert observed.n_evaluated == len(gt) + 10
    assert observed.accuracy[0] == pytest.approx(len(gt) / (len(gt) + 10))


def test_cli_aligns_a_sim3_copy_and_scores_one(synthetic_scene, tmp_path, capsys):
    scene = synthetic_scene("object", 8)
    gt = read_point_cloud(scene / "gt" / "points.ply")
    rng = np.random.default_rng(1)
    pts = gt.points[rng.choice(len(gt.points), 60_000, replace=False)]
    angle = np.deg2rad(40)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    R = R @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    moved = 2.5 * pts @ R.T + np.array([3.0, -1.0, 0.5])
    write_ply(tmp_path / "gt.ply", PointCloud(pts))
    write_ply(tmp_path / "moved.ply", PointCloud(moved))
    extent = json.loads((scene / "scene.json").read_text())["extent_m"]
    tolerances = f"{0.005 * extent},{0.01 * extent},{0.05 * extent}"
    argv = ["eval", "cloud", str(tmp_path / "moved.ply"), "--gt", str(tmp_path / "gt.ply"),
            "--tolerances", tolerances, "--json", "--errors-ply", str(tmp_path / "errors.ply")]
    assert main(argv) == 0
    unaligned = json.loads(capsys.readouterr().out)
    assert max(unaligned["f1"]) < 0.2
    assert main(argv + ["--align", "icp"]) == 0
    aligned = json.loads(capsys.readouterr().out)
    assert min(aligned["f1"]) > 0.99, aligned
    T = np.array(aligned["transform"])
    assert np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(1 / 2.5, rel=1e-3)
    errors = read_point_cloud(tmp_path / "errors.ply")
    assert len(errors) == len(moved) and errors.colors is not None


def test_mesh_ground_truth_is_sampled(synthetic_scene, capsys):
    scene = synthetic_scene("object", 8)
    assert main(["eval", "cloud", str(scene / "gt" / "points.ply"), "--gt", str(scene / "gt" / "mesh.ply"),
                 "--tolerances", "0.02,0.05", "--mesh-samples", "300000", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # Every visible sample lies on the mesh (300 000 samples over ~18 m² are < 2 cm apart); the mesh
    # has unseen parts (under the objects), so completeness is below one.
    assert out["accuracy"] == pytest.approx([1.0, 1.0], abs=1e-3)
    assert 0.5 < out["completeness"][1] < 1.0


def test_bad_input_names_the_file(tmp_path, capsys):
    bad = tmp_path / "broken.ply"
    bad.write_text("not a ply")
    assert main(["eval", "cloud", str(bad), "--gt", str(bad)]) == 1
    assert "broken.ply" in capsys.readouterr().err


def test_accuracy_to_the_exact_surface_is_not_capped_by_the_gt_spacing(tmp_path, capsys):
    """Points on a square, GT points 4 cm apart on it: against the points, accuracy at 1 cm counts only
    the points near one; against the square's two triangles, every point is on the surface (the CLI
    with --gt-surface). Points 2 cm off the surface are inaccurate either way."""
    import trimesh

    gt = plane(0.04, size=0.48)
    on = plane(0.004, size=0.48)
    rng = np.random.default_rng(1)
    off = on[rng.choice(len(on), len(on) // 10, replace=False)] + [0, 0, 0.02]
    square = trimesh.Trimesh([[0, 0, 0], [0.48, 0, 0], [0.48, 0.48, 0], [0, 0.48, 0]], [[0, 1, 2], [0, 2, 3]])
    points_only = evaluate_cloud(np.r_[on, off], gt, tolerances=(0.01,), voxel_size=None)
    to_surface = evaluate_cloud(np.r_[on, off], gt, tolerances=(0.01,), voxel_size=None,
                                surface=(square.vertices, square.faces))
    share_on = len(on) / (len(on) + len(off))
    assert points_only.accuracy[0] < 0.5 * share_on
    assert to_surface.accuracy[0] == pytest.approx(share_on, abs=1e-9)
    assert to_surface.completeness == points_only.completeness == [1.0]
    write_ply(tmp_path / "rec.ply", PointCloud(np.r_[on, off]))
    write_ply(tmp_path / "gt.ply", PointCloud(gt))
    square.export(tmp_path / "surface.ply")
    assert main(["eval", "cloud", str(tmp_path / "rec.ply"), "--gt", str(tmp_path / "gt.ply"), "--gt-surface",
                 str(tmp_path / "surface.ply"), "--tolerances", "0.01", "--voxel", "0.001", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["accuracy"][0] == pytest.approx(share_on, abs=0.02)
