"""The dense stage's driver holds what streams through it, not the views: its peak memory on 40 views
with 40 000 sparse points stays within a fixed bound."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

DRIVER_BOUND_MIB = 450  # measured: 242 MiB (imports included); the plane fit alone took 3.3 GB before its fix

_RUN_DENSE = """
import json, logging, sys
from pathlib import Path
from recon.config import load_options
from recon.executor import peak_rss_mb, reset_peak_rss
from recon.pipeline import Context
from recon.stages import dense
from recon.workspace import Workspace

options = load_options("default")
options.workers = 2
ctx = Context(Workspace(Path(sys.argv[1])), options, logging.getLogger("t"), quiet=True)
reset_peak_rss()
try:
    counts = dense.run(ctx)
finally:
    ctx.executor.close()
print(json.dumps({"counts": counts, "driver_mb": peak_rss_mb(), "workers_mb": ctx.executor.worker_peak_mb}))
"""


def _true_model(scene: Path, out: Path, n_points: int) -> None:
    """sparse/0 of the true cameras, with ``n_points`` of the scene's surface points observed by every
    view that sees them (by its true depth map)."""
    import pycolmap

    from recon.io.maps import read_pfm
    from recon.io.ply import read_point_cloud
    from recon.synthetic.scenes import load_views

    views = sorted(load_views(scene), key=lambda v: v.name)
    points = read_point_cloud(scene / "gt" / "points.ply").points[:n_points]
    rec = pycolmap.Reconstruction()
    v0 = views[0]
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=v0.width, height=v0.height, camera_id=1,
                                                    params=[v0.K[0, 0], v0.K[1, 1], v0.K[0, 2], v0.K[1, 2]]))
    tracks = [[] for _ in points]
    for image_id, view in enumerate(views, 1):
        X = points @ view.R.T + view.t
        uv = (X @ view.K.T)[:, :2] / X[:, 2:]
        inside = (X[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        depth = read_pfm(scene / "gt" / "depth" / f"{Path(view.name).stem}.pfm")
        idx = np.flatnonzero(inside)
        seen = idx[np.abs(depth[uv[idx, 1].astype(int), uv[idx, 0].astype(int)] - X[idx, 2]) < 0.01 * X[idx, 2]]
        image = pycolmap.Image(name=view.name, camera_id=1, image_id=image_id,
                               points2D=pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in uv[seen]]))
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(view.R), view.t))
        for k, p in enumerate(seen):
            tracks[p].append(pycolmap.TrackElement(image_id, k))
    for X, track in zip(points, tracks):
        if len(track) >= 2:
            rec.add_point3D(X, pycolmap.Track(track))
    out.mkdir(parents=True)
    rec.write(str(out))


def test_a_40_view_dense_run_keeps_the_driver_within_a_fixed_bound(tmp_path):
    from recon.synthetic.scenes import write_scene
    from recon.workspace import Workspace

    scene = write_scene("object", tmp_path / "scene", 200, 150, views=40)
    ws = Workspace(tmp_path / "ws")
    ws.create(scene / "images")
    _true_model(scene, ws.model_dir(0), 40_000)
    out = subprocess.run([sys.executable, "-c", _RUN_DENSE, str(ws.root)], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["counts"]["depth_maps"] == 40
    assert result["counts"]["mean_valid_fraction"] > 0.3
    assert result["driver_mb"] < DRIVER_BOUND_MIB, result
