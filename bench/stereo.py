"""Two-view stereo on the Middlebury pairs: recon's methods against plain OpenCV SGBM, one run.

    python bench/stereo.py [--methods census-sgm,sgbm,sgbm-wls]

Plain SGBM: cv2.StereoSGBM_create(0, 64, 5) on the grey images, no post-processing (the reference
the stereo issue quotes). Metrics from recon.eval.stereo over all pixels with GT; "all" counts a
pixel without an estimate as bad, "est" evaluates only the estimated pixels. Time per megapixel is
the disparity computation alone, in this process.
"""

from __future__ import annotations

import argparse
import sys
import time

import cv2
import numpy as np

from recon.eval.stereo import evaluate_disparity
from recon.io.maps import read_disparity
from recon.stereo.disparity import DisparityOptions, compute_disparity
from recon.synthetic.datasets import shared_datasets_dir

PAIRS = [  # name, folder, left, right, GT, GT scale, recon's disparity range
    ("teddy", "stereo_teddy_cones", "teddy/im2.png", "teddy/im6.png", "teddy/disp2.pgm", 4, 64),
    ("cones", "stereo_teddy_cones", "cones/im2.png", "cones/im6.png", "cones/disp2.pgm", 4, 64),
    ("tsukuba", "stereo_tsukuba", "scene1.row3.col3.ppm", "scene1.row3.col4.ppm", "truedisp.row3.col3.pgm", 16, 32),
]


def plain_sgbm(left: np.ndarray, right: np.ndarray, num_disparities: int = 64, block_size: int = 5) -> np.ndarray:
    """OpenCV SGBM with its defaults and no post-processing: the reference we compare to."""
    raw = cv2.StereoSGBM_create(0, num_disparities, block_size).compute(left, right)
    d = raw.astype(np.float32) / 16
    d[raw < 0] = np.inf
    return d


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", default="census-sgm,sgbm,sgbm-wls")
    args = parser.parse_args()
    root = shared_datasets_dir()
    if root is None:
        print("shared datasets not found: set RECON_DATA")
        return 1
    print(f"{'pair':<8} {'method':<12} {'bad2 all':>8} {'bad2 est':>8} {'bad0.5':>7} {'bad1':>6} {'bad4':>6} "
          f"{'avgerr':>7} {'rms':>6} {'A90':>6} {'cover':>6} {'s/MP':>6}")
    for name, folder, left, right, gt, scale, ndisp in PAIRS:
        base = root / folder
        L, R = cv2.imread(str(base / left)), cv2.imread(str(base / right))
        truth = read_disparity(base / gt, scale)
        megapixels = L.shape[0] * L.shape[1] / 1e6
        runs = [("plain-sgbm", lambda: plain_sgbm(cv2.cvtColor(L, cv2.COLOR_BGR2GRAY),
                                                  cv2.cvtColor(R, cv2.COLOR_BGR2GRAY)))]
        for method in args.methods.split(","):
            options = DisparityOptions(method=method, num_disparities=ndisp)
            runs.append((method, lambda o=options: compute_disparity(L, R, o).disparity))
        for label, run in runs:
            start = time.perf_counter()
            disparity = run()
            seconds = time.perf_counter() - start
            m = evaluate_disparity(disparity, truth)
            est = evaluate_disparity(disparity, truth, missing="skip")
            print(f"{name:<8} {label:<12} {m['bad_2']:>8.2f} {est['bad_2']:>8.2f} {m['bad_0.5']:>7.2f} "
                  f"{m['bad_1']:>6.2f} {m['bad_4']:>6.2f} {est['avgerr']:>7.2f} {est['rms']:>6.2f} "
                  f"{m['a90']:>6.2f} {m['coverage']:>6.3f} {seconds / megapixels:>6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
