"""Model comparison (recon against COLMAP) and the check-colmap command."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.cli import main
from recon.eval.compare import compare_poses
from tests.conftest import SAMPLE, run_recon


def ring(n: int = 12) -> dict:
    """Cameras on a circle looking at the origin (cam_from_world)."""
    from recon.synthetic.scenes import look_at

    out = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        out[f"im{i:02d}.png"] = look_at((3 * np.cos(a), 3 * np.sin(a), 1.0 + 0.1 * i), (0, 0, 0))
    return out


def transformed(poses: dict, s: float, R: np.ndarray, t: np.ndarray) -> dict:
    """The same cameras in a world changed by X' = s R X + t: R_cam' = R_cam Rᵀ, t_cam' = s t_cam − R_cam' t."""
    out = {}
    for name, (Rc, tc) in poses.items():
        Rn = Rc @ R.T
        out[name] = (Rn, s * tc - Rn @ t)
    return out


def test_a_model_against_itself_has_no_differences():
    poses = ring()
    c = compare_poses(poses, poses)
    assert not c["flagged"] and c["reasons"] == []
    assert c["rotation_deg_max"] == pytest.approx(0, abs=1e-6)
    assert c["centre_rel_max"] == pytest.approx(0, abs=1e-9)
    assert c["auc5"] == pytest.approx(100)


def test_a_similarity_transform_vanishes_after_alignment():
    poses = ring()
    R = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix()
    moved = transformed(poses, 3.7, R, np.array([1.0, -2.0, 5.0]))
    c = compare_poses(moved, poses)
    assert not c["flagged"]
    assert c["rotation_deg_max"] < 1e-6
    assert c["centre_rel_max"] < 1e-9


def test_one_image_rotated_by_five_degrees_is_flagged_by_name():
    poses = ring()
    bad = dict(poses)
    R, t = poses["im04.png"]
    bad["im04.png"] = (Rotation.from_euler("y", 5, degrees=True).as_matrix() @ R, t)
    c = compare_poses(bad, poses)
    assert c["flagged"] and c["rotated"] == ["im04.png"]
    assert c["per_image"]["im04.png"]["rotation_deg"] == pytest.approx(5, abs=0.5)
    assert "im04.png" in c["reasons"][0]


def test_registration_differences_are_flagged():
    poses = ring()
    fewer = {k: v for k, v in poses.items() if k != "im07.png"}
    c = compare_poses(fewer, poses)
    assert c["flagged"] and c["only_reference"] == ["im07.png"] and c["rotated"] == []


def test_check_colmap_on_the_sample(pipeline_runs, capsys):
    ws = pipeline_runs(SAMPLE, "sample")
    gt = SAMPLE / "templeSR_par.txt"
    assert main(["check-colmap", str(ws.root), "--only", "same-matches", "--gt", str(gt), "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record == json.loads((ws.root / "check" / "colmap.json").read_text())
    side = record["same_matches"]
    # COLMAP's mapper on our database registers every image and roughly agrees with our poses (its
    # refined focal differs from ours on this ring, hence a median of ~0.8 degrees; measured).
    assert side["registered"] == 16 and record["recon"]["registered"] == 16
    assert side["comparison"]["rotation_deg_median"] < 1.5
    assert record["recon"]["vs_gt"]["auc5"] > 80 and side["vs_gt"]["auc5"] > 50
    assert side["wall_s"] > 0 and side["peak_rss_mb"] > 0
    assert (ws.root / "check" / "colmap_same_matches" / "images.bin").exists()
    assert record["flagged"] == bool(side["comparison"]["rotated"] or side["comparison"]["only_reference"])
    # a second call reuses the record and prints the table, flags included; --strict turns a flag
    # into exit code 3
    assert main(["check-colmap", str(ws.root), "--only", "same-matches", "--gt", str(gt)]) == 0
    table = capsys.readouterr().out
    assert "COLMAP (our matches)" in table
    assert all(name in table for name in side["comparison"]["rotated"])
    strict = main(["check-colmap", str(ws.root), "--only", "same-matches", "--gt", str(gt), "--strict"])
    assert strict == (3 if record["flagged"] else 0)


def test_the_check_stage_runs_with_check_colmap_and_no_later_stage_depends_on_it(pipeline_runs, tmp_path,
                                                                                   monkeypatch):
    """check_colmap = true runs the check as a pipeline stage after sfm (here its same-matches side only);
    turning it on or off reruns only the check: the dense stage after it stays cached."""
    from recon.stages import check

    real = check.check_colmap
    monkeypatch.setattr(check, "check_colmap", lambda ws, options, log=None: real(ws, options, None,
                                                                                  ("same_matches",), log))
    # (without what `recon check-colmap` wrote there: a skipped stage leaves a standalone check alone)
    shutil.copytree(pipeline_runs(SAMPLE, "sample").root, tmp_path / "ws", ignore=shutil.ignore_patterns("check"))
    cheap_dense = ["dense.method=sgbm", "dense.max_image_size=240", "dense.num_sources=2"]

    def run(check_colmap: bool) -> dict:
        ws = run_recon(SAMPLE, tmp_path / "ws", until="dense",
                       overrides=[*cheap_dense, f"check_colmap={str(check_colmap).lower()}"])
        return {name: entry["status"] for name, entry in ws.read_summary()["stages"].items()}

    assert run(False) == {**{s: "cached" for s in ("ingest", "features", "pairs", "matches", "geometry", "sfm")},
                          "check": "skipped", "dense": "done"}
    assert not (tmp_path / "ws" / "check").exists()
    status = run(True)
    assert status["check"] == "done" and status["sfm"] == status["dense"] == "cached"
    record = json.loads((tmp_path / "ws" / "check" / "colmap.json").read_text())
    assert record["same_matches"]["registered"] == 16
    counts = json.loads((tmp_path / "ws" / "summary.json").read_text())["stages"]["check"]["counts"]
    assert counts["same_matches_registered"] == 16 and counts["flagged"] == record["flagged"]
    status = run(False)
    assert status["check"] == "skipped" and status["dense"] == "cached"
    assert not (tmp_path / "ws" / "check").exists()
