"""Dense reconstruction on synthetic scenes with exact ground truth, and the dense file formats."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon import ReconError
from recon.cli import main
from recon.io.maps import read_colmap_array, read_pfm, write_colmap_array
from recon.io.ply import PointCloud, read_mesh, read_point_cloud, write_mesh, write_ply
from tests.conftest import run_recon


def test_colmap_depth_map_format_round_trips_and_pycolmap_reads_it(tmp_path):
    import pycolmap

    depth = np.random.default_rng(0).random((7, 5)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", depth)
    assert np.array_equal(read_colmap_array(tmp_path / "d.bin"), depth)
    theirs = pycolmap.DepthMap()
    theirs.read(str(tmp_path / "d.bin"))
    assert np.allclose(theirs.to_array(), depth)
    normals = np.random.default_rng(1).random((4, 6, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", normals)
    assert np.array_equal(read_colmap_array(tmp_path / "n.bin"), normals)


def test_ply_obj_glb_round_trip(tmp_path):
    import trimesh

    box = trimesh.creation.box()
    colors = np.tile([[200, 30, 40, 255]], (len(box.vertices), 1)).astype(np.uint8)
    for suffix in ("ply", "obj", "glb"):
        write_mesh(tmp_path / f"m.{suffix}", box.vertices, box.faces, colors)
        back = read_mesh(tmp_path / f"m.{suffix}")
        assert len(back.faces) == len(box.faces)
        assert np.allclose(np.sort(back.vertices, axis=0), np.sort(box.vertices, axis=0), atol=1e-6)
    glb = trimesh.load(tmp_path / "m.glb", force="mesh")
    assert np.asarray(glb.visual.vertex_colors)[0, :3].tolist() == [200, 30, 40]
    cloud = PointCloud(np.random.default_rng(0).random((50, 3)), np.full((50, 3), 7, np.uint8),
                       np.tile([0, 0, 1.0], (50, 1)), {"views": np.arange(50, dtype=np.float32)})
    write_ply(tmp_path / "c.ply", cloud)
    back = read_point_cloud(tmp_path / "c.ply")
    assert np.allclose(back.points, cloud.points, atol=1e-6) and (back.colors == 7).all()
    assert np.allclose(back.normals, cloud.normals) and np.array_equal(back.scalars["views"], np.arange(50))
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "short.ply").write_bytes(data[:-10])
    with pytest.raises(ReconError, match="truncated"):
        read_point_cloud(tmp_path / "short.ply")


@pytest.mark.parametrize("method, good_fraction", [("planesweep", 0.8), ("patchmatch", 0.85), ("sgbm", 0.6)])
def test_depth_maps_with_true_cameras(synthetic_scene, method, good_fraction):
    """Per view, the share of textured pixels with ground truth that are within 1 % of the true depth
    (measured: plane sweep 0.94–0.96; PatchMatch 0.97–0.98; SGBM 0.69–0.71, its pairs 30° apart exceed
    its disparity range here), and of the pixels with a depth, at least 90 % are within 1 % (measured:
    94–97 %). PatchMatch's normals are unit vectors facing the camera where it has a depth."""
    from recon.mvs.patchmatch import PatchMatchOptions, patchmatch
    from recon.mvs.planesweep import PlaneSweepOptions, plane_sweep
    from recon.mvs.sgbm import SgbmOptions, sgbm_depth
    from recon.synthetic.scenes import load_views

    scene = synthetic_scene("object", 8)
    views = load_views(scene)
    gray = {v.name: cv2.imread(str(scene / "images" / v.name), cv2.IMREAD_GRAYSCALE).astype(np.float32) for v in views}
    for r in (2, 5):
        ref = views[r]
        sources = []
        for s in (r - 2, r - 1, r + 1, r + 2):
            src = views[s]
            R_rel = src.R @ ref.R.T
            sources.append((gray[src.name], src.K, R_rel, src.t - R_rel @ ref.t))
        gt = read_pfm(scene / "gt" / "depth" / (ref.name[:-4] + ".pfm"))
        finite = gt[np.isfinite(gt)]
        depth_range = (0.8 * finite.min(), 1.2 * finite.max())
        if method == "sgbm":
            depth, confidence = sgbm_depth(gray[ref.name], ref.K, sources, depth_range, SgbmOptions())
        elif method == "patchmatch":
            depth, confidence, normals = patchmatch(gray[ref.name], ref.K, sources, depth_range, PatchMatchOptions())
            has = np.isfinite(depth)
            assert (confidence[has] >= PatchMatchOptions().min_ncc).all()
            assert np.allclose(np.linalg.norm(normals[has], axis=1), 1, atol=1e-4)
            u, v = np.meshgrid(np.arange(depth.shape[1]) + 0.5, np.arange(depth.shape[0]) + 0.5)
            rays = np.dstack([u, v, np.ones(depth.shape)]) @ np.linalg.inv(ref.K).T
            assert (np.sum(normals * rays, axis=2)[has] < 0).all()
        else:
            depth, confidence = plane_sweep(gray[ref.name], ref.K, sources, depth_range, PlaneSweepOptions())
            assert (confidence[np.isfinite(depth)] >= 0.4).all()
        std = np.sqrt(np.maximum(cv2.blur(gray[ref.name] ** 2, (7, 7)) - cv2.blur(gray[ref.name], (7, 7)) ** 2, 0))
        textured = np.isfinite(gt) & (std > 1.5)
        with np.errstate(invalid="ignore"):  # inf − inf on the sky
            good = textured & np.isfinite(depth) & (np.abs(depth - gt) < 0.01 * gt)
        assert good.sum() / textured.sum() >= good_fraction, (ref.name, good.sum() / textured.sum())
        with np.errstate(invalid="ignore"):
            has = np.isfinite(depth) & np.isfinite(gt)
            assert (np.abs(depth - gt)[has] < 0.01 * gt[has]).mean() >= 0.9


def test_geometric_pass_removes_depths_the_sources_contradict(synthetic_scene):
    """PatchMatch's geometric pass, given the sources' true depth maps, keeps the photometric pass's good
    pixels (within 1 % of the true depth) and has fewer wrong ones."""
    from recon.mvs.patchmatch import PatchMatchOptions, patchmatch, patchmatch_geometric
    from recon.synthetic.scenes import load_views

    scene = synthetic_scene("object", 8)
    views = load_views(scene)
    gray = {v.name: cv2.imread(str(scene / "images" / v.name), cv2.IMREAD_GRAYSCALE).astype(np.float32) for v in views}
    truth = {v.name: read_pfm(scene / "gt" / "depth" / (v.name[:-4] + ".pfm")) for v in views}
    ref = views[3]
    sources, source_depths = [], []
    for src in (views[1], views[2], views[4], views[5]):
        R_rel = src.R @ ref.R.T
        sources.append((gray[src.name], src.K, R_rel, src.t - R_rel @ ref.t))
        source_depths.append(np.where(np.isfinite(truth[src.name]), truth[src.name], 0).astype(np.float32))
    gt = truth[ref.name]
    depth_range = (0.8 * np.nanmin(np.where(np.isfinite(gt), gt, np.nan)), 1.2 * np.nanmax(np.where(np.isfinite(gt), gt, np.nan)))
    options = PatchMatchOptions()
    photometric, _, normals = patchmatch(gray[ref.name], ref.K, sources, depth_range, options)
    geometric, confidence, _ = patchmatch_geometric(gray[ref.name], ref.K, sources, depth_range, options, photometric,
                                                    normals, source_depths)
    assert (confidence[np.isfinite(geometric)] >= options.min_ncc).all()

    def shares(depth):
        with np.errstate(invalid="ignore"):
            close = np.abs(depth - gt) < 0.01 * gt
        has = np.isfinite(depth) & np.isfinite(gt)
        return (close & has).sum() / np.isfinite(gt).sum(), (has & ~close).sum() / has.sum()

    (good_p, wrong_p), (good_g, wrong_g) = shares(photometric), shares(geometric)
    assert good_g >= good_p - 0.005, (good_p, good_g)
    assert wrong_g < 0.8 * wrong_p, (wrong_p, wrong_g)


@pytest.fixture(scope="module")
def dense_run(synthetic_scene, tmp_path_factory):
    """The whole pipeline on 8 views of the synthetic object (our own SfM poses)."""
    scene = synthetic_scene("object", 8)
    ws = run_recon(scene / "images", tmp_path_factory.mktemp("dense") / "ws", until="texture",
                   overrides=["dense.max_image_size=640"])
    return scene, ws


def _score(ws, scene, cloud_path, capsys) -> dict:
    extent = json.loads((scene / "scene.json").read_text())["extent_m"]
    assert main(["eval", "cloud", str(cloud_path), "--gt", str(scene / "gt" / "points.ply"), "--align", "icp",
                 "--cameras", str(ws.root), "--gt-cameras", str(scene / "gt" / "sparse"),
                 "--tolerances", f"{0.005 * extent}", "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_fused_cloud_and_mesh_against_the_ground_truth(dense_run, tmp_path, capsys):
    import trimesh

    scene, ws = dense_run
    summary = json.loads((ws.root / "summary.json").read_text())["stages"]
    assert summary["dense"]["counts"]["depth_maps"] == 8
    fused = _score(ws, scene, ws.root / "dense" / "fused.ply", capsys)
    assert fused["f1"][0] >= 0.8, fused
    mesh = trimesh.load(ws.root / "mesh" / "mesh.ply", force="mesh")
    samples, _ = trimesh.sample.sample_surface(mesh, 300_000, seed=0)
    write_ply(tmp_path / "mesh_points.ply", PointCloud(np.asarray(samples)))
    meshed = _score(ws, scene, tmp_path / "mesh_points.ply", capsys)
    assert meshed["f1"][0] >= 0.75, meshed
    cloud = read_point_cloud(ws.root / "dense" / "fused.ply")
    assert cloud.colors is not None and "views" in open(ws.root / "dense" / "fused.ply", "rb").read(400).decode("latin1")


def test_tsdf_mesh_against_the_ground_truth(dense_run, tmp_path, capsys):
    """``mesh.method = tsdf``: the depth maps integrated in a TSDF (Open3D), its surface scored like the
    Poisson mesh (measured: F1 0.92, accuracy 0.95, completeness 0.89 at 0.5 % of the extent). Run on
    a copy of the workspace: only the mesh stage runs again."""
    import shutil

    import trimesh

    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    scene, ws = dense_run
    shutil.copytree(ws.root, tmp_path / "ws")
    options = load_options("default", ["dense.max_image_size=640", "mesh.method=tsdf"])
    summary = run_pipeline(Context(Workspace(tmp_path / "ws"), options, logging.getLogger("test"), quiet=True),
                           until="mesh")
    assert summary["stages"]["dense"]["status"] == "cached" and summary["stages"]["mesh"]["status"] == "done"
    mesh = trimesh.load(tmp_path / "ws" / "mesh" / "mesh.ply", force="mesh")
    assert len(mesh.faces) > 10_000 and np.ptp(np.asarray(mesh.visual.vertex_colors)[:, :3]) > 50
    samples, _ = trimesh.sample.sample_surface(mesh, 300_000, seed=0)
    write_ply(tmp_path / "tsdf_points.ply", PointCloud(np.asarray(samples)))
    scored = _score(Workspace(tmp_path / "ws"), scene, tmp_path / "tsdf_points.ply", capsys)
    assert scored["f1"][0] >= 0.85, scored


def test_geometric_pass_in_the_pipeline_writes_the_maps_fusion_takes(dense_run, tmp_path):
    """``dense.method = patchmatch`` with ``dense.geometric_iterations``: every view gets a photometric and
    then a geometric map (COLMAP's names), fusion reads the geometric ones, and a rerun with the maps on
    disk recomputes nothing. Run on a copy of the workspace, at 240 px."""
    import shutil

    from recon.config import load_options
    from recon.pipeline import Context, run_pipeline
    from recon.stages import dense
    from recon.stages.dense import load_depth_views
    from recon.workspace import Workspace

    _, ws = dense_run
    shutil.copytree(ws.root, tmp_path / "ws")
    copy = Workspace(tmp_path / "ws")
    options = load_options("default", ["dense.max_image_size=240", "dense.method=patchmatch",
                                       "dense.geometric_iterations=1"])
    summary = run_pipeline(Context(copy, options, logging.getLogger("test"), quiet=True), until="fusion")
    counts = summary["stages"]["dense"]["counts"]
    assert counts["computed_by"] == {"patchmatch": counts["views"], "patchmatch-geometric": counts["views"]}
    names, views, _ = load_depth_views(copy)
    for name, view in zip(names, views):
        assert copy.map_kind(name) == "geometric" and copy.depth_map_path(name).name == f"{name}.geometric.bin"
        stored = read_colmap_array(copy.depth_map_path(name))
        assert np.array_equal(np.where(stored > 0, stored, np.inf), view.depth) and view.normals is not None
        assert copy.depth_map_path(name, "photometric").exists() and copy.confidence_path(name).exists()
    stamps = {p: p.stat().st_mtime_ns for p in (copy.dense_dir / "stereo").rglob("*.bin")}
    dense.run(Context(copy, options, logging.getLogger("test"), quiet=True))
    assert {p: p.stat().st_mtime_ns for p in (copy.dense_dir / "stereo").rglob("*.bin")} == stamps


def test_exports_load(dense_run):
    import trimesh

    _, ws = dense_run
    for suffix in ("glb", "obj", "ply"):
        mesh = trimesh.load(ws.root / "mesh" / f"mesh.{suffix}", force="mesh")
        assert len(mesh.faces) > 1000



def test_closed_mesh_is_watertight_and_follows_the_surface(dense_run):
    import open3d as o3d
    import trimesh
    from scipy.spatial import cKDTree

    scene, ws = dense_run
    closed = trimesh.load(ws.root / "mesh" / "mesh_closed.ply", force="mesh")
    assert closed.is_watertight and closed.is_winding_consistent and closed.volume > 0
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(closed.vertices),
                                       o3d.utility.Vector3iVector(closed.faces))
    assert legacy.is_edge_manifold() and legacy.is_vertex_manifold()
    summary = json.loads((ws.root / "summary.json").read_text())["stages"]["mesh"]["counts"]
    assert summary["closed_mesh_watertight"]
    # where the trimmed mesh is (the surface the cloud supports), the closed one is within ~1 voxel
    trimmed = trimesh.load(ws.root / "mesh" / "mesh.ply", force="mesh")
    extent = float(np.max(np.ptp(closed.vertices, axis=0)))
    distance = cKDTree(closed.vertices).query(trimmed.vertices)[0]
    assert np.median(distance) < 2 * extent / 320, (np.median(distance), extent)


def test_recon_export_formats(dense_run, tmp_path, capsys):
    import pycolmap
    import trimesh

    _, ws = dense_run
    for fmt in ("colmap", "colmap-dense", "ply", "glb", "obj", "nerfstudio"):
        assert main(["export", str(ws.root), "--format", fmt, "-o", str(tmp_path / fmt)]) == 0
    ours = pycolmap.Reconstruction(str(ws.root / "sparse" / "0"))
    exported = pycolmap.Reconstruction(str(tmp_path / "colmap" / "sparse" / "0"))
    assert exported.num_reg_images() == ours.num_reg_images() and exported.num_points3D() == ours.num_points3D()
    for image in exported.images.values():  # the images beside it, at the size of their camera
        size = cv2.imread(str(tmp_path / "colmap" / "images" / image.name)).shape[:2]
        assert size == (exported.cameras[image.camera_id].height, exported.cameras[image.camera_id].width)
    # colmap-dense: COLMAP's undistorted workspace, PINHOLE cameras, every image, cropped (no black border)
    dense = pycolmap.Reconstruction(str(tmp_path / "colmap-dense" / "sparse"))
    assert dense.num_reg_images() == ours.num_reg_images()
    assert {cam.model.name for cam in dense.cameras.values()} == {"PINHOLE"}
    assert (tmp_path / "colmap-dense" / "stereo" / "patch-match.cfg").exists()
    for image in dense.images.values():
        picture = cv2.imread(str(tmp_path / "colmap-dense" / "images" / image.name))
        assert picture.shape[:2] == (dense.cameras[image.camera_id].height, dense.cameras[image.camera_id].width)
        border = np.concatenate([picture[0], picture[-1], picture[:, 0], picture[:, -1]])
        assert np.mean(border.max(axis=1) == 0) < 0.01, image.name
    assert len(read_point_cloud(tmp_path / "ply" / "fused.ply").points) == len(
        read_point_cloud(ws.root / "dense" / "fused.ply").points)
    for fmt in ("glb", "obj"):
        assert len(trimesh.load(tmp_path / fmt / f"mesh.{fmt}", force="mesh").faces) > 1000
    # nerfstudio: OpenGL camera-to-world — the centre, and −z looking along the camera's +z
    record = json.loads((tmp_path / "nerfstudio" / "transforms.json").read_text())
    assert len(record["frames"]) == ours.num_reg_images()
    assert len(read_point_cloud(tmp_path / "nerfstudio" / record["ply_file_path"])) == ours.num_points3D()
    by_name = {im.name.rsplit(".", 1)[0]: im for im in ours.images.values()}
    for frame in record["frames"]:
        image = by_name[frame["file_path"][len("images/"):-len(".png")]]
        c2w = np.array(frame["transform_matrix"])
        pose = image.cam_from_world()
        R, t = pose.rotation.matrix(), np.asarray(pose.translation)
        np.testing.assert_allclose(c2w[:3, 3], -R.T @ t, atol=1e-9)
        np.testing.assert_allclose(-c2w[:3, 2], R.T @ [0, 0, 1], atol=1e-9)
        np.testing.assert_allclose(c2w[:3, 1], R.T @ [0, -1, 0], atol=1e-9)
        png = cv2.imread(str(tmp_path / "nerfstudio" / frame["file_path"]))
        assert png.shape[:2] == (frame["h"], frame["w"])
        camera = ours.cameras[image.camera_id]
        assert frame["fl_x"] == pytest.approx(camera.focal_length_x)
        assert ours.images[frame["colmap_im_id"]].name == image.name


def test_nerfstudio_export_as_its_dataparser_reads_it(dense_run, tmp_path, capsys):
    """transforms.json read the way nerfstudio's ``nerfstudio-data`` parser reads it, field by field: the
    camera model is one it knows, every frame has a 4×4 rigid ``transform_matrix`` and per-frame intrinsics;
    for downscale factor N it opens ``images_N/NAME`` and ``depths_N/NAME`` and expects ``int(h / N)`` ×
    ``int(w / N)`` pixels; depths (cv2 ``IMREAD_ANYDEPTH`` × ``depth_unit_scale_factor`` 1e-3) are z along
    the camera's axis. Checked against the sparse points: projected with the frame's OpenGL camera, they
    land on a pixel whose stored depth is their own (the depth maps come from the dense stage, not from
    these points); ``ply_file_path`` holds them in the frames' world."""
    import pycolmap

    _, ws = dense_run
    out = tmp_path / "ns"
    assert main(["export", str(ws.root), "--format", "nerfstudio", "-o", str(out), "--max-size", "400"]) == 0
    capsys.readouterr()
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")  # nerfstudio's CAMERA_MODEL_TO_TYPE
    assert all(meta[k] == 0.0 for k in ("k1", "k2", "p1", "p2"))
    rec = pycolmap.Reconstruction(str(ws.root / "sparse" / "0"))
    sparse = read_point_cloud(out / meta["ply_file_path"]).points
    assert np.allclose(np.sort(sparse, axis=0), np.sort([p.xyz for p in rec.points3D.values()], axis=0), atol=1e-5)
    errors, known = [], 0
    for frame in meta["frames"]:
        c2w = np.array(frame["transform_matrix"], float)
        assert c2w.shape == (4, 4) and np.allclose(c2w[3], [0, 0, 0, 1])
        assert np.allclose(c2w[:3, :3].T @ c2w[:3, :3], np.eye(3), atol=1e-9) and np.linalg.det(c2w[:3, :3]) > 0
        assert max(frame["w"], frame["h"]) <= 400 and isinstance(frame["w"], int) and isinstance(frame["h"], int)
        for n in (1, 2, 4, 8):
            image = out / (frame["file_path"] if n == 1 else f"images_{n}/{Path(frame['file_path']).name}")
            depth = out / (frame["depth_file_path"] if n == 1 else f"depths_{n}/{Path(frame['depth_file_path']).name}")
            shape = (int(frame["h"] / n), int(frame["w"] / n))
            assert cv2.imread(str(image)).shape[:2] == shape, image
            assert cv2.imread(str(depth), cv2.IMREAD_ANYDEPTH).shape == shape, depth
        stored = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_ANYDEPTH).astype(np.float64) * 1e-3
        image = rec.images[frame["colmap_im_id"]]
        X = np.array([rec.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()])
        camera = (X - c2w[:3, 3]) @ c2w[:3, :3]  # OpenGL camera axes: x right, y up, looking along −z
        z = -camera[:, 2]
        u = frame["fl_x"] * camera[:, 0] / z + frame["cx"]
        v = frame["fl_y"] * -camera[:, 1] / z + frame["cy"]
        inside = (u >= 0) & (u < frame["w"]) & (v >= 0) & (v < frame["h"]) & (z > 0)
        assert inside.mean() > 0.95
        d = stored[v[inside].astype(int), u[inside].astype(int)]
        known += int((d > 0).sum())
        errors.append(np.abs(d[d > 0] - z[inside][d > 0]) / z[inside][d > 0])
    errors = np.concatenate(errors)
    assert known > 500 and np.median(errors) < 0.01 and np.mean(errors < 0.03) > 0.8, (known, np.median(errors))


def test_report_renders_fill_their_panels_and_the_3d_view_holds_the_textured_mesh(dense_run):
    """The report's renders are framed on the object: the mesh and the fused cloud cover at least a third
    of every panel's pixels; the 3D view carries the textured mesh (its atlas and 16-bit chunks)."""
    from recon.report import build_report
    from tests.conftest import drawn_share, report_pictures

    _, ws = dense_run
    page = build_report(ws).read_text()
    for alt in ("mesh render", "fused cloud render"):
        panels = report_pictures(page, alt)
        assert len(panels) == 2
        for rgb in panels:
            assert drawn_share(rgb)[0] >= 1 / 3, (alt, drawn_share(rgb))
    assert 'class="viewer-atlas"' in page and "data-mesh-chunks=" in page


def test_dense_resumes_per_view(dense_run, tmp_path):
    """A depth map already on disk is not recomputed (a killed dense stage resumes per view)."""
    from recon.config import load_options
    from recon.pipeline import Context
    from recon.stages import dense

    _, ws = dense_run
    maps = sorted((ws.root / "dense" / "stereo" / "depth_maps").glob("*.bin"))
    stamps = {p: p.stat().st_mtime_ns for p in maps}
    options = load_options("default", ["dense.max_image_size=640"])
    options.workers = 1
    dense.run(Context(ws, options, logging.getLogger("test"), quiet=True))
    assert {p: p.stat().st_mtime_ns for p in maps} == stamps


def test_glb_and_obj_are_y_up_with_normals_and_the_fused_cloud_has_no_zero_normal(dense_run):
    """The scene is z up, on a textured ground: the files' +Y is the ground's normal, and, taken into the
    scene's frame (the Sim(3) of our cameras onto the true ones), within 1 degree of +z (the cameras' up
    alone: within 10); the GLB holds mesh.ply moved by mesh/transform.json, with normals."""
    import struct

    from recon.eval.poses import align_centres, read_colmap_poses, read_gt_poses

    scene, ws = dense_run
    record = json.loads((ws.root / "mesh" / "transform.json").read_text())
    T = np.array(record["T"])
    assert record["up"] == "auto" and record["up_from"] == "ground plane"
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    _, R, _ = align_centres(read_colmap_poses(ws.root / "sparse" / "0"), read_gt_poses(scene / "gt" / "sparse"))
    up_in_scene = R @ (T[:3, :3].T @ [0.0, 1.0, 0.0])
    assert np.degrees(np.arccos(np.clip(up_in_scene[2], -1, 1))) < 1  # measured 0.04
    source = read_mesh(ws.root / "mesh" / "mesh.ply")
    glb = read_mesh(ws.root / "mesh" / "mesh.glb")
    assert np.allclose(np.asarray(glb.vertices), source.vertices @ T[:3, :3].T + T[:3, 3], atol=1e-4)
    data = (ws.root / "mesh" / "mesh.glb").read_bytes()
    gltf = json.loads(data[20:20 + struct.unpack("<I", data[12:16])[0]])
    assert {"POSITION", "NORMAL", "COLOR_0"} <= set(gltf["meshes"][0]["primitives"][0]["attributes"])
    obj = (ws.root / "mesh" / "mesh.obj").read_text()
    assert "\nvn " in obj and all(len(line.split()) == 4 for line in obj.splitlines() if line.startswith("v "))
    import open3d as o3d

    fused = o3d.io.read_point_cloud(str(ws.root / "dense" / "fused.ply"))
    assert np.linalg.norm(np.asarray(fused.normals), axis=1).min() > 0.99
    assert b"property ushort views" in (ws.root / "dense" / "fused.ply").read_bytes()[:400]


def test_the_textured_mesh_looks_like_the_photographs(dense_run):
    """textured.glb and textured.obj (read back by trimesh), rendered from our cameras, match the
    undistorted photographs better than the full-resolution vertex-coloured mesh does (measured: 29.4
    against 26.5 dB, SSIM 0.93 against 0.82), with 200 000 faces against 290 000."""
    import trimesh

    from recon.mesh.render import psnr, render

    _, ws = dense_run
    counts = json.loads((ws.root / "summary.json").read_text())["stages"]["texture"]["counts"]
    assert counts["faces"] <= 200_000 < counts["decimated_from"] and counts["untextured_faces"] < 0.01 * counts["faces"]
    T = np.array(json.loads((ws.root / "mesh" / "transform.json").read_text())["T"])
    full = read_mesh(ws.root / "mesh" / "mesh.ply")
    views = json.loads((ws.root / "dense" / "views.json").read_text())
    for path in ("textured.glb", "textured.obj"):
        mesh = trimesh.load(ws.root / "mesh" / path, force="mesh")
        material = mesh.visual.material
        atlas = np.asarray(material.baseColorTexture if path.endswith(".glb") else material.image)[..., :3]
        for v in views[::3]:
            K, R, t = np.array(v["K"]), np.array(v["R"]), np.array(v["t"])
            photo = cv2.imread(str(ws.root / "dense" / "images" / f"{v['name'].rsplit('.', 1)[0]}.png"))[..., ::-1]
            h, w = photo.shape[:2]
            R_file = R @ T[:3, :3].T
            ours, hit = render(mesh.vertices, mesh.faces, K, R_file, t - R_file @ T[:3, 3], w, h, uv=mesh.visual.uv,
                               texture=atlas)
            coloured, hit_c = render(full.vertices, full.faces, K, R, t, w, h,
                                     vertex_colors=np.asarray(full.visual.vertex_colors))
            both = hit & hit_c
            assert both.mean() > 0.4 and ours[both].std(axis=0).min() > 20
            assert psnr(ours, photo, both) > psnr(coloured, photo, both) + 1.5, (path, v["name"])


def test_glb_passes_the_khronos_validator(dense_run, tmp_path_factory):
    """`gltf-validator` (npm) reports no error on our GLB; skipped where node/npm or the package is unavailable."""
    import shutil
    import subprocess
    from pathlib import Path

    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node and npm are needed for the Khronos glTF validator")
    prefix = tmp_path_factory.mktemp("gltf_validator")
    install = subprocess.run([npm, "install", "--prefix", str(prefix), "gltf-validator"], capture_output=True,
                             text=True, timeout=300)
    if install.returncode != 0:
        pytest.skip(f"npm could not install gltf-validator: {install.stderr.strip()[-200:]}")
    script = prefix / "validate.js"
    shutil.copy(Path(__file__).with_name("gltf_validate.js"), script)
    _, ws = dense_run
    for name in ("mesh.glb", "textured.glb"):
        result = subprocess.run([node, str(script), str(ws.root / "mesh" / name)], capture_output=True, text=True,
                                timeout=300, cwd=prefix)
        report = json.loads(result.stdout)
        assert result.returncode == 0 and report["errors"] == 0 and report["warnings"] == 0, (name, report)


def test_scene_planes_find_a_noisy_ground_and_no_copy_of_a_plane():
    """Like the building's true-camera sparse model: a façade with most points, a side wall, and a
    ground with 6 % of the points triangulated poorly in height (σ 4 cm: about half within the band)."""
    from recon.geometry.planes import scene_planes

    rng = np.random.default_rng(0)
    u = lambda n, lo, hi: rng.uniform(lo, hi, n)  # noqa: E731
    facade = np.c_[u(2600, -2.5, 2.5), -1 + rng.normal(0, 0.01, 2600), u(2600, 0, 3)]
    side = np.c_[2.5 + rng.normal(0, 0.01, 220), u(220, -1, 1), u(220, 0, 3)]
    ground = np.c_[u(200, -4, 3), u(200, -5, 0.8), np.abs(rng.normal(0, 0.04, 200))]
    clutter = np.c_[u(300, -4, 3), u(300, -5, 1), u(300, 0, 4)]
    X = np.concatenate([facade, side, ground, clutter])
    planes = scene_planes(X)
    normals = np.array([n for n, _ in planes])
    assert any(abs(n[2]) > 0.99 for n in normals), planes  # the ground
    assert any(abs(n[1]) > 0.99 for n in normals) and any(abs(n[0]) > 0.99 for n in normals), planes
    cos = np.abs(normals @ normals.T)[np.triu_indices(len(normals), 1)]
    assert np.all(cos < np.cos(np.radians(10))), planes


def test_a_grazing_ground_is_swept_by_its_own_plane_family(synthetic_scene):
    """The building's ground, seen at 88° from the optical axis: fronto-parallel windows warp too
    much across views (measured 82–85 % of its pixels within 1 %); the plane family found from the
    scene's points (the ground) brings it to 95–97 %."""
    from recon.geometry.planes import scene_planes
    from recon.mvs.planesweep import PlaneSweepOptions, plane_sweep
    from recon.mvs.views import DenseView, slanted_planes
    from recon.synthetic.scenes import load_views

    scene = synthetic_scene("building", 5)
    views = load_views(scene)
    gray = {v.name: cv2.imread(str(scene / "images" / v.name), cv2.IMREAD_GRAYSCALE).astype(np.float32) for v in views}
    ref = views[2]
    sources = []
    for s in (0, 1, 3, 4):
        R_rel = views[s].R @ ref.R.T
        sources.append((gray[views[s].name], views[s].K, R_rel, views[s].t - R_rel @ ref.t))
    gt = read_pfm(scene / "gt" / "depth" / (ref.name[:-4] + ".pfm"))
    finite = gt[np.isfinite(gt)]
    # the scene's points seen by the reference stand in for the sparse points
    X = read_point_cloud(scene / "gt" / "points.ply").points
    X = X[np.random.default_rng(0).choice(len(X), 3000, replace=False)]
    z = (X @ ref.R.T + ref.t)[:, 2]
    points = {i: x for i, x in enumerate(X) if z[i] > 0}
    view = DenseView(ref.name, ref.K, ref.R, ref.t, gt.shape[1], gt.shape[0], np.array(sorted(points)))
    planes = scene_planes(np.stack(list(points.values())))
    families = slanted_planes(view, planes, points)
    assert families, planes
    normal = families[0][0]
    assert abs(normal @ (ref.R @ np.array([0, 0, 1.0]))) > 0.99  # the ground: world z
    h, w = gt.shape
    rows, cols = np.mgrid[0:h, 0:w]
    rays = np.stack([(cols + 0.5 - ref.K[0, 2]) / ref.K[0, 0], (rows + 0.5 - ref.K[1, 2]) / ref.K[1, 1],
                     np.ones((h, w))], -1)
    up = ref.R @ np.array([0, 0, 1.0])  # world z in the camera frame: z_world = upᵀ (X_cam − t)
    with np.errstate(invalid="ignore"):
        ground = np.isfinite(gt) & (np.abs((rays * gt[..., None]) @ up - up @ ref.t) < 0.01 * gt)
    shares = []
    for slanted in ([], families[:1]):
        depth, _ = plane_sweep(gray[ref.name], ref.K, sources, (0.8 * finite.min(), 1.2 * finite.max()),
                               PlaneSweepOptions(), slanted)
        with np.errstate(invalid="ignore"):
            shares.append(float((ground & (np.abs(depth - gt) < 0.01 * gt)).sum() / ground.sum()))
    assert shares[1] >= 0.9 and shares[1] >= shares[0] + 0.05, shares
