"""Camera models in COLMAP's parameter order, and focal-length priors from EXIF.

Pixel convention: the centre of the top-left pixel is (0.5, 0.5), as in COLMAP; a principal point at
the image centre is (width / 2, height / 2).
"""

from __future__ import annotations

import numpy as np

from recon import ReconError

# model name -> (COLMAP model id, parameter names)
CAMERA_MODELS: dict[str, tuple[int, tuple[str, ...]]] = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
}
MODEL_NAMES = {model_id: name for name, (model_id, _) in CAMERA_MODELS.items()}


def model_id(name: str) -> int:
    try:
        return CAMERA_MODELS[name.upper()][0]
    except KeyError:
        raise ReconError(f"unknown camera model {name!r} (known: {', '.join(CAMERA_MODELS)})") from None


def default_params(name: str, focal: float, width: int, height: int) -> np.ndarray:
    """Parameters of model ``name`` with focal ``focal`` px, principal point at the centre, no distortion."""
    names = CAMERA_MODELS[name.upper()][1]
    values = {"f": focal, "fx": focal, "fy": focal, "cx": width / 2.0, "cy": height / 2.0}
    return np.array([values.get(n, 0.0) for n in names], float)


def parse_params(name: str, text: str) -> np.ndarray:
    names = CAMERA_MODELS[name.upper()][1]
    try:
        values = np.array([float(v) for v in text.split(",")], float)
    except ValueError:
        raise ReconError(f"camera params {text!r}: expected comma-separated numbers") from None
    if len(values) != len(names):
        raise ReconError(f"camera model {name} takes {len(names)} params ({','.join(names)}), got {len(values)}")
    return values


def calibration_matrix(model_id_: int, params) -> np.ndarray:
    """K of a camera (distortion ignored)."""
    name = MODEL_NAMES[model_id_]
    names = CAMERA_MODELS[name][1]
    p = dict(zip(names, params))
    fx = p.get("fx", p.get("f"))
    fy = p.get("fy", p.get("f"))
    return np.array([[fx, 0, p["cx"]], [0, fy, p["cy"]], [0, 0, 1.0]])


def integer_centred(K: np.ndarray) -> np.ndarray:
    """K with pixel centres at +0.5 (COLMAP's convention, ours) → K with centres at integers (OpenCV's
    and Open3D's): the principal point moves by half a pixel."""
    K = np.array(K, np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def with_focal(model_id_: int, params, focal: float) -> np.ndarray:
    """Copy of ``params`` with the focal length(s) replaced by ``focal``."""
    names = CAMERA_MODELS[MODEL_NAMES[model_id_]][1]
    out = np.array(params, float)
    for i, n in enumerate(names):
        if n in ("f", "fx", "fy"):
            out[i] = focal
    return out


def focal_from_exif(exif: dict, width: int, height: int) -> tuple[float, str] | None:
    """Focal length in pixels from EXIF, with how it was found; None when EXIF cannot tell.

    Uses FocalLengthIn35mmFilm (f_px = f35 * max(w, h) / 36), else FocalLength (mm) with the sensor
    width from FocalPlaneXResolution / FocalPlaneResolutionUnit.
    """
    size = max(width, height)
    f35 = exif.get("FocalLengthIn35mmFilm")
    if f35 and float(f35) > 0:
        return float(f35) * size / 36.0, "exif_35mm"
    f_mm = exif.get("FocalLength")
    xres = exif.get("FocalPlaneXResolution")
    unit_mm = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}.get(int(exif.get("FocalPlaneResolutionUnit") or 2))
    if f_mm and xres and unit_mm and float(f_mm) > 0 and float(xres) > 0:
        # FocalPlaneXResolution is in pixels of the original capture; rescale to this file's size
        exif_size = max(float(exif.get("ExifImageWidth") or 0), float(exif.get("ExifImageHeight") or 0)) or size
        pixels_per_mm = float(xres) / unit_mm
        return float(f_mm) * pixels_per_mm * size / exif_size, "exif_sensor"
    return None
