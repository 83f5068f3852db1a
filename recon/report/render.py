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


def render(points=None, colors=None, mesh=None, cameras=(), views=((1, -1, 0.8), (-1, -0.3, 1.5)),
           size=(640, 480)) -> list[bytes]:
    """PNG renders of a cloud (N×3, uint8 colours), a trimesh mesh and frustums from ``views``
    (directions from which the scene is seen, in the scene's frame)."""
    import pyvista as pv

    pictures = []
    extent = 1.0
    geometry = points if points is not None and len(points) else (mesh.vertices if mesh is not None else None)
    if geometry is not None and len(geometry):
        lo, hi = np.percentile(geometry, 2, 0), np.percentile(geometry, 98, 0)
        extent = float(np.linalg.norm(hi - lo)) or 1.0
        if points is not None and len(points):  # frame the bulk of the cloud, not its stray points
            keep = np.all((points >= lo - 0.25 * (hi - lo)) & (points <= hi + 0.25 * (hi - lo)), axis=1)
            points = points[keep]
            colors = None if colors is None else colors[keep]
    for direction in views:
        p = pv.Plotter(off_screen=True, window_size=size)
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
                p.add_mesh(cloud, scalars="rgb", rgb=True, point_size=2)
            else:
                p.add_mesh(cloud, color="black", point_size=2)
        lines = frustums(list(cameras), 0.05 * extent)
        if lines is not None:
            p.add_mesh(lines, color="red", line_width=1)
        p.view_vector(direction)
        p.reset_camera()
        pictures.append(png_bytes(p.screenshot(return_img=True)))
        p.close()
    return pictures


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


def colour_map(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """TURBO-coloured RGB uint8 image of a map; black where not finite."""
    import cv2

    finite = np.isfinite(values)
    scaled = np.clip((np.where(finite, values, lo) - lo) / max(hi - lo, 1e-12) * 255, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)[..., ::-1].copy()
    rgb[~finite] = 0
    return rgb
