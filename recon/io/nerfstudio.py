"""nerfstudio's ``transforms.json`` (its "nerfstudio-data" format) from undistorted PINHOLE views.

nerfstudio wants camera-to-world matrices in OpenGL's camera axes (x right, y up, z backwards);
ours are COLMAP's ``cam_from_world`` with OpenCV's axes (x right, y down, z forwards), so
c2w = [Rᵀ | −Rᵀt] with its y and z columns negated. The world frame is the sparse model's, unchanged
(``applied_transform`` is the identity). Intrinsics are per frame, in pixels, with pixel centres at
+0.5 like COLMAP's (nerfstudio's convention too); the images are already undistorted (distortion 0).

Downscales: nerfstudio's dataparser, given ``downscale_factor`` N (or choosing one itself so the longest
side is under 1600 px), reads ``images_N/NAME`` and ``depths_N/NAME`` beside ``images/`` and scales each
camera by 1/N (``int(h / N)`` rows), so ``images_N`` holds the image cropped to a multiple of N and
area-averaged N×N. Depths: z along the camera's axis, as 16-bit PNG in thousandths of the model's unit
(nerfstudio's ``depth_unit_scale_factor`` 1e-3), 0 where unknown; as float32 ``.npy`` in the same unit
when the farthest depth does not fit 16 bits.
"""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np

from recon import ReconError
from recon.io.atomic import write_json

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0])
DOWNSCALES = (2, 4, 8)
DEPTH_UNIT_SCALE = 1e-3  # nerfstudio's default: stored value × this = depth in the model's unit


def camera_to_world_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4×4 camera-to-world, OpenGL camera axes, of a ``cam_from_world`` pose (R, t)."""
    c2w = np.eye(4)
    c2w[:3, :3] = R.T @ OPENCV_TO_OPENGL
    c2w[:3, 3] = -R.T @ t
    return c2w


def downscale(image: np.ndarray, factor: int) -> np.ndarray:
    """``image`` cropped to a multiple of ``factor`` and area-averaged ``factor``×``factor`` (pixel centres
    stay at +0.5: a pixel (u, v) of the result covers (factor·u … factor·(u+1), …) of the original)."""
    import cv2

    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    return cv2.resize(image[:h, :w], (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """A depth map (0 = unknown) at 1/``factor``: the median of each block's known depths (0 where none)."""
    h, w = (depth.shape[0] // factor) * factor, (depth.shape[1] // factor) * factor
    blocks = depth[:h, :w].reshape(h // factor, factor, w // factor, factor).swapaxes(1, 2).reshape(
        h // factor, w // factor, -1).astype(np.float32)
    blocks[blocks <= 0] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a block with no known depth: its median is NaN
        out = np.nanmedian(blocks, axis=2)
    return np.nan_to_num(out, nan=0.0)


def depth_suffix(max_depth: float) -> str:
    """``.png`` when depths up to ``max_depth`` fit 16-bit thousandths, else ``.npy``."""
    return ".png" if max_depth / DEPTH_UNIT_SCALE < 65535 else ".npy"


def write_depth(path: Path, depth: np.ndarray) -> None:
    """``depth`` (z, model units, 0 = unknown) in nerfstudio's units, as ``path``'s suffix says."""
    from recon.io.atomic import write_bytes
    from recon.io.images import write_png

    stored = np.where(np.isfinite(depth) & (depth > 0), depth, 0) / DEPTH_UNIT_SCALE
    if path.suffix == ".png":
        if stored.max(initial=0) >= 65535:
            raise ReconError(f"{path}: depths beyond 65.5 model units do not fit a 16-bit PNG (use .npy)")
        write_png(path, np.round(stored).astype(np.uint16))
        return
    buf = io.BytesIO()
    np.save(buf, stored.astype(np.float32))
    write_bytes(path, buf.getvalue())


def write_transforms(path: Path, frames: list[dict], ply_file_path: str | None = None) -> None:
    """``frames``: dicts with ``file_path`` (relative to ``path``'s folder), ``K`` (3×3), ``R``, ``t``,
    ``width``, ``height``, ``colmap_im_id`` (the image's id in the model) and optionally
    ``depth_file_path``; ``ply_file_path``: the sparse points (relative), which nerfstudio's splatfacto
    starts from."""
    out = []
    for f in frames:
        K = np.asarray(f["K"])
        out.append({
            "file_path": f["file_path"],
            "transform_matrix": camera_to_world_opengl(np.asarray(f["R"]), np.asarray(f["t"])).tolist(),
            "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
            "w": int(f["width"]), "h": int(f["height"]), "colmap_im_id": int(f["colmap_im_id"]),
            **({"depth_file_path": f["depth_file_path"]} if f.get("depth_file_path") else {}),
        })
    write_json(Path(path), {
        "camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
        "applied_transform": np.eye(4)[:3].tolist(),
        **({"ply_file_path": ply_file_path} if ply_file_path else {}),
        "frames": out,
    })
