"""Our SfM on real images, against the ground-truth cameras (figures of issue #4)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses
from tests.conftest import dataset
from tests.features.test_real_data import TEMPLE_K, _images


def _summary(ws):
    return json.loads(ws.summary_path.read_text())["stages"]["sfm"]["counts"]


def _gt_path(data_dir, name):
    if name == "temple_sparse_ring":
        return dataset(data_dir, name) / "templeSR_par.txt"
    return dataset(data_dir, name) / "gt_dense_cameras"


@pytest.mark.parametrize("name, count, auc5, rot_median", [
    ("temple_sparse_ring", 16, 60.0, None),   # COLMAP: 13/16, AUC@5 40.8
    ("fountain_p11_small", 11, 95.0, 0.15),  # COLMAP: AUC@5 94.2, 0.20°
])
def test_sfm_with_unknown_focal_against_ground_truth(data_dir, pipeline_runs, name, count, auc5, rot_median):
    ws = pipeline_runs(_images(data_dir, name), name)
    counts = _summary(ws)
    assert counts["registered"] == count and counts["models"] == 1
    assert counts["mean_reprojection_error"] <= 0.6
    metrics = evaluate_poses(read_colmap_poses(ws.root / "sparse" / "0"), read_gt_poses(_gt_path(data_dir, name)))
    assert metrics["n_registered"] == count
    assert metrics["auc5"] >= auc5, metrics
    if rot_median is not None:
        assert metrics["rot_err_deg_median"] <= rot_median, metrics


def test_global_mapper_registers_every_image_against_ground_truth(data_dir, pipeline_runs):
    """sfm.mapper = global: the temple through the stage, fountain on the incremental run's database."""
    from pathlib import Path

    from recon.config import load_options
    from recon.sfm.global_mapper import GlobalMapper
    from recon.stages.sfm import load_input

    name = "temple_sparse_ring"
    ws = pipeline_runs(_images(data_dir, name), name + "_global", overrides=["sfm.mapper=global"])
    assert _summary(ws)["registered"] == 16 and _summary(ws)["models"] == 1
    metrics = evaluate_poses(read_colmap_poses(ws.root / "sparse" / "0"), read_gt_poses(_gt_path(data_dir, name)))
    assert metrics["n_registered"] == 16 and metrics["auc5"] >= 90, metrics  # incremental: 95.9

    name = "fountain_p11_small"
    ws = pipeline_runs(_images(data_dir, name), name)
    with ws.database() as db:
        data, images, _ = load_input(db)
    result = GlobalMapper(data, load_options("default", ["sfm.mapper=global"]).sfm).run()
    model = result.models[0]
    assert len(result.models) == 1 and len(model.R) == 11 and not result.unregistered
    poses = {Path(images[i].name).name: (model.R[i], model.t[i]) for i in model.R}
    metrics = evaluate_poses(poses, read_gt_poses(_gt_path(data_dir, name)))
    assert metrics["auc5"] >= 90 and metrics["rot_err_deg_median"] <= 0.15, metrics  # incremental: 97.3, 0.10°


def test_sfm_with_known_intrinsics(data_dir, pipeline_runs):
    name = "temple_sparse_ring"
    ws = pipeline_runs(_images(data_dir, name), name + "_known_K_fixed", camera_model="PINHOLE", camera_params=TEMPLE_K,
                       overrides=["sfm.fix_intrinsics=true"])
    metrics = evaluate_poses(read_colmap_poses(ws.root / "sparse" / "0"), read_gt_poses(_gt_path(data_dir, name)))
    assert metrics["n_registered"] == 16
    assert metrics["auc5"] >= 95 and metrics["rot_err_deg_median"] <= 0.1, metrics
    assert _summary(ws)["mean_reprojection_error"] <= 0.6


def test_sceaux(data_dir, pipeline_runs):
    # 100_7110.JPG sees too few triangulated points for PnP: it registers from its 2D-2D matches
    ws = pipeline_runs(_images(data_dir, "sceaux_castle"), "sceaux_castle")
    counts = _summary(ws)
    assert counts["registered"] == 11 and counts["models"] == 1 and counts["mean_reprojection_error"] <= 0.6


def test_lund_street_in_one_model(data_dir, pipeline_runs):
    # forward motion along a street of repeated façades (COLMAP registers 2 of 29 in the issue); a walk
    # is a sequence, so its pairs are the sequential ones, 10 neighbours on each side (235 of the 406:
    # matching took 78 s of the exhaustive run's 110 s; bench/sfm_vs_colmap.py runs the default)
    ws = pipeline_runs(_images(data_dir, "lund_street"), "lund_street_sequential",
                       overrides=["pairs.method=sequential", "pairs.loop_closure=false"])
    counts = _summary(ws)
    assert counts["registered"] == 29 and counts["models"] == 1 and counts["mean_reprojection_error"] <= 0.6


def test_pycolmap_reads_our_model_with_our_statistics(data_dir, pipeline_runs):
    import pycolmap

    ws = pipeline_runs(_images(data_dir, "temple_sparse_ring"), "temple_sparse_ring")
    rec = pycolmap.Reconstruction(str(ws.root / "sparse" / "0"))
    stats = _summary(ws)["model_statistics"][0]
    assert rec.num_reg_images() == stats["registered_images"] and rec.num_points3D() == stats["points"]
    assert rec.compute_mean_reprojection_error() == pytest.approx(stats["mean_reprojection_error"], rel=1e-6)
    # pycolmap's own recomputation of the errors agrees too
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() == pytest.approx(stats["mean_reprojection_error"], rel=1e-3)
    assert np.isclose(rec.compute_mean_track_length(), stats["mean_track_length"])


def test_our_bundle_adjustment_reaches_the_cost_of_ceres(data_dir, pipeline_runs):
    import importlib.util

    import pycolmap

    from recon.sfm.ba import (
        BAOptions,
        problem_from_reconstruction,
        solve,
        total_cost,
        update_reconstruction,
    )
    from tests.conftest import ROOT

    spec = importlib.util.spec_from_file_location("bench_ba", ROOT / "bench" / "bundle_adjustment.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    ws = pipeline_runs(_images(data_dir, "temple_sparse_ring"), "temple_sparse_ring")
    rec, problem, image_ids, point_ids = bench.perturbed_problem(ws.root / "sparse" / "0", 0.3, 0)
    start = total_cost(problem)
    update_reconstruction(rec, problem, image_ids, point_ids)
    solve(problem, BAOptions(max_iterations=100))
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = 1.0
    pycolmap.bundle_adjustment(rec, options)
    ceres = total_cost(problem_from_reconstruction(rec, set())[0])
    ours = total_cost(problem)
    assert ours < 0.1 * start
    assert abs(ours - ceres) / ceres < 0.01, (ours, ceres)
