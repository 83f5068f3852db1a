"""Results unchanged: the whole pipeline on real datasets at one fixed configuration, recorded, then
compared with a record made by another version of recon.

    python bench/unchanged.py --record before.json [--datasets temple_sparse_ring,fountain_p11_small]
    python bench/unchanged.py --compare before.json

The configuration is the ``fast`` preset with two workers and a single-threaded Poisson solver
(Open3D's parallel one differs from run to run). Recorded per dataset: every registered image's
``cam_from_world`` (R, t), the number of sparse points, of fused points, and the faces of the trimmed
and of the closed mesh. ``--compare`` fails (exit 1) when a pose differs by more than 1e-9 or a count
differs at all.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from recon.synthetic.datasets import shared_datasets_dir

SETTINGS = ["workers=2", "mesh.poisson_threads=1"]
POSE_TOLERANCE = 1e-9


def record(images: Path, ws_dir: Path) -> dict:
    import pycolmap

    from recon.config import load_options
    from recon.eval.poses import poses_of
    from recon.io.ply import ply_header
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("fast", SETTINGS)
    ws = Workspace(ws_dir)
    ws.create(images)
    start = time.perf_counter()
    run_pipeline(Context(ws, options, logging.getLogger("bench"), quiet=True), until="mesh")
    seconds = time.perf_counter() - start
    rec = pycolmap.Reconstruction(str(ws.model_dir(0)))
    poses = {name: np.concatenate([R.ravel(), t]).tolist() for name, (R, t) in poses_of(rec).items()}
    return {
        "poses": dict(sorted(poses.items())),
        "points3D": rec.num_points3D(),
        "fused_points": ply_header(ws.fused_path)[0]["vertex"],
        "mesh_faces": ply_header(ws.mesh_path)[0]["face"],
        "closed_mesh_faces": ply_header(ws.mesh_dir / "mesh_closed.ply")[0]["face"],
        "seconds": round(seconds, 1),
    }


def differences(before: dict, after: dict) -> list[str]:
    """What differs between two records of one dataset, one line each; empty when nothing does."""
    out = []
    if sorted(before["poses"]) != sorted(after["poses"]):
        out.append(f"registered images differ: {sorted(set(before['poses']) ^ set(after['poses']))}")
    common = sorted(set(before["poses"]) & set(after["poses"]))
    if common:
        gap = max(float(np.max(np.abs(np.subtract(before["poses"][n], after["poses"][n])))) for n in common)
        if gap > POSE_TOLERANCE:
            out.append(f"poses differ by up to {gap:.3g} (tolerance {POSE_TOLERANCE:g})")
    for key in ("points3D", "fused_points", "mesh_faces", "closed_mesh_faces"):
        if before[key] != after[key]:
            out.append(f"{key}: {before[key]} before, {after[key]} after")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--record", type=Path, help="write the record of this version here")
    what.add_argument("--compare", type=Path, help="compare this version with the record in this file")
    parser.add_argument("--datasets", default="temple_sparse_ring,fountain_p11_small")
    args = parser.parse_args()
    data = shared_datasets_dir()
    if data is None:
        print("no datasets found (set RECON_DATA or provide ../shared/datasets)")
        return 0
    before = json.loads(args.compare.read_text()) if args.compare else {}
    records, failed = {}, False
    for name in args.datasets.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            folder = data / name / "images" if (data / name / "images").is_dir() else data / name
            records[name] = record(folder, Path(tmp) / "ws")
        now = records[name]
        print(f"{name}: {len(now['poses'])} images, {now['points3D']} sparse points, {now['fused_points']} fused, "
              f"mesh {now['mesh_faces']} faces, closed {now['closed_mesh_faces']}, {now['seconds']} s")
        if args.compare:
            if name not in before:
                print(f"  {name} is not in {args.compare}")
                failed = True
                continue
            lines = differences(before[name], now)
            gap = max((float(np.max(np.abs(np.subtract(before[name]["poses"][n], now["poses"][n]))))
                       for n in set(before[name]["poses"]) & set(now["poses"])), default=0.0)
            print(f"  largest pose difference {gap:.3g}; " + ("; ".join(lines) if lines else "unchanged"))
            failed |= bool(lines)
    if args.record:
        args.record.write_text(json.dumps(records, indent=1) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
