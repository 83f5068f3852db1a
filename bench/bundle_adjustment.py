"""Our bundle adjustment against pycolmap's (Ceres), on the same perturbed copy of a real model.

    python bench/bundle_adjustment.py WORKSPACE_OR_MODEL [--rotation-deg 0.3] [--seed 0]

Both minimise the same Cauchy(1 px) reprojection cost over poses, points, focal and distortion
(principal point fixed). Prints both final costs (computed by the same function), both times and
their ratio.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def perturbed_problem(model: Path, rotation_deg: float, seed: int):
    import pycolmap
    from scipy.spatial.transform import Rotation

    from recon.sfm.ba import problem_from_reconstruction

    rec = pycolmap.Reconstruction(str(model))
    problem, image_ids, point_ids = problem_from_reconstruction(rec, {"f", "fx", "fy", "k", "k1", "k2"})
    rng = np.random.default_rng(seed)
    centres = -np.einsum("nji,nj->ni", problem.R, problem.t)
    extent = np.linalg.norm(centres - centres.mean(0), axis=1).mean()
    for k in range(1, len(problem.R)):
        problem.R[k] = Rotation.from_rotvec(np.radians(rotation_deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix() @ problem.R[k]
        problem.t[k] += rng.normal(0, 0.01 * extent, 3)
    problem.points += rng.normal(0, 0.002 * extent, problem.points.shape)
    problem.unified[:, :2] *= 1.02
    return rec, problem, image_ids, point_ids


def main() -> None:
    import pycolmap

    from recon.sfm.ba import BAOptions, solve, total_cost, update_reconstruction

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="a COLMAP model folder, or a workspace (its sparse/0)")
    parser.add_argument("--rotation-deg", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = args.model / "sparse" / "0" if (args.model / "sparse" / "0").is_dir() else args.model
    rec, problem, image_ids, point_ids = perturbed_problem(model, args.rotation_deg, args.seed)
    start_cost = total_cost(problem)
    update_reconstruction(rec, problem, image_ids, point_ids)  # the same start for Ceres

    t0 = time.perf_counter()
    report = solve(problem, BAOptions(max_iterations=100))
    ours_s = time.perf_counter() - t0
    ours_cost = total_cost(problem)

    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = 1.0
    t0 = time.perf_counter()
    pycolmap.bundle_adjustment(rec, options)
    ceres_s = time.perf_counter() - t0
    from recon.sfm.ba import problem_from_reconstruction

    theirs, _, _ = problem_from_reconstruction(rec, set())
    ceres_cost = total_cost(theirs)
    print(f"model {model}: {len(image_ids)} images, {len(point_ids)} points, {len(problem.obs_image)} observations")
    print(f"start cost {start_cost:.1f}")
    print(f"{'':8} {'final cost':>12} {'seconds':>9}")
    print(f"{'recon':8} {ours_cost:>12.2f} {ours_s:>9.2f}   ({report.iterations} iterations)")
    print(f"{'ceres':8} {ceres_cost:>12.2f} {ceres_s:>9.2f}")
    print(f"cost ratio recon/ceres {ours_cost / ceres_cost:.4f}, time ratio recon/ceres {ours_s / ceres_s:.2f}")


if __name__ == "__main__":
    main()
