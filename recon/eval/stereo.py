"""Two-view stereo metrics as Middlebury v3 / ETH3D report them, for a disparity map against GT.

Pixels evaluated: GT known (finite, > 0 after scaling) and inside the optional mask. A pixel with no
estimate (``inf``/NaN) counts as an error of infinite size when ``missing="bad"`` (the default), or is
left out when ``missing="skip"``. bad-N: percent of evaluated pixels with |d − d_gt| > N px.
avgerr and rms: over the evaluated pixels that have an estimate. A50…A99: error quantiles (px) over
the evaluated pixels (inf when more than that fraction is missing). coverage: fraction of evaluated
pixels that have an estimate.
"""

from __future__ import annotations

import numpy as np

BAD_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)
QUANTILES = (50, 90, 95, 99)


def evaluate_disparity(disparity: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                       missing: str = "bad") -> dict[str, float]:
    if missing not in ("bad", "skip"):
        raise ValueError(f"missing must be 'bad' or 'skip', not {missing!r}")
    if disparity.shape != gt.shape:
        raise ValueError(f"disparity {disparity.shape} and ground truth {gt.shape} differ in size")
    valid = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        valid &= mask
    est = disparity[valid].astype(np.float64)
    has = np.isfinite(est)
    err = np.abs(est - gt[valid])
    err[~has] = np.inf
    coverage = float(has.mean()) if has.size else 0.0
    if missing == "skip":
        err = err[has]
    out: dict[str, float] = {}
    for t in BAD_THRESHOLDS:
        out[f"bad_{t:g}"] = float(100 * np.mean(err > t)) if err.size else float("nan")
    finite = err[np.isfinite(err)]
    out["avgerr"] = float(finite.mean()) if finite.size else float("nan")
    out["rms"] = float(np.sqrt(np.mean(finite**2))) if finite.size else float("nan")
    for q in QUANTILES:
        out[f"a{q}"] = float(np.percentile(err, q, method="higher")) if err.size else float("nan")
    out["coverage"] = coverage
    out["n_pixels"] = int(valid.sum())
    return out
