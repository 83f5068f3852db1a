"""Projection through COLMAP's camera models, with analytic Jacobians.

Every supported model is a special case of one form, in COLMAP's conventions (pixel centres at +0.5)::

    u, v = X / Z, Y / Z            r² = u² + v²      radial = 1 + k1 r² + k2 r⁴
    u' = u · radial + 2 p1 u v + p2 (r² + 2 u²)
    v' = v · radial + p1 (r² + 2 v²) + 2 p2 u v
    x = fx u' + cx,  y = fy v' + cy

``unified`` parameters are (fx, fy, cx, cy, k1, k2, p1, p2). Each model frees some of them
(``FREE_PARAMS``): its COLMAP parameters are those, the principal point, and fixed zeros.
"""

from __future__ import annotations

import numpy as np

from recon.camera import CAMERA_MODELS, MODEL_NAMES

# unified index: fx 0, fy 1, cx 2, cy 3, k1 4, k2 5, p1 6, p2 7
_LAYOUT = {  # COLMAP parameter -> unified indices it sets
    "f": (0, 1), "fx": (0,), "fy": (1,), "cx": (2,), "cy": (3,), "k": (4,), "k1": (4,), "k2": (5,),
    "p1": (6,), "p2": (7,),
}
# the parameters bundle adjustment refines: focal ones and distortion ones, per model
FOCAL_PARAMS = {"f", "fx", "fy"}
EXTRA_PARAMS = {"k", "k1", "k2", "p1", "p2"}


def to_unified(model_id: int, params) -> np.ndarray:
    out = np.zeros(8)
    for name, value in zip(CAMERA_MODELS[MODEL_NAMES[model_id]][1], params):
        out[list(_LAYOUT[name])] = value
    return out


def from_unified(model_id: int, unified: np.ndarray) -> np.ndarray:
    names = CAMERA_MODELS[MODEL_NAMES[model_id]][1]
    return np.array([unified[_LAYOUT[n][0]] for n in names], float)


def param_map(model_id: int, free: set[str]) -> np.ndarray:
    """(8, k) matrix M with d(unified) = M d(free COLMAP parameters), for the model's parameters in ``free``."""
    names = [n for n in CAMERA_MODELS[MODEL_NAMES[model_id]][1] if n in free]
    M = np.zeros((8, len(names)))
    for j, name in enumerate(names):
        M[list(_LAYOUT[name]), j] = 1.0
    return M


def project(Xc: np.ndarray, unified: np.ndarray, jacobians: bool = False):
    """Pixels (N, 2) of camera-frame points Xc (N, 3) with per-point ``unified`` (N, 8) or one (8,).

    With ``jacobians``: also d pixel / d Xc (N, 2, 3) and d pixel / d (fx, fy, k1, k2, p1, p2) ... as
    d pixel / d unified (N, 2, 8) (principal-point columns included).
    """
    P = np.broadcast_to(unified, (len(Xc), 8))
    fx, fy, cx, cy, k1, k2, p1, p2 = P.T
    z = Xc[:, 2]
    iz = 1.0 / z
    u, v = Xc[:, 0] * iz, Xc[:, 1] * iz
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    radial = 1 + k1 * r2 + k2 * r2 * r2
    du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * uu)
    dv = v * radial + p1 * (r2 + 2 * vv) + 2 * p2 * uv
    pix = np.stack([fx * du + cx, fy * dv + cy], axis=1)
    if not jacobians:
        return pix
    drad = k1 + 2 * k2 * r2  # d radial / d r²
    # d(du, dv) / d(u, v)
    a = radial + u * drad * 2 * u + 2 * p1 * v + p2 * 6 * u
    b = u * drad * 2 * v + 2 * p1 * u + p2 * 2 * v
    c = v * drad * 2 * u + p1 * 2 * u + 2 * p2 * v
    d = radial + v * drad * 2 * v + p1 * 6 * v + 2 * p2 * u
    # d pixel / d Xc = d pixel / d(u', v') · d(u', v') / d(u, v) · d(u, v) / d Xc
    n = len(Xc)
    J_X = np.empty((n, 2, 3))
    fxz, fyz = fx * iz, fy * iz
    J_X[:, 0, 0], J_X[:, 0, 1], J_X[:, 0, 2] = fxz * a, fxz * b, -fxz * (a * u + b * v)
    J_X[:, 1, 0], J_X[:, 1, 1], J_X[:, 1, 2] = fyz * c, fyz * d, -fyz * (c * u + d * v)
    J_P = np.zeros((n, 2, 8))
    J_P[:, 0, 0] = du
    J_P[:, 1, 1] = dv
    J_P[:, 0, 2] = 1.0
    J_P[:, 1, 3] = 1.0
    J_P[:, 0, 4], J_P[:, 1, 4] = fx * u * r2, fy * v * r2
    J_P[:, 0, 5], J_P[:, 1, 5] = fx * u * r2 * r2, fy * v * r2 * r2
    J_P[:, 0, 6], J_P[:, 1, 6] = fx * 2 * uv, fy * (r2 + 2 * vv)
    J_P[:, 0, 7], J_P[:, 1, 7] = fx * (r2 + 2 * uu), fy * 2 * uv
    return pix, J_X, J_P


def unproject(pixels: np.ndarray, unified: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Normalised coordinates (N, 2) (x/z, y/z) of pixels; distortion inverted by Gauss-Newton.

    Each pixel iterates until its own step is below 1e-14 (or ``iterations``), so its result does not
    depend on the other pixels of the call."""
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    fx, fy, cx, cy, k1, k2, p1, p2 = unified
    xd, yd = (pixels[:, 0] - cx) / fx, (pixels[:, 1] - cy) / fy  # the distorted normalised coordinates
    if not np.any(unified[4:]):
        return np.stack([xd, yd], axis=1)
    out = np.empty((len(pixels), 2))
    active = np.arange(len(pixels))  # the pixels still iterating; u, v their estimates
    u, v = xd.copy(), yd.copy()
    for _ in range(iterations):
        if not len(active):
            break
        uu, vv, uv = u * u, v * v, u * v
        r2 = uu + vv
        radial = 1 + k1 * r2 + k2 * r2 * r2
        ex = xd - (u * radial + 2 * p1 * uv + p2 * (r2 + 2 * uu))
        ey = yd - (v * radial + p1 * (r2 + 2 * vv) + 2 * p2 * uv)
        # the distortion's 2×2 Jacobian (symmetric: b is also ∂v'/∂u), solved by Cramer's rule
        drad = k1 + 2 * k2 * r2
        a = radial + 2 * uu * drad + 2 * p1 * v + 6 * p2 * u
        b = 2 * uv * drad + 2 * p1 * u + 2 * p2 * v
        d = radial + 2 * vv * drad + 6 * p1 * v + 2 * p2 * u
        det = a * d - b * b
        su, sv = (d * ex - b * ey) / det, (a * ey - b * ex) / det
        u += su
        v += sv
        done = np.maximum(np.abs(su), np.abs(sv)) < 1e-14
        if done.any():
            out[active[done]] = np.stack([u[done], v[done]], axis=1)
            going = ~done
            active, u, v, xd, yd = active[going], u[going], v[going], xd[going], yd[going]
    out[active] = np.stack([u, v], axis=1)
    return out
