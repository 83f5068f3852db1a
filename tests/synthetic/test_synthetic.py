"""Synthetic scenes: the rendered images, depths and cameras agree with each other exactly."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from recon.io.maps import read_pfm
from recon.synthetic.scenes import load_views
from tests.conftest import run_recon


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Colours at COLMAP pixel coordinates (pixel centres at integer + 0.5), one row per point."""
    x, y = u - 0.5, v - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
            + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])


def test_scene_files_and_cameras(synthetic_scene):
    scene = synthetic_scene("object", 8)
    info = json.loads((scene / "scene.json").read_text())
    views = load_views(scene)
    assert [v.name for v in views] == info["views"] and len(views) == 8
    for a, b in zip(views, views[1:]):  # neighbouring views at most 15° apart
        cos = np.clip((np.trace(a.R @ b.R.T) - 1) / 2, -1, 1)
        assert np.degrees(np.arccos(cos)) <= 15.5
    depth = read_pfm(scene / "gt" / "depth" / "view_00.pfm")
    assert depth.shape == (info["height"], info["width"])
    assert np.isfinite(depth).mean() > 0.5 and np.isinf(depth).any()  # the object and the sky


def test_gt_depth_warps_one_view_onto_the_next(synthetic_scene):
    scene = synthetic_scene("object", 8)
    a, b = load_views(scene)[:2]
    img_a = cv2.imread(str(scene / "images" / a.name)).astype(np.float32)
    img_b = cv2.imread(str(scene / "images" / b.name)).astype(np.float32)
    depth_a = read_pfm(scene / "gt" / "depth" / "view_00.pfm")
    depth_b = read_pfm(scene / "gt" / "depth" / "view_01.pfm")
    v, u = np.nonzero(np.isfinite(depth_a))
    z = depth_a[v, u].astype(float)
    rays = np.linalg.inv(a.K) @ np.stack([u + 0.5, v + 0.5, np.ones_like(z)])
    X = a.R.T @ (rays * z - a.t[:, None])                          # world points seen by A
    Xb = b.R @ X + b.t[:, None]
    uv = (b.K @ Xb)[:2] / Xb[2]
    inside = (uv[0] > 1) & (uv[0] < b.width - 1) & (uv[1] > 1) & (uv[1] < b.height - 1)
    ub, vb, zb = uv[0][inside], uv[1][inside], Xb[2][inside]
    depth_at_b = depth_b[vb.astype(int), ub.astype(int)]
    visible = np.abs(depth_at_b - zb) < 0.01 * zb                    # not occluded in B
    assert visible.mean() > 0.7
    colour_b = _bilinear(img_b, ub[visible], vb[visible])
    colour_a = img_a[v[inside][visible], u[inside][visible]]
    error = np.abs(colour_b - colour_a).mean(axis=1)
    assert np.median(error) < 6, np.median(error)                     # grey levels of 255
    # ... whereas a wrong depth (10 % too far) does not warp consistently.
    Xw = a.R.T @ (rays * z * 1.1 - a.t[:, None])
    Xbw = b.R @ Xw + b.t[:, None]
    uvw = (b.K @ Xbw)[:2] / Xbw[2]
    keep = inside & (uvw[0] > 1) & (uvw[0] < b.width - 1) & (uvw[1] > 1) & (uvw[1] < b.height - 1)
    wrong = np.abs(_bilinear(img_b, uvw[0][keep], uvw[1][keep]) - img_a[v[keep], u[keep]])
    assert np.median(wrong.mean(axis=1)) > 3 * np.median(error)


def test_colmap_triangulation_with_gt_poses_lies_on_the_mesh(synthetic_scene, tmp_path):
    import open3d as o3d
    import pycolmap

    from recon.io.database import Database

    scene = synthetic_scene("object", 8)
    ws = run_recon(scene / "images", tmp_path / "ws", until="geometry")
    views = {v.name: v for v in load_views(scene)}
    with Database(ws.database_path, readonly=True) as db:
        ids = {im.name: (im.image_id, im.camera_id) for im in db.images()}
    # The database's camera model (SIMPLE_RADIAL) with the true intrinsics (fx = fy, no distortion).
    rec = pycolmap.Reconstruction()
    for name, view in sorted(views.items()):
        image_id, camera_id = ids[name]
        if camera_id not in rec.cameras:
            K = view.K
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model="SIMPLE_RADIAL", width=view.width, height=view.height,
                params=[K[0, 0], K[0, 2], K[1, 2], 0.0], camera_id=camera_id))
        image = pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))
    out = pycolmap.triangulate_points(rec, ws.database_path, scene / "images", tmp_path / "tri")
    points = np.array([p.xyz for p in out.points3D.values()])
    assert len(points) > 2000
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(scene / "gt" / "mesh.ply")))
    ray_scene = o3d.t.geometry.RaycastingScene()
    ray_scene.add_triangles(mesh)
    distance = ray_scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    extent = json.loads((scene / "scene.json").read_text())["extent_m"]
    assert np.median(distance) < 1e-3 * extent
    assert np.mean(distance < 5e-3 * extent) > 0.95


def test_recon_synth_writes_the_texture_scene_with_its_hard_surfaces(tmp_path):
    """``recon synth``: N views spread along the path, the seed recorded; the texture scene has a block of
    one colour (no texture to match) beside a wall whose bricks repeat every 0.2 m."""
    import subprocess
    import sys

    from recon.synthetic.scenes import REPEATED_WALL, TEXTURELESS_BLOCK, scene_albedo

    out = tmp_path / "scene"
    result = subprocess.run([sys.executable, "-m", "recon", "synth", str(out), "--scene", "texture", "--views", "4",
                             "--size", "96x72", "--seed", "3"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    info = json.loads((out / "scene.json").read_text())
    assert info["seed"] == 3 and info["views"] == [f"view_{i:02d}.png" for i in range(4)]
    assert cv2.imread(str(out / "images" / "view_03.png")).shape == (72, 96, 3)
    views = load_views(out)  # a quarter turn apart: the ring spread over 4 views
    cos = np.clip((np.trace(views[0].R @ views[1].R.T) - 1) / 2, -1, 1)
    assert abs(np.degrees(np.arccos(cos)) - 90) < 10
    (bx, by, bz), (cx, cy, cz) = TEXTURELESS_BLOCK
    rng = np.random.default_rng(0)
    top = np.c_[rng.uniform(cx - bx / 2, cx + bx / 2, 50), rng.uniform(cy - by / 2, cy + by / 2, 50), np.full(50, bz)]
    assert np.ptp(scene_albedo("texture", top), axis=0).max() == 0  # one colour
    (wx, wy, wz), (ux, uy, uz) = REPEATED_WALL
    face = np.c_[np.full(50, ux - wx / 2), rng.uniform(-0.5, 0.3, 50), rng.uniform(0.05, 0.7, 50)]
    shifted = face + [0, 0.2, 0.2]  # one brick along and two rows up: the same pattern
    np.testing.assert_array_equal(scene_albedo("texture", face), scene_albedo("texture", shifted))
    bad = subprocess.run([sys.executable, "-m", "recon", "synth", str(tmp_path / "x"), "--size", "big"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--size 'big'" in bad.stderr


def test_rings_cameras_lie_on_three_elevations_looking_at_the_object():
    from recon.synthetic.scenes import RING_ELEVATIONS_DEG, cameras

    views = cameras("rings", views=30)
    target = np.array([0.0, 0.0, 0.4])
    elevations = []
    for v in views:
        offset = v.center - target
        elevations.append(np.degrees(np.arcsin(offset[2] / np.linalg.norm(offset))))
        assert np.linalg.norm(offset) == pytest.approx(2.8)
        # the optical axis (third row of R) points at the target
        assert v.R[2] @ (-offset / np.linalg.norm(offset)) == pytest.approx(1.0)
    assert sorted({round(e, 6) for e in elevations}) == pytest.approx(list(RING_ELEVATIONS_DEG))
    assert [round(e) for e in elevations[:3]] == [12, 30, 52] and len({v.name for v in views}) == 30


def test_street_cameras_walk_down_the_street_looking_left_and_right_in_turn():
    from recon.synthetic.scenes import build_mesh, cameras

    views = cameras("street")
    assert len(views) == 20
    centres = np.array([v.center for v in views])
    assert np.all(np.diff(centres[:, 0]) > 0) and np.allclose(centres[:, 2], 1.7)
    for i, v in enumerate(views):
        axis = v.R[2]  # the optical axis in the world
        yaw = np.degrees(np.arctan2(axis[1], axis[0]))
        assert yaw == pytest.approx(30.0 if i % 2 == 0 else -30.0)
        assert axis[2] < 0  # slightly down, at the ground ahead
    mesh = build_mesh("street")
    lo, hi = mesh.get_min_bound(), mesh.get_max_bound()
    assert hi[0] - lo[0] == pytest.approx(40.0) and hi[2] == pytest.approx(10.0)  # the ground, the tower's top


def test_aerial_survey_flies_a_serpentine_grid_over_terrain_that_fills_every_view():
    from recon.synthetic.scenes import (
        AERIAL_ALTITUDE,
        AERIAL_SPACING,
        AERIAL_TILT_DEG,
        _ray_scene,
        build_mesh,
        cameras,
        render,
    )

    views = cameras("aerial", 64, 48, views=12)
    centres = np.array([v.center for v in views])
    assert np.allclose(centres[:, 2], AERIAL_ALTITUDE)
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.allclose(steps, AERIAL_SPACING)  # along a row, then one row up, and back
    assert centres[3, 0] == centres[4, 0] and centres[4, 1] - centres[3, 1] == pytest.approx(AERIAL_SPACING)
    for v in views:
        axis = v.R[2]  # down, and tilted forward along the row's direction of flight
        assert np.degrees(np.arccos(-axis[2])) == pytest.approx(AERIAL_TILT_DEG)
    assert views[0].R[2][0] > 0 > views[4].R[2][0]
    scene = _ray_scene(build_mesh("aerial", 12))
    for v in (views[0], views[-1]):
        rgb, depth = render(scene, v, name="aerial")
        assert np.isfinite(depth).all()  # terrain under every pixel: no sky
        assert 20 < depth.min() and depth.max() < AERIAL_ALTITUDE + 10  # roofs up to 15 m, terrain ±2.6 m
        assert rgb.std() > 20  # textured
