"""Orchestrator and workspace: caching, invalidation, resume after SIGKILL, database compatibility, CLI."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.conftest import ROOT, SAMPLE, copy_images, run_recon

SAMPLE_FIVE = [f"templeSR000{i}.png" for i in range(1, 6)]


def features_digest(db_path: Path) -> str:
    """Keypoints and descriptors by image name (ids may differ between runs)."""
    conn = sqlite3.connect(db_path)
    rows = conn.execute(
        "SELECT i.name, k.data, d.data FROM images i JOIN keypoints k ON i.image_id = k.image_id "
        "JOIN descriptors d ON i.image_id = d.image_id ORDER BY i.name"
    ).fetchall()
    conn.close()
    h = hashlib.sha256()
    for name, k, d in rows:
        h.update(name.encode() + k + d)
    return h.hexdigest()


def summary(ws_dir: Path) -> dict:
    return json.loads((ws_dir / "summary.json").read_text())["stages"]


def test_rerun_skips_finished_stages(tmp_path):
    imgs = copy_images(SAMPLE, tmp_path / "imgs", SAMPLE_FIVE)
    small = ["dense.max_image_size=240"]  # the dense stages at thumbnail size: this test is about caching
    run_recon(imgs, tmp_path / "ws", workers=1, until=None, overrides=small)
    first = summary(tmp_path / "ws")
    run_recon(imgs, tmp_path / "ws", workers=1, until=None, overrides=small)
    second = summary(tmp_path / "ws")
    for stage in ("ingest", "features", "pairs", "matches", "geometry", "sfm", "dense", "fusion", "mesh", "export",
                  "texture", "report"):
        assert first[stage]["status"] == "done"
        assert second[stage]["status"] == "cached"
    assert first["check"]["status"] == second["check"]["status"] == "skipped"
    # an output deleted by hand: its stage runs again; it writes the same cloud, so the stages after it
    # stay valid (tests/test_faults.py: damaged outputs)
    (tmp_path / "ws" / "dense" / "fused.ply").unlink()
    run_recon(imgs, tmp_path / "ws", workers=1, until=None, overrides=small)
    third = summary(tmp_path / "ws")
    assert [third[s]["status"] for s in ("sfm", "dense", "mesh", "export", "texture", "report")] == ["cached"] * 6
    assert third["fusion"]["status"] == "done" and third["fusion"]["repaired"] == ["dense/fused.ply is missing"]
    assert (tmp_path / "ws" / "dense" / "fused.ply").exists()


def test_a_cached_run_starts_no_worker_processes(tmp_path):
    import logging

    from recon.config import load_options
    from recon.executor import LocalExecutor
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    imgs = copy_images(SAMPLE, tmp_path / "imgs", SAMPLE_FIVE[:3])
    ws = Workspace(tmp_path / "ws")
    ws.create(imgs)
    pools = []

    class Recording(LocalExecutor):
        def _get_pool(self):
            pools.append(run)
            return super()._get_pool()

    for run in range(2):
        context = Context(ws, load_options("default"), logging.getLogger("test"), quiet=True, executor=Recording(2))
        run_pipeline(context, until="pairs")
    assert set(pools) == {0}  # only the first run asked for the pool
    assert summary(tmp_path / "ws")["features"]["status"] == "cached"


def test_option_change_reruns_that_stage_and_after(tmp_path):
    imgs = copy_images(SAMPLE, tmp_path / "imgs", SAMPLE_FIVE)
    run_recon(imgs, tmp_path / "ws", workers=1)
    before = features_digest(tmp_path / "ws" / "database.db")
    run_recon(imgs, tmp_path / "ws", workers=1, overrides=["matches.ratio=0.7"])
    stages = summary(tmp_path / "ws")
    assert [stages[s]["status"] for s in ("ingest", "features", "pairs")] == ["cached"] * 3
    assert [stages[s]["status"] for s in ("matches", "geometry")] == ["done"] * 2
    assert features_digest(tmp_path / "ws" / "database.db") == before
    # a changed image folder reruns everything
    Image.open(imgs / SAMPLE_FIVE[0]).transpose(Image.FLIP_LEFT_RIGHT).save(imgs / "extra.png")
    run_recon(imgs, tmp_path / "ws", workers=1, overrides=["matches.ratio=0.7"])
    stages = summary(tmp_path / "ws")
    assert all(stages[s]["status"] == "done" for s in ("ingest", "features", "matches"))
    assert stages["features"]["counts"]["images"] == 6


def test_resume_after_sigkill_in_features(tmp_path):
    # larger images so that extraction takes long enough to be interrupted
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for p in sorted(SAMPLE.glob("*.png"))[:12]:
        Image.open(p).resize((1920, 1440), Image.BICUBIC).save(imgs / p.name)
    ws_dir = tmp_path / "ws"
    cmd = [sys.executable, "-m", "recon", "run", str(imgs), "-o", str(ws_dir), "--until", "features",
           "--workers", "1", "--quiet", "--set", "features.max_image_size=1920"]
    proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True)
    db_path = ws_dir / "database.db"
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline and proc.poll() is None:
        if db_path.exists():
            try:
                conn = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=1)
                done = conn.execute("SELECT COUNT(*) FROM descriptors").fetchone()[0]
                conn.close()
            except sqlite3.Error:
                done = 0
        if done >= 3:
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait()
    assert 3 <= done < 12, f"could not interrupt the run mid-stage (done={done}, rc={proc.returncode})"
    state = json.loads((ws_dir / "state.json").read_text())
    assert state["features"]["status"] == "running"
    subprocess.run(cmd, cwd=ROOT, check=True)
    counts = summary(ws_dir)["features"]["counts"]
    assert counts["images"] == 12 and 0 < counts["extracted"] < 12 and counts["reused"] >= 3
    assert summary(ws_dir)["features"]["resumed"] is True
    # the same database contents as an uninterrupted run
    clean = tmp_path / "clean"
    subprocess.run(cmd[:6] + [str(clean)] + cmd[7:], cwd=ROOT, check=True)
    assert features_digest(db_path) == features_digest(clean / "database.db")


def test_database_is_readable_by_pycolmap(tmp_path):
    import pycolmap

    imgs = copy_images(SAMPLE, tmp_path / "imgs", SAMPLE_FIVE)
    ws = run_recon(imgs, tmp_path / "ws", workers=1)
    db = pycolmap.Database.open(str(ws.database_path))
    try:
        assert db.num_images() == 5 and db.num_cameras() == 1 and db.num_frames() == 5 and db.num_rigs() == 1
        with ws.database() as ours:
            for im in ours.images():
                image = db.read_image(im.image_id)
                assert image.name == im.name
                np.testing.assert_array_equal(db.read_keypoints(im.image_id)[:, :2],
                                              ours.read_keypoints(im.image_id)[:, :2])
                np.testing.assert_array_equal(db.read_descriptors(im.image_id).data,
                                              ours.read_descriptors(im.image_id))
            geoms = ours.two_view_geometries()
        assert db.num_verified_image_pairs() == len(geoms)
        (a, b), g = max(geoms.items(), key=lambda kv: len(kv[1].inliers))
        theirs = db.read_two_view_geometry(a, b)
        np.testing.assert_array_equal(theirs.inlier_matches, g.inliers)
        assert int(theirs.config) == g.config
    finally:
        db.close()


def _recon(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "recon", *args], cwd=cwd, capture_output=True, text=True)


def test_cli_exit_codes_and_messages(tmp_path):
    assert _recon("--help").returncode == 0
    for command in ("run", "sfm", "info"):
        result = _recon(command, "--help")
        assert result.returncode == 0 and "usage" in result.stdout
    assert _recon("run").returncode == 2  # missing arguments
    assert _recon("frobnicate").returncode == 2
    missing = _recon("run", str(tmp_path / "nowhere"), "-o", str(tmp_path / "ws"))
    assert missing.returncode == 1
    assert missing.stderr.strip().count("\n") == 0 and "not a folder" in missing.stderr
    bad_option = _recon("run", str(SAMPLE), "-o", str(tmp_path / "ws"), "--set", "features.nope=1")
    assert bad_option.returncode == 2 and "unknown option" in bad_option.stderr
    bad_type = _recon("run", str(SAMPLE), "-o", str(tmp_path / "ws"), "--set", "features.max_num_features=many")
    assert bad_type.returncode == 2 and "expected int" in bad_type.stderr
    not_ws = _recon("info", str(tmp_path))
    assert not_ws.returncode == 1 and "not a recon workspace" in not_ws.stderr


def test_info_lists_every_stage(tmp_path):
    imgs = copy_images(SAMPLE, tmp_path / "imgs", SAMPLE_FIVE)
    result = _recon("run", str(imgs), "-o", str(tmp_path / "ws"), "--workers", "1", "--quiet",
                    "--set", "dense.max_image_size=240")
    assert result.returncode == 0, result.stderr
    info = _recon("info", str(tmp_path / "ws"), "--json")
    rows = {r["stage"]: r for r in json.loads(info.stdout)}
    assert rows["geometry"]["status"] == "done" and rows["features"]["counts"]["images"] == 5
    assert rows["sfm"]["status"] == "done" and (tmp_path / "ws" / "sparse" / "0").is_dir()
    assert rows["dense"]["status"] == "done" and (tmp_path / "ws" / "dense" / "fused.ply").exists()
    assert rows["export"]["status"] == "done" and (tmp_path / "ws" / "mesh" / "mesh.glb").exists()
    assert rows["texture"]["status"] == "done" and (tmp_path / "ws" / "mesh" / "textured.glb").exists()
    assert rows["check"]["status"] == "skipped"
    assert rows["report"]["status"] == "done" and (tmp_path / "ws" / "report.html").exists()
    assert (tmp_path / "ws" / "log.txt").read_text().count("[features]") >= 1


@pytest.mark.parametrize("preset", ["default", "fast", "quality"])
def test_presets_load(preset):
    from recon.config import load_options

    options = load_options(preset, ["features.max_num_features=100", "geometry.self_calibrate=false"])
    assert options.features.max_num_features == 100 and options.geometry.self_calibrate is False


def test_only_one_opencv_distribution_is_installed():
    from importlib.metadata import distributions

    names = sorted({d.metadata["Name"].lower() for d in distributions() if d.metadata["Name"].lower().startswith("opencv")})
    assert names == ["opencv-contrib-python-headless"], names


def test_chunked_work_units_give_every_item_its_result():
    from recon.executor import LocalExecutor, chunk_size

    for workers in (1, 2):  # in-process and in a pool
        executor = LocalExecutor(workers)
        try:
            results = list(executor.map_unordered(abs, list(range(-10, 0)), 3))
        finally:
            executor.close()
        assert sorted(results) == sorted((i, -i) for i in range(-10, 0))
    assert (chunk_size(120, 2), chunk_size(10, 2), chunk_size(10_000, 2)) == (7, 1, 16)


def test_an_aborting_close_leaves_no_pool_thread_running():
    """A failed run kills its workers; the pool's manager thread must have ended before the driver
    exits, or it closes its wakeup pipe while Python 3.11's exit handler writes to it (a traceback
    after the one-line error, about one exit in twenty)."""
    import time

    from recon.executor import LocalExecutor

    executor = LocalExecutor(2)
    units = executor.map_unordered(time.sleep, [0.0] * 4 + [30.0] * 4)
    next(units)
    manager = executor._pool._executor_manager_thread
    executor.close(abort=True)
    assert not manager.is_alive()


def test_importing_the_pipeline_imports_no_stage_module():
    """The stage table names its modules; they load when their stage runs (a run up to the matches does
    not import SfM, dense or the report), and nothing imports in a cycle."""
    code = ("import sys, recon.pipeline\n"
            "print(sorted(m for m in sys.modules if m.startswith(('recon.sfm', 'recon.mvs', 'recon.report', "
            "'recon.mesh', 'recon.features', 'recon.stages.', 'pycolmap', 'open3d'))))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
