"""Per-pixel maps on disk: PFM, Middlebury PGM/PNG with a scale factor, TIFF, NPZ/NPY.

Disparities are float32 arrays in pixels of the left (reference) view; an unknown or invalid
pixel is ``inf`` in memory and in PFM files (our convention), ``0`` in Middlebury's integer files.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.io.atomic import write_bytes


def write_pfm(path: Path, array: np.ndarray) -> None:
    """Little-endian PFM (``Pf`` for one channel, ``PF`` for three), rows stored bottom to top."""
    a = np.asarray(array, np.float32)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"PFM holds HxW or HxWx3 arrays, not {a.shape}")
    header = f"{'PF' if a.ndim == 3 else 'Pf'}\n{a.shape[1]} {a.shape[0]}\n-1.0\n".encode()
    write_bytes(Path(path), header + np.ascontiguousarray(a[::-1]).astype("<f4").tobytes())


def read_pfm(path: Path) -> np.ndarray:
    path = Path(path)
    with open(path, "rb") as f:
        data = f.read()
    try:
        buf = io.BytesIO(data)
        kind = buf.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"magic {kind!r} is not Pf/PF")
        dims = buf.readline().split()
        while not dims:  # blank lines between header fields
            dims = buf.readline().split()
        width, height = int(dims[0]), int(dims[1])
        scale = float(buf.readline())
        channels = 3 if kind == b"PF" else 1
        dtype = "<f4" if scale < 0 else ">f4"
        a = np.frombuffer(data, dtype, count=width * height * channels, offset=buf.tell())
    except ValueError as exc:
        raise ReconError(f"{path}: not a readable PFM file ({exc})") from None
    shape = (height, width, 3) if channels == 3 else (height, width)
    return a.reshape(shape)[::-1].astype(np.float32)


def read_disparity(path: Path, scale: float | None = None) -> np.ndarray:
    """A disparity map as float32 pixels, ``inf`` where unknown.

    ``scale``: stored value = disparity × scale (Middlebury 2001/2003 PGMs: 4 for teddy/cones quarter
    size, 16 or 8 for tsukuba). Default 1. In integer files a stored 0 means unknown; in float files
    (PFM, TIFF, NPY/NPZ) ``inf``/NaN mean unknown.
    """
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: no such disparity file")
    suffix = path.suffix.lower()
    if suffix == ".pfm":
        d = read_pfm(path)
        if d.ndim == 3:
            d = d[..., 0]
    elif suffix in (".npy", ".npz"):
        loaded = np.load(path)
        if suffix == ".npz":
            keys = list(loaded.keys())
            if not keys:
                raise ReconError(f"{path}: empty NPZ archive")
            loaded = loaded["disparity"] if "disparity" in keys else loaded[keys[0]]
        d = np.asarray(loaded, np.float32)
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ReconError(f"{path}: not a readable image (PGM, PNG, TIFF)")
        if raw.ndim == 3:
            raw = raw[..., 0]
        d = raw.astype(np.float32)
        if np.issubdtype(raw.dtype, np.integer):
            d[raw == 0] = np.inf
    if d.ndim != 2:
        raise ReconError(f"{path}: expected a single-channel map, got shape {d.shape}")
    d = d / np.float32(scale or 1.0)
    d[~np.isfinite(d)] = np.inf
    return d


def write_colmap_array(path: Path, array: np.ndarray) -> None:
    """COLMAP's dense map format (depth_maps/*.bin, normal_maps/*.bin): the text header
    ``width&height&channels&`` then float32 little-endian values, channel by channel, rows top to bottom."""
    a = np.asarray(array, np.float32)
    planes = a[None] if a.ndim == 2 else np.moveaxis(a, 2, 0)
    c, h, w = planes.shape
    write_bytes(Path(path), [f"{w}&{h}&{c}&".encode(), np.ascontiguousarray(planes, "<f4")])


def read_colmap_array(path: Path) -> np.ndarray:
    """A map written by COLMAP or ``write_colmap_array``: H×W, or H×W×C for C > 1."""
    path = Path(path)
    data = path.read_bytes()
    try:
        fields, offset = [], 0
        for _ in range(3):
            end = data.index(b"&", offset)
            fields.append(int(data[offset:end]))
            offset = end + 1
        w, h, c = fields
        planes = np.frombuffer(data, "<f4", count=w * h * c, offset=offset).reshape(c, h, w)
    except ValueError as exc:
        raise ReconError(f"{path}: not a COLMAP dense map ({exc})") from None
    return planes[0].copy() if c == 1 else np.moveaxis(planes, 0, 2).copy()
