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

    from recon.geometry import camera_up
    from recon.io.ply import read_mesh, read_point_cloud
    from recon.report import _cameras, _scene_up
    from recon.report.render import aim, frustums, object_core, outline, view_frames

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
    cameras = _cameras(rec)
    core = object_core(extent_points)
    extent = float(np.linalg.norm(np.ptp(core, axis=0))) or 1.0
    lines = frustums(cameras, 0.05 * extent)
    if lines is not None:
        p.add_mesh(lines, color="red")
    # framed on the object, the scene's up (the files', else the cameras') up on screen, from the cameras' side
    up = _scene_up(ws)
    if up is None:
        up = camera_up([R for R, *_ in cameras]) if cameras else np.array([0.0, 0.0, 1.0])
    centres = np.array([-R.T @ t for R, t, *_ in cameras]).reshape(-1, 3)
    (direction, screen_up), = view_frames(core, up, centres, [(-30, 30)])
    focal, (w_o, h_o) = outline(core, direction, screen_up)
    aim(p, focal, direction, screen_up, extent, 0.54 * max(h_o, w_o / (1280 / 960)))
    if screenshot is not None:
        screenshot.parent.mkdir(parents=True, exist_ok=True)
        p.screenshot(str(screenshot))
        p.close()
    else:
        p.show()
    return what
