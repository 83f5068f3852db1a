"""Comparison of two sparse models of the same images (ours against COLMAP's), by image name.

Poses are ``cam_from_world``. The reference model plays the ground truth of ``evaluate_poses``:
rotations aligned by the chordal mean, centres by a Sim(3) (Umeyama), centre differences relative
to the reference's extent (mean distance of its centres from their centroid), relative-pose AUC
over the reference's image pairs.
"""

from __future__ import annotations

import numpy as np

from recon.eval.poses import evaluate_poses

ROTATION_FLAG_DEG = 1.0


def model_statistics(rec) -> dict:
    """Registered images, points, mean track length and mean reprojection error of a pycolmap model."""
    tracks = [p.track.length() for p in rec.points3D.values()]
    return {
        "registered": rec.num_reg_images(),
        "points": rec.num_points3D(),
        "mean_track_length": float(np.mean(tracks)) if tracks else 0.0,
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if tracks else 0.0,
    }


def compare_poses(ours: dict, reference: dict, rotation_flag_deg: float = ROTATION_FLAG_DEG) -> dict:
    """Per-image and summary differences of ``ours`` against ``reference`` (name → (R, t)), with flags:
    images whose rotation differs by more than ``rotation_flag_deg`` and images registered by one side."""
    only_ours = sorted(set(ours) - set(reference))
    only_reference = sorted(set(reference) - set(ours))
    out = {"common": len(set(ours) & set(reference)), "only_ours": only_ours, "only_reference": only_reference}
    if out["common"] < 3:
        out.update(flagged=True, reasons=[f"only {out['common']} images in common: nothing to align"],
                   per_image={}, rotated=[])
        return out
    m = evaluate_poses(ours, reference)
    per_image = {n: {"rotation_deg": v["rot_err_deg"], "centre_rel": v["pos_err_rel"]}
                 for n, v in m["per_image"].items()}
    rotated = sorted(n for n, v in per_image.items() if v["rotation_deg"] > rotation_flag_deg)
    reasons = []
    if rotated:
        reasons.append(f"rotation differs by more than {rotation_flag_deg:g}°: " + ", ".join(rotated))
    if only_ours:
        reasons.append("registered only by recon: " + ", ".join(only_ours))
    if only_reference:
        reasons.append("registered only by COLMAP: " + ", ".join(only_reference))
    out.update({
        "per_image": per_image, "rotated": rotated, "flagged": bool(reasons), "reasons": reasons,
        "rotation_deg_median": m["rot_err_deg_median"], "rotation_deg_max": m["rot_err_deg_max"],
        "centre_rel_median": m["pos_err_rel_median"], "centre_rel_max": m["pos_err_rel_max"],
        "auc1": m["auc1"], "auc5": m["auc5"], "auc10": m["auc10"],
    })
    return out
