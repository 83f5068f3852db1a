"""The first half of SfM on real images: COLMAP's mapper on OUR database registers every image, and our
verified geometry agrees with the ground-truth cameras."""

from __future__ import annotations

import numpy as np
import pytest

from recon.geometry import quat_to_rotmat, rotation_angle_deg, skew
from recon.io.database import TwoViewConfig, pair_id
from recon.io.groundtruth import read_middlebury_par, read_strecha_folder
from tests.conftest import dataset

# temple's intrinsics in COLMAP's pixel convention (Middlebury's cx, cy + 0.5)
TEMPLE_K = "1520.4,1525.9,302.82,247.37"


def _images(data_dir, name):
    return dataset(data_dir, name) / ("images" if name != "temple_sparse_ring" else "")


def _largest_colmap_model(ws, images, tmp_path):
    import pycolmap

    pycolmap.logging.minloglevel = 2
    models = pycolmap.incremental_mapping(str(ws.database_path), str(images), str(tmp_path / "colmap"))
    return max(models.values(), key=lambda r: r.num_reg_images())


@pytest.mark.parametrize("name, count", [("temple_sparse_ring", 16), ("fountain_p11_small", 11),
                                         ("sceaux_castle", 11)])
def test_colmap_mapper_on_our_database_registers_every_image(data_dir, pipeline_runs, tmp_path, name, count):
    images = _images(data_dir, name)
    ws = pipeline_runs(images, name)
    model = _largest_colmap_model(ws, images, tmp_path)
    assert model.num_reg_images() == count
    with ws.database() as db:
        assert len(db.images()) == count


def _gt(data_dir, name):
    if name == "temple_sparse_ring":
        return read_middlebury_par(dataset(data_dir, name) / "templeSR_par.txt")
    return read_strecha_folder(dataset(data_dir, name) / "gt_dense_cameras")


def _pair_errors(ws, gt):
    """Per verified pair: GT rotation angle, rotation error of our E (or None), median symmetric
    epipolar distance of the inliers to the GT epipolar lines, inlier ratio."""
    out = []
    with ws.database() as db:
        names = {im.image_id: im.name for im in db.images()}
        kps = {i: db.read_keypoints(i)[:, :2].astype(float) for i in names}
        raw = db.num_matches()
        for (a, b), g in db.two_view_geometries().items():
            if len(g.inliers) == 0:
                continue
            ga, gb = gt[names[a]], gt[names[b]]
            R = gb.R @ ga.R.T
            t = gb.t - R @ ga.t
            F = np.linalg.inv(gb.K).T @ skew(t) @ R @ np.linalg.inv(ga.K)
            x1 = np.c_[kps[a][g.inliers[:, 0]], np.ones(len(g.inliers))]
            x2 = np.c_[kps[b][g.inliers[:, 1]], np.ones(len(g.inliers))]
            l2, l1 = x1 @ F.T, x2 @ F
            d = np.abs((x2 * l2).sum(1))
            epi = 0.5 * (d / np.hypot(l2[:, 0], l2[:, 1]) + d / np.hypot(l1[:, 0], l1[:, 1]))
            rot_err = rotation_angle_deg(quat_to_rotmat(g.qvec).T @ R) if g.config == TwoViewConfig.CALIBRATED else None
            ratio = len(g.inliers) / max(raw.get(pair_id(a, b), 1), 1)
            out.append((rotation_angle_deg(R), rot_err, float(np.median(epi)), ratio))
    return out


@pytest.mark.parametrize("name, intrinsics", [("temple_sparse_ring", TEMPLE_K), ("fountain_p11_small", None)])
def test_verified_geometry_matches_ground_truth(data_dir, pipeline_runs, name, intrinsics):
    images = _images(data_dir, name)
    if intrinsics:  # temple's ring makes the focal unobservable from two views: give the known one
        ws = pipeline_runs(images, name + "_known_K", camera_model="PINHOLE", camera_params=intrinsics)
    else:  # fountain: the focal is self-calibrated from the fundamental matrices
        ws = pipeline_runs(images, name)
        with ws.database() as db:
            (cam,) = db.cameras().values()
        assert cam.prior_focal_length and abs(cam.params[0] - 689.87) / 689.87 < 0.01
    errors = _pair_errors(ws, _gt(data_dir, name))
    neighbours = [e for e in errors if e[0] <= 30.0]
    rot = [e[1] for e in neighbours if e[1] is not None]
    assert len(rot) >= 8
    assert np.median(rot) < 0.5, np.median(rot)
    assert np.median([e[2] for e in neighbours]) < 1.0
    assert np.median([e[3] for e in neighbours]) > 0.6
    assert np.median([e[2] for e in errors]) < 1.0
