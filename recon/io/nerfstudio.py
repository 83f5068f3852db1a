"""nerfstudio's ``transforms.json`` (its "nerfstudio-data" format) from undistorted PINHOLE views.

nerfstudio wants camera-to-world matrices in OpenGL's camera axes (x right, y up, z backwards);
ours are COLMAP's ``cam_from_world`` with OpenCV's axes (x right, y down, z forwards), so
c2w = [Rᵀ | −Rᵀt] with its y and z columns negated. The world frame is the sparse model's, unchanged
(``applied_transform`` is the identity). Intrinsics are per frame, in pixels, with pixel centres at
+0.5 like COLMAP's (nerfstudio's convention too); the images are already undistorted (distortion 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.io.atomic import write_json

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])


def camera_to_world_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 camera-to-world, OpenGL camera axes, of a ``cam_from_world`` pose (R, t)."""
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ OPENCV_TO_OPENGL
    c2w[:3, 3] = -R.T @ t
    return c2w


def write_transforms(path: Path, frames: list[dict], ply_file_path: str | None = None) -> None:
    """``frames``: dicts with ``file_path`` (relative to ``path``'s folder), ``K`` (3×3), ``R``, ``t``,
    ``width``, ``height`` and ``colmap_im_id`` (the image's id in the model); ``ply_file_path``: the sparse
    points (relative), which nerfstudio's splatfacto starts from."""
    out = []
    for f in frames:
        K = np.asarray(f["K"])
        out.append({
            "file_path": f["file_path"],
            "transform_matrix": camera_to_world_opengl(np.asarray(f["R"]), np.asarray(f["t"])).tolist(),
            "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "w": int(f["width"]), "h": int(f["height"]), "colmap_im_id": int(f["colmap_im_id"]),
        })
    write_json(Path(path), {
        "camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "applied_transform": np.eye(4)[:3].tolist(),
        **({"ply_file_path": ply_file_path} if ply_file_path else {}),
        "frames": out,
    })
