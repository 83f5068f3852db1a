"""Offscreen pictures for the report and ``recon view``: pyvista (VTK, EGL on Mesa) renders of clouds,
meshes and camera frustums, and matplotlib charts, returned as PNG bytes."""

from __future__ import annotations

import io
import os

import numpy as np

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # headless: no X server


def frustums(cameras, size: float):
    """pyvista line set of camera frustums; ``cameras``: (R, t, K, width, height) cam_from_world."""
    import pyvista as pv

    points, lines = [], []
    for R, t, K, w, h in cameras:
        c = -R.T @ t
        corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float)
        rays = (np.linalg.inv(K) @ corners.T).T
        world = (rays * size) @ R + c  # Rᵀ (ray·size) + c, row-wise
        base = len(points)
        points += [c, *world]
        for i in range(4):
            lines += [2, base, base + 1 + i, 2, base + 1 + i, base + 1 + (i + 1) % 4]
    return pv.PolyData(np.array(points), lines=np.array(lines)) if points else None


def object_core(geometry: np.ndarray, keep: float = 0.9) -> np.ndarray:
    """The points of ``geometry`` (N×3) that make up the reconstructed object: those inside the box of the
    central ``keep`` share on every axis, widened by a tenth (stray and far background points drop out)."""
    g = np.asarray(geometry, float)
    lo, hi = np.percentile(g, 50 * (1 - keep), 0), np.percentile(g, 50 * (1 + keep), 0)
    pad = 0.1 * (hi - lo)
    return g[np.all((g >= lo - pad) & (g <= hi + pad), axis=1)]


def view_frames(core: np.ndarray, up: np.ndarray, centres: np.ndarray, views) -> list[tuple]:
    """For each (azimuth, elevation) in degrees, the viewing direction (from the object towards the eye)
    and the screen's up, in the scene's frame. Azimuth 0 faces the cameras' mean centre, or the first
    camera where they surround the object (a ring), so a façade is seen from its street side."""
    up = up / np.linalg.norm(up)
    centre = np.median(core, axis=0)

    def flat(v):  # the horizontal part of a vector, or of each row
        return v - np.multiply.outer(v @ up, up)

    spread = float(np.percentile(np.linalg.norm(flat(core - centre), axis=1), 90)) or 1.0
    ahead = flat(np.mean(centres, axis=0) - centre) if len(centres) else np.zeros(3)
    if np.linalg.norm(ahead) < 0.5 * spread and len(centres):
        ahead = flat(centres[0] - centre)
    if np.linalg.norm(ahead) < 1e-9:
        ahead = flat(np.eye(3)[np.argmin(np.abs(up))])
    ahead /= np.linalg.norm(ahead)
    side = np.cross(up, ahead)
    out = []
    for azimuth, elevation in views:
        a, e = np.radians(azimuth), np.radians(elevation)
        horizontal = np.cos(a) * ahead + np.sin(a) * side
        direction = np.cos(e) * horizontal + np.sin(e) * up
        screen_up = -np.sin(e) * horizontal + np.cos(e) * up
        out.append((direction, screen_up))
    return out


def render(points=None, colors=None, mesh=None, cameras=(), up=None, views=((-30, 30), (40, 15)),
           height=480, point_size=3.0) -> list[bytes]:
    """PNG renders of a cloud (N×3, uint8 colours), a trimesh mesh and camera frustums, framed on the
    object (``object_core`` of the cloud or the mesh's vertices; cameras outside the frame are cut off),
    with the scene's ``up`` (unit vector; default: ``geometry.camera_up`` of the cameras) up on screen,
    seen from ``views`` ((azimuth, elevation) degrees, see ``view_frames``) in parallel projection. Each
    panel is ``height`` px high and as wide as the object's outline needs (3:4 to 16:9)."""
    import pyvista as pv

    from recon.geometry import camera_up

    cameras = list(cameras)
    geometry = points if points is not None and len(points) else (mesh.vertices if mesh is not None else None)
    if geometry is None or not len(geometry):
        return []
    core = object_core(geometry)
    if up is None:
        up = camera_up([R for R, *_ in cameras]) if cameras else np.array([0.0, 0.0, 1.0])
    centres = np.array([-R.T @ t for R, t, *_ in cameras]).reshape(-1, 3)
    extent = float(np.linalg.norm(np.ptp(core, axis=0))) or 1.0
    if points is not None and len(points):  # stray points far outside the object only shrink the picture
        lo, hi = core.min(0), core.max(0)
        keep = np.all((points >= lo - 0.25 * (hi - lo)) & (points <= hi + 0.25 * (hi - lo)), axis=1)
        points, colors = points[keep], (None if colors is None else colors[keep])
    pictures = []
    for direction, screen_up in view_frames(core, up, centres, views):
        focal, (w_o, h_o) = outline(core, direction, screen_up)
        aspect = float(np.clip(w_o / max(h_o, 1e-12), 3 / 4, 16 / 9))
        p = pv.Plotter(off_screen=True, window_size=(int(round(height * aspect)), height))
        p.set_background("white")
        if mesh is not None:
            surface = pv.PolyData(np.asarray(mesh.vertices), np.c_[np.full(len(mesh.faces), 3), mesh.faces])
            vc = getattr(mesh.visual, "vertex_colors", None)
            if vc is not None and len(vc) == len(mesh.vertices):
                surface["rgb"] = np.asarray(vc)[:, :3]
                p.add_mesh(surface, scalars="rgb", rgb=True)
            else:
                p.add_mesh(surface, color="lightgray", smooth_shading=True)
        if points is not None and len(points):
            cloud = pv.PolyData(np.asarray(points, np.float64))
            if colors is not None:
                cloud["rgb"] = np.asarray(colors)[:, :3]
                p.add_mesh(cloud, scalars="rgb", rgb=True, point_size=point_size)
            else:
                p.add_mesh(cloud, color="black", point_size=point_size)
        lines = frustums(cameras, 0.05 * extent)
        if lines is not None:
            p.add_mesh(lines, color="red", line_width=1)
        aim(p, focal, direction, screen_up, extent, 0.54 * max(h_o, w_o / aspect))
        pictures.append(png_bytes(p.screenshot(return_img=True)))
        p.close()
    return pictures


def outline(core: np.ndarray, direction: np.ndarray, screen_up: np.ndarray) -> tuple[np.ndarray, tuple]:
    """The centre of ``core``'s outline seen along −``direction`` (a point of the scene) and the outline's
    (width, height), in scene units, of its central 99 % on each screen axis."""
    right = np.cross(screen_up, direction)
    x, y = core @ right, core @ screen_up
    (x0, x1), (y0, y1) = np.percentile(x, [0.5, 99.5]), np.percentile(y, [0.5, 99.5])
    middle = np.median(core, axis=0)
    focal = middle + ((x0 + x1) / 2 - middle @ right) * right + ((y0 + y1) / 2 - middle @ screen_up) * screen_up
    return focal, (x1 - x0, y1 - y0)


def aim(plotter, focal: np.ndarray, direction: np.ndarray, screen_up: np.ndarray, extent: float,
        half_height: float) -> None:
    """Point ``plotter``'s camera at ``focal`` from ``direction`` with ``screen_up`` up, in parallel
    projection showing ``half_height`` scene units above and below the centre."""
    plotter.enable_parallel_projection()
    plotter.camera.focal_point = focal
    plotter.camera.position = focal + 10 * extent * direction
    plotter.camera.up = screen_up
    plotter.camera.parallel_scale = half_height
    plotter.reset_camera_clipping_range()


def png_bytes(rgb: np.ndarray) -> bytes:
    """An RGB uint8 image as PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def figure_png(draw, size=(6.4, 3.2)) -> bytes:
    """Run ``draw(ax)`` on a matplotlib figure (Agg) and return the PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size, dpi=100)
    try:
        draw(ax)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    return buf.getvalue()
