"""``recon view``: a pyvista window on the sparse model, fused cloud or mesh (with the cameras), or an
offscreen render of it into a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon import ReconError


def _what(ws, what: str | None) -> str:
    available = {"mesh": ws.mesh_path.exists(), "dense": ws.fused_path.exists(), "sparse": ws.model_dir(0).is_dir()}
    if what is None:
        what = next((k for k in ("mesh", "dense", "sparse") if available[k]), None)
        if what is None:
            raise ReconError(f"{ws.root}: nothing to view yet (no sparse model)")
    elif not available[what]:
        raise ReconError(f"{ws.root}: no {what} result to view")
    return what


def show(ws, what: str | None = None, screenshot: Path | None = None) -> str:
    import pycolmap
    import pyvista as pv

    from recon.io.ply import read_mesh, read_point_cloud
    from recon.report import _cameras
    from recon.report.render import frustums

    what = _what(ws, what)
    rec = pycolmap.Reconstruction(str(ws.model_dir(0)))
    p = pv.Plotter(off_screen=screenshot is not None, window_size=(1280, 960))
    p.set_background("white")
    if what == "mesh":
        mesh = read_mesh(ws.mesh_path)
        surface = pv.PolyData(np.asarray(mesh.vertices), np.c_[np.full(len(mesh.faces), 3), mesh.faces])
        surface["rgb"] = np.asarray(mesh.visual.vertex_colors)[:, :3]
        p.add_mesh(surface, scalars="rgb", rgb=True)
        extent_points = np.asarray(mesh.vertices)
    else:
        if what == "dense":
            cloud = read_point_cloud(ws.fused_path)
            pts, cols = cloud.points, cloud.colors
        else:
            pts = np.array([q.xyz for q in rec.points3D.values()])
            cols = np.array([q.color for q in rec.points3D.values()])
        poly = pv.PolyData(pts)
        poly["rgb"] = cols
        p.add_mesh(poly, scalars="rgb", rgb=True, point_size=2)
        extent_points = pts
    extent = float(np.linalg.norm(np.percentile(extent_points, 98, 0) - np.percentile(extent_points, 2, 0)))
    lines = frustums(_cameras(rec), 0.05 * extent)
    if lines is not None:
        p.add_mesh(lines, color="red")
    if screenshot is not None:
        screenshot.parent.mkdir(parents=True, exist_ok=True)
        p.screenshot(str(screenshot))
        p.close()
    else:
        p.show()
    return what
