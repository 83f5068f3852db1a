"""Pose evaluation against ground-truth cameras, all as ``cam_from_world`` (R, t).

- Rotation error per image after aligning the frames by the chordal mean of R_gtᵀ R_est (robust to
  nearly collinear camera paths, unlike a centre-based alignment).
- Position error per image after a Sim(3) (Umeyama) of the estimated centres onto the true ones,
  relative to the mean distance of the true centres from their centroid.
- Relative-pose AUC at 1°, 5°, 10° over all ground-truth pairs: the error of a pair is the larger of
  its relative-rotation error and the angle between relative translation directions; a pair with an
  unregistered image counts as a failure (infinite error), as in COLMAP's benchmark.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon import ReconError
from recon.geometry import chordal_mean, rotation_angle_deg, umeyama


def pose_auc(errors: np.ndarray, thresholds=(1, 5, 10)) -> list[float]:
    """Area under the recall–error curve up to each threshold, in percent."""
    errors = np.sort(np.asarray(errors, float))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.r_[0.0, errors]
    recall = np.r_[0.0, recall]
    out = []
    for t in thresholds:
        last = np.searchsorted(errors, t)
        e = np.r_[errors[:last], t]
        r = np.r_[recall[:last], recall[last - 1]]
        out.append(float(np.trapezoid(r, x=e) / t * 100))
    return out


def _angle_between(a, b) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return 0.0 if na < 1e-12 and nb < 1e-12 else 180.0
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1, 1))))


def centre(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre of ``cam_from_world`` (R, t): C = -Rᵀ t."""
    return -R.T @ t


def align_centres(est: dict[str, tuple[np.ndarray, np.ndarray]],
                  ref: dict[str, tuple[np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """The Sim(3) (s, R, t), X_ref = s R X_est + t, taking the camera centres of the images both hold
    onto each other (Umeyama); ReconError with fewer than three in common."""
    common = sorted(set(est) & set(ref))
    if len(common) < 3:
        raise ReconError(f"only {len(common)} images in common: a Sim(3) of the camera centres needs three")
    return umeyama(np.array([centre(*est[n]) for n in common]), np.array([centre(*ref[n]) for n in common]))


def evaluate_poses(est: dict[str, tuple[np.ndarray, np.ndarray]],
                   gt: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """``est``/``gt``: image name -> (R, t). Names present only in ``est`` are ignored."""
    names = sorted(gt)
    common = [n for n in names if n in est]
    result = {"n_gt": len(names), "n_registered": len(common)}
    if len(common) < 2:
        raise ReconError(f"only {len(common)} of {len(names)} ground-truth images are in the model")
    # rotations
    M = [gt[n][0].T @ est[n][0] for n in common]
    Q = chordal_mean(M)
    rot_err = np.array([rotation_angle_deg(m @ Q.T) for m in M])
    # positions
    c_est = np.stack([centre(*est[n]) for n in common])
    c_gt = np.stack([centre(*gt[n]) for n in common])
    s, R, t = umeyama(c_est, c_gt)
    aligned = (s * (R @ c_est.T)).T + t
    all_gt = np.stack([centre(*gt[n]) for n in names])
    extent = np.linalg.norm(all_gt - all_gt.mean(0), axis=1).mean()
    pos_err = np.linalg.norm(aligned - c_gt, axis=1) / max(extent, 1e-12)
    # relative poses over all GT pairs
    pair_err = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            na, nb = names[a], names[b]
            if na not in est or nb not in est:
                pair_err.append(np.inf)
                continue
            Rg = gt[nb][0] @ gt[na][0].T
            tg = gt[nb][1] - Rg @ gt[na][1]
            Re = est[nb][0] @ est[na][0].T
            te = est[nb][1] - Re @ est[na][1]
            pair_err.append(max(rotation_angle_deg(Re.T @ Rg), _angle_between(te, tg)))
    auc1, auc5, auc10 = pose_auc(np.array(pair_err))
    result.update({
        "auc1": auc1, "auc5": auc5, "auc10": auc10,
        "rot_err_deg_median": float(np.median(rot_err)), "rot_err_deg_max": float(rot_err.max()),
        "pos_err_rel_median": float(np.median(pos_err)), "pos_err_rel_max": float(pos_err.max()),
        "per_image": {n: {"rot_err_deg": float(r), "pos_err_rel": float(p)}
                      for n, r, p in zip(common, rot_err, pos_err)},
        "unregistered": [n for n in names if n not in est],
    })
    return result


def poses_of(rec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name → (R, t) cam_from_world of the posed images of a pycolmap.Reconstruction."""
    out = {}
    for image in rec.images.values():
        if image.has_pose:
            pose = image.cam_from_world()
            out[image.name] = (pose.rotation.matrix(), np.asarray(pose.translation))
    return out


def read_colmap_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    import pycolmap

    return poses_of(pycolmap.Reconstruction(str(path)))


def read_gt_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Middlebury ``*_par.txt``, a folder of Strecha ``.camera`` files, or a COLMAP model folder."""
    from recon.io.groundtruth import read_middlebury_par, read_strecha_folder

    path = Path(path)
    if path.is_file() and path.name.endswith("_par.txt"):
        cams = read_middlebury_par(path)
    elif path.is_dir() and any(path.glob("*.camera")):
        cams = read_strecha_folder(path)
    elif path.is_dir() and ((path / "images.bin").exists() or (path / "images.txt").exists()):
        return read_colmap_poses(path)
    else:
        raise ReconError(f"{path}: not a Middlebury *_par.txt, a folder of .camera files, or a COLMAP model")
    return {name: (c.R, c.t) for name, c in cams.items()}
