"""COLMAP model folders: verified writes of any model, and models made from known cameras (ground
truth, synthetic scenes)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def write_reconstruction(rec, folder: Path, text: bool = False) -> None:
    """Write a pycolmap.Reconstruction into ``folder`` (binary, or text), fsync the files, and read it
    back: a model that does not read back whole (a full disk or a file-size limit truncates what
    pycolmap writes without an error) raises ``OSError``."""
    import pycolmap

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(folder))
    for path in folder.iterdir():
        with open(path, "rb") as handle:
            os.fsync(handle.fileno())
    try:
        back = pycolmap.Reconstruction(str(folder))
        same = (back.num_cameras(), back.num_images(), back.num_points3D()) == (
            rec.num_cameras(), rec.num_images(), rec.num_points3D())
    except Exception:  # pycolmap raises ValueError/RuntimeError on truncated files
        same = False
    if not same:
        raise OSError(f"{folder}: the model written does not read back whole (a full disk or a file-size limit)")


def cameras_to_reconstruction(cameras: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int, int]]):
    """A pycolmap.Reconstruction of PINHOLE cameras without points.

    ``cameras``: name → (K, R, t, width, height) with ``cam_from_world`` (R, t) and K in COLMAP's pixel
    convention (the centre of the top-left pixel at (0.5, 0.5)). Image ids follow the sorted names.
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    for image_id, name in enumerate(sorted(cameras), start=1):
        K, R, t, width, height = cameras[name]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=int(width), height=int(height),
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=image_id))
        image = pycolmap.Image(name=name, camera_id=image_id, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.asarray(t, float)))
    return rec


def write_cameras_model(path: Path, cameras) -> None:
    """Write ``cameras`` (see ``cameras_to_reconstruction``) as a COLMAP text model folder."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    cameras_to_reconstruction(cameras).write_text(str(path))
