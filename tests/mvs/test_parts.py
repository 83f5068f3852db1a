"""Fusion by parts: separate SfM models registered onto model 0, and the clusters of a cluster-split SfM
fused one by one and aligned by ICP."""

from __future__ import annotations

import json
import logging

import numpy as np
from scipy.spatial.transform import Rotation

from recon.cli import main
from recon.io.ply import PointCloud
from recon.registration import refine_alignment
from tests.conftest import run_recon


def _f1(ws_root, scene, cloud_path, capsys) -> float:
    extent = json.loads((scene / "scene.json").read_text())["extent_m"]
    capsys.readouterr()
    assert main(["eval", "cloud", str(cloud_path), "--gt", str(scene / "gt" / "points.ply"), "--align", "icp",
                 "--cameras", str(ws_root), "--gt-cameras", str(scene / "gt" / "sparse"),
                 "--tolerances", f"{0.005 * extent}", "--json"]) == 0
    return json.loads(capsys.readouterr().out)["f1"][0]


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1))))


def test_icp_refines_parts_that_are_nearly_aligned():
    rng = np.random.default_rng(0)
    u, v = rng.random((2, 40_000))
    # a bumpy sheet and a wall: enough relief for point-to-plane ICP in every direction
    sheet = np.c_[u, v, 0.05 * np.sin(6 * u) * np.cos(5 * v)]
    wall = np.c_[u, np.full_like(u, 1.0), 0.6 * v]
    points = np.vstack([sheet, wall])
    parts = [points[points[:, 0] < 0.6], points[points[:, 0] > 0.4]]
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("xyz", [0.8, -0.5, 1.0], degrees=True).as_matrix()
    M[:3, 3] = [0.01, -0.008, 0.005]
    moved = parts[1] @ M[:3, :3].T + M[:3, 3]
    transforms, edges = refine_alignment([parts[0], moved])
    assert edges and edges[0][:2] == (0, 1)
    expected = np.linalg.inv(M)
    assert _angle(transforms[1][:3, :3], expected[:3, :3]) < 0.1
    assert np.linalg.norm(transforms[1][:3, 3] - expected[:3, 3]) < 2e-3


def test_separate_models_are_registered_onto_model_0_or_kept_apart(synthetic_scene):
    """Model 1 sees an overlapping part of the scene in a frame moved by a Sim(3), model 2 a part that
    does not overlap: model 1 joins model 0's cloud, model 2 is kept in its own frame."""
    from recon.config import FusionOptions
    from recon.io.ply import read_point_cloud
    from recon.stages.fusion import _merge_parts

    scene = synthetic_scene("object", 8)
    gt = read_point_cloud(scene / "gt" / "points.ply").points
    gt = gt[gt[:, 2] > 0.02]  # without the floor: boxes on a square floor look alike turned by 90° or 180°
    gt = gt[np.random.default_rng(0).choice(len(gt), min(len(gt), 15_000), replace=False)]
    x = gt[:, 0]
    S = np.eye(4)
    S[:3, :3] = 1.7 * Rotation.from_euler("zyx", [40, 10, -20], degrees=True).as_matrix()
    S[:3, 3] = [0.5, -1.0, 2.0]
    far = np.random.default_rng(1).normal(size=(5000, 3)) * 0.05 + [30, 0, 0]
    clouds = {"0": PointCloud(gt[x < 0.15]), "1": PointCloud(gt[x > -0.25] @ S[:3, :3].T + S[:3, 3]),
              "2": PointCloud(far)}
    merged, report = _merge_parts(clouds, FusionOptions(), logging.getLogger("recon.test"))
    assert report["models"]["1"]["merged"] and not report["models"]["2"]["merged"], report["models"]
    assert set(merged) == {0, 2} and len(merged[0]) == len(clouds["0"]) + len(clouds["1"])
    T = np.array(report["models"]["1"]["T"])
    expected = np.linalg.inv(S)
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    assert abs(scale * 1.7 - 1) < 0.02
    assert _angle(T[:3, :3] / scale, expected[:3, :3] * 1.7) < 1.0
    moved_back = clouds["1"].points @ T[:3, :3].T + T[:3, 3]
    assert np.median(np.linalg.norm(moved_back - gt[x > -0.25], axis=1)) < 0.01


def test_clusters_of_a_split_sfm_are_fused_apart_and_aligned(synthetic_scene, tmp_path, capsys):
    scene = synthetic_scene("object", 8)
    ws = run_recon(scene / "images", tmp_path / "ws", until="fusion",
                   overrides=["sfm.max_cluster_size=4", "sfm.cluster_overlap=2", "dense.max_image_size=320"])
    clusters = json.loads((ws.root / "sparse" / "clusters.json").read_text())["clusters"]
    assert len(clusters) == 2 and sum(map(len, clusters)) == 8
    counts = json.loads((ws.root / "summary.json").read_text())["stages"]["fusion"]["counts"]
    assert counts["parts"] == 2, counts
    report = json.loads((ws.root / "dense" / "parts.json").read_text())
    T = np.array(report["parts"]["0.1"]["T"])  # one global BA frame: ICP finds (almost) nothing to correct
    assert _angle(T[:3, :3], np.eye(3)) < 0.2
    assert _f1(ws.root, scene, ws.root / "dense" / "fused.ply", capsys) >= 0.75  # measured 0.805 at 320 px


def test_cloud_transform_keeps_normals_unit():
    from recon.geometry.cloud import concatenate, transformed

    cloud = PointCloud(np.eye(3), np.full((3, 3), 9, np.uint8), np.eye(3, dtype=np.float32),
                       {"views": np.ones(3, np.float32)})
    T = np.eye(4)
    T[:3, :3] = 2.0 * Rotation.from_euler("z", 90, degrees=True).as_matrix()
    out = concatenate([cloud, transformed(cloud, T)])
    assert len(out) == 6 and out.scalars["views"].shape == (6,)
    assert np.allclose(np.linalg.norm(out.normals, axis=1), 1)
    assert np.allclose(out.points[3], [0, 2, 0])
