"""A mesh seen by a pinhole camera, by ray casting (Open3D): the colour of the first surface along each
pixel's ray, from vertex colours or from a texture. For measuring meshes against photographs.

Cameras are COLMAP's: x = K (R X + t), pixel centres at +0.5. UVs follow OBJ (origin bottom left).
"""

from __future__ import annotations

import cv2
import numpy as np

from recon.mesh.texture import sample


def _first_hits(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                width: int, height: int):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pixels = np.stack([cols, rows, np.ones_like(cols)], -1).reshape(-1, 3)
    directions = pixels @ np.linalg.inv(K).T @ R  # Rᵀ K⁻¹ x, row-wise
    centre = -R.T @ t
    rays = np.concatenate([np.broadcast_to(centre, directions.shape), directions], 1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    face = hit["primitive_ids"].numpy().astype(np.int64)
    bary = hit["primitive_uvs"].numpy().astype(np.float64)
    found = face != np.iinfo(np.uint32).max
    return face, bary, found


def render(vertices: np.ndarray, faces: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, width: int,
           height: int, vertex_colors: np.ndarray | None = None, uv: np.ndarray | None = None,
           texture: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H×W×3 uint8 RGB, H×W bool: a surface was hit) of the mesh, coloured by ``vertex_colors`` (n, 3)
    or by ``texture`` (RGB) at the per-vertex ``uv`` (n, 2), interpolated with the hit's barycentrics."""
    face, bary, found = _first_hits(vertices, faces, K, R, t, width, height)
    weights = np.c_[1 - bary[:, 0] - bary[:, 1], bary]
    corners = np.asarray(faces)[np.where(found, face, 0)]  # (P, 3)
    out = np.zeros((width * height, 3), np.float64)
    if texture is not None:
        at = (np.asarray(uv, np.float64)[corners] * weights[..., None]).sum(axis=1)
        h, w = texture.shape[:2]
        out = sample(texture, at[:, 0] * w - 0.5, (1 - at[:, 1]) * h - 0.5).astype(np.float64)
    elif vertex_colors is not None:
        out = (np.asarray(vertex_colors, np.float64)[:, :3][corners] * weights[..., None]).sum(axis=1)
    image = np.where(found[:, None], np.clip(np.round(out), 0, 255), 0).astype(np.uint8)
    return image.reshape(height, width, 3), found.reshape(height, width)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB, peak 255) of two RGB images over ``mask``."""
    diff = a[mask].astype(np.float64) - b[mask].astype(np.float64)
    return float(10 * np.log10(255.0**2 / max(np.mean(diff**2), 1e-12)))


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Mean structural similarity (Wang et al. 2004: grey levels, Gaussian window σ 1.5) over ``mask``."""
    x = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float64)
    y = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float64)
    blur = lambda img: cv2.GaussianBlur(img, (11, 11), 1.5)  # noqa: E731
    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    value = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(value[mask].mean())
