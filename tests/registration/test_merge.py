"""recon merge: clouds of overlapping parts of a scene, moved apart, are registered back together."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.cli import main
from recon.io.ply import PointCloud, read_point_cloud, write_ply


def test_three_overlapping_parts_merge_back(synthetic_scene, tmp_path, capsys):
    scene = synthetic_scene("object", 8)
    gt = read_point_cloud(scene / "gt" / "points.ply").points
    gt = gt[gt[:, 2] > 0.02]  # the objects without the ground: a flat square is symmetric to FPFH + RANSAC
    rng = np.random.default_rng(0)
    gt = gt[rng.choice(len(gt), min(len(gt), 60_000), replace=False)]
    x = gt[:, 0]
    parts = [gt[x < 0.1], gt[(x > -0.4) & (x < 0.4)], gt[x > -0.1]]  # overlapping slabs
    truth = []
    for k, part in enumerate(parts):
        R = Rotation.from_euler("zyx", [25 * k, 5 * k, -4 * k], degrees=True).as_matrix()
        t = np.array([0.3 * k, -0.2 * k, 0.1 * k])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        truth.append(T)
        write_ply(tmp_path / f"part{k}.ply", PointCloud(part @ R.T + t))
    out = tmp_path / "merged.ply"
    assert main(["merge", *[str(tmp_path / f"part{k}.ply") for k in range(3)], "-o", str(out)]) == 0
    capsys.readouterr()
    transforms = [np.array(T) for T in json.loads(out.with_suffix(".json").read_text())["transforms"]]
    for k in (1, 2):
        # expected: part k's frame → part 0's frame = truth[0] · truth[k]⁻¹
        expected = truth[0] @ np.linalg.inv(truth[k])
        angle = np.degrees(np.arccos(np.clip((np.trace(transforms[k][:3, :3] @ expected[:3, :3].T) - 1) / 2, -1, 1)))
        assert angle < 0.5
        assert np.linalg.norm(transforms[k][:3, 3] - expected[:3, 3]) < 0.02
    assert len(read_point_cloud(out)) == sum(len(p) for p in parts)


def test_merge_needs_two_clouds(tmp_path, capsys):
    write_ply(tmp_path / "a.ply", PointCloud(np.random.default_rng(0).random((100, 3))))
    assert main(["merge", str(tmp_path / "a.ply"), "-o", str(tmp_path / "m.ply")]) == 1
    assert "at least two" in capsys.readouterr().err
    pytest.importorskip("open3d")
