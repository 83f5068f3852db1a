"""Ground-truth camera loaders, converted to COLMAP's conventions.

Every loader returns ``{image name: GtCamera}`` with ``cam_from_world`` (R, t) such that a world point X
projects to pixels as K (R X + t), and K in COLMAP's pixel convention (pixel centres at integer + 0.5).
Both Middlebury and Strecha put pixel centres at integers, so cx, cy gain 0.5 here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class GtCamera:
    K: np.ndarray
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray  # cam_from_world translation
    width: int | None = None
    height: int | None = None

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        return self.K @ np.hstack([self.R, self.t[:, None]])


def _to_colmap_pixels(K: np.ndarray) -> np.ndarray:
    K = np.array(K, float)
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return K


def read_middlebury_par(path: Path) -> dict[str, GtCamera]:
    """Middlebury ``*_par.txt``: a count, then ``name k11..k33 r11..r33 t1 t2 t3`` (P = K[R t])."""
    lines = Path(path).read_text().split("\n")
    out = {}
    for line in lines[1:]:
        parts = line.split()
        if len(parts) != 22:
            continue
        v = np.array(parts[1:], float)
        out[parts[0]] = GtCamera(_to_colmap_pixels(v[:9].reshape(3, 3)), v[9:18].reshape(3, 3), v[18:21])
    return out


def read_strecha_camera(path: Path) -> GtCamera:
    """Strecha ``.camera``: K (3 rows), distortion, R camera-to-world (3 rows), centre C, width height."""
    rows = [list(map(float, line.split())) for line in Path(path).read_text().splitlines() if line.strip()]
    K = np.array(rows[0:3])
    R_c2w = np.array(rows[4:7])
    C = np.array(rows[7])
    w, h = (int(x) for x in rows[8][:2])
    R = R_c2w.T
    return GtCamera(_to_colmap_pixels(K), R, -R @ C, w, h)


def read_strecha_folder(folder: Path) -> dict[str, GtCamera]:
    """``NAME.camera`` files of a folder, keyed by NAME (the image file name)."""
    return {p.name[: -len(".camera")]: read_strecha_camera(p) for p in sorted(Path(folder).glob("*.camera"))}
