"""Fault injection: what the workspace promises (README, *Reliability*) — nothing is lost, nothing wrong
is trusted. Each test runs the ``recon`` command line in a subprocess on five sample images at thumbnail
dense size and compares with one uninterrupted run (``reference``)."""

from __future__ import annotations

import hashlib
import json
import os
import random
import resource
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT, SAMPLE, copy_images

FIVE = [f"templeSR000{i}.png" for i in range(1, 6)]
SMALL = ["--set", "dense.max_image_size=240", "--set", "mesh.poisson_depth=7", "--workers", "2", "--quiet"]


def recon(*args, limit_bytes: int | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "recon", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, preexec_fn=limited if limit_bytes else None)


def run(images: Path, ws: Path, *extra, **kwargs) -> subprocess.CompletedProcess:
    return recon("run", images, "-o", ws, *SMALL, *extra, **kwargs)


def database_digest(ws: Path) -> str:
    """Features, matches and verified geometries by image names (ids may differ between databases)."""
    conn = sqlite3.connect(f"file:{ws / 'database.db'}?mode=ro", uri=True)
    names = dict(conn.execute("SELECT image_id, name FROM images"))
    h = hashlib.sha256()
    for image_id, rows, data in conn.execute("SELECT image_id, rows, data FROM keypoints ORDER BY image_id"):
        h.update(names[image_id].encode() + str(rows).encode() + data)
    for table in ("matches", "two_view_geometries"):
        for pair, rows, data in conn.execute(f"SELECT pair_id, rows, data FROM {table} ORDER BY pair_id"):
            a, b = divmod(pair, 2147483647)
            h.update(f"{table}{names[a]}{names[b]}{rows}".encode() + (data or b""))
    conn.close()
    return h.hexdigest()


def results(ws: Path, dense: bool) -> dict:
    """What a user gets: poses of sparse/0 by name, the number of points and (``dense``) fused points and
    mesh faces."""
    import pycolmap

    from recon.io.ply import ply_header

    rec = pycolmap.Reconstruction(str(ws / "sparse" / "0"))
    poses = {im.name: np.r_[im.cam_from_world().rotation.quat, im.cam_from_world().translation]
             for im in rec.images.values()}
    out = {"poses": poses, "points": rec.num_points3D()}
    if dense:
        out.update(fused=ply_header(ws / "dense" / "fused.ply")[0]["vertex"],
                   faces=ply_header(ws / "mesh" / "mesh.ply")[0]["face"])
    return out


def assert_same_results(ws: Path, reference: Path, dense: bool = True) -> None:
    got, want = results(ws, dense), results(reference, dense)
    assert sorted(got["poses"]) == sorted(want["poses"])
    for name, pose in want["poses"].items():
        np.testing.assert_allclose(got["poses"][name], pose, atol=1e-9, err_msg=name)
    assert got["points"] == want["points"]
    if dense:
        assert got["fused"] == want["fused"]
        # Open3D's multi-threaded Poisson: the same surface, not always the same triangles
        assert abs(got["faces"] - want["faces"]) <= 0.01 * want["faces"], (got["faces"], want["faces"])


def state(ws: Path) -> dict:
    return json.loads((ws / "state.json").read_text())


def statuses(ws: Path) -> dict:
    return {k: v["status"] for k, v in json.loads((ws / "summary.json").read_text())["stages"].items()}


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    return copy_images(SAMPLE, tmp_path_factory.mktemp("faults") / "images", FIVE)


@pytest.fixture(scope="module")
def reference(images, tmp_path_factory) -> Path:
    ws = tmp_path_factory.mktemp("faults_reference") / "ws"
    result = run(images, ws)
    assert result.returncode == 0, result.stderr
    return ws


def copy_workspace(reference: Path, target: Path) -> Path:
    shutil.copytree(reference, target, ignore=shutil.ignore_patterns(".lock"))
    return target


def test_every_bad_option_exits_2_before_the_workspace_is_created(images, tmp_path):
    ws = tmp_path / "ws"
    cases = [
        ["--set", "dense.method=semiglobal"], ["--set", "mesh.method=marching"], ["--set", "geometry.method=x"],
        ["--set", "features.max_num_features=-5"], ["--set", "features.max_image_size=0"],
        ["--set", "matches.ratio=1.5"], ["--set", "features.max_num_features=many"], ["--set", "features.nope=1"],
        ["--set", "nosection.key=1"], ["--set", "dense.window=8"], ["--set", "pairs.method=pairs-file"],
        ["--camera-model", "FISHEYE9"], ["--camera-params", "800,320"], ["--camera-params=-800,320,240,0"],
        ["--workers", "0"], ["--preset", "nonexistent"], ["--scheduler", "tcp://localhost:1"],
        ["--set", "texture.atlas_size=512"], ["--set", "dense.patch_window=10"],
    ]
    for extra in cases:
        result = recon("run", images, "-o", ws, *extra)
        assert result.returncode == 2, (extra, result.stderr)
        assert result.stderr.strip().count("\n") == 0 and result.stderr.startswith("recon: error: "), result.stderr
        assert not ws.exists(), extra
    result = recon("run", images, "-o", ws, "--set", "dense.method=semiglobal")
    assert result.stderr.strip() == ("recon: error: option dense.method: 'semiglobal' is not one of planesweep, "
                                     "patchmatch, sgbm")


def test_a_second_writer_is_refused_and_a_dead_ones_lock_does_not_block(images, reference, tmp_path):
    # two runs started together: one gets the workspace, the other exits 1 at once, naming it
    ws = tmp_path / "ws"
    procs = [subprocess.Popen([sys.executable, "-m", "recon", "run", str(images), "-o", str(ws), *SMALL,
                               "--until", "geometry"], cwd=ROOT, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outcomes = sorted((p.wait(timeout=600), p.stderr.read()) for p in procs)
    assert [rc for rc, _ in outcomes] == [0, 1], outcomes
    assert "is in use by pid" in outcomes[1][1] and "(recon run, started" in outcomes[1][1]
    assert database_digest(ws) == database_digest(reference)  # the winner's work equals a lone run's
    # a holder that dies (SIGKILL) leaves the lock file behind but not the lock
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom recon.workspace import Workspace\n"
                               "with Workspace(sys.argv[1]).lock('holder'):\n print('held', flush=True)\n"
                               " time.sleep(600)", str(ws)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    busy = run(images, ws, "--until", "geometry")
    assert busy.returncode == 1 and f"pid {holder.pid} (recon holder" in busy.stderr
    info = recon("info", ws)
    assert info.returncode == 0 and f"being written by pid {holder.pid}" in info.stderr  # read-only: says so
    holder.kill()
    holder.wait()
    assert run(images, ws, "--until", "geometry").returncode == 0


def test_sigkill_anywhere_resumes_to_the_same_result(images, reference, tmp_path):
    """Killed (the whole process group) at a random moment of each stage in turn, then run again: the
    last run ends with the uninterrupted run's model, cloud and mesh."""
    ws = tmp_path / "ws"
    rng = random.Random(20)
    cmd = [sys.executable, "-m", "recon", "run", str(images), "-o", str(ws), *SMALL]
    killed_in = []
    for _ in range(20):
        proc = subprocess.Popen(cmd, cwd=ROOT, start_new_session=True, stderr=subprocess.DEVNULL)
        target, delay, since = None, rng.uniform(0.0, 0.6), None
        while proc.poll() is None:
            try:
                running = [k for k, v in state(ws).items() if v["status"] == "running"]
            except (OSError, ValueError, KeyError):
                running = []
            if running and running[0] not in killed_in and target is None:
                target, since = running[0], time.monotonic()
            if target and time.monotonic() - since >= delay:
                os.killpg(proc.pid, signal.SIGKILL)
                killed_in.append(target)
                break
            time.sleep(0.01)
        if proc.wait() == 0:
            break
    assert proc.returncode == 0
    assert {"sfm", "dense", "mesh"} <= set(killed_in), killed_in  # the long stages at least (seconds each)
    assert_same_results(ws, reference)
    assert database_digest(ws) == database_digest(reference)


def test_sigterm_exits_130_and_keeps_the_work(images, tmp_path):
    ws = tmp_path / "ws"
    proc = subprocess.Popen([sys.executable, "-m", "recon", "sfm", str(images), "-o", str(ws), *SMALL],
                            cwd=ROOT, stderr=subprocess.PIPE, text=True)
    while proc.poll() is None:
        try:
            if state(ws).get("sfm", {}).get("status") == "running":
                proc.send_signal(signal.SIGTERM)
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.01)
    assert proc.wait() == 130, proc.stderr.read()
    assert "stopped by SIGTERM" in proc.stderr.read()
    assert state(ws)["geometry"]["status"] == "done" and state(ws)["sfm"]["status"] == "running"
    assert recon("sfm", images, "-o", ws, *SMALL).returncode == 0
    assert statuses(ws)["geometry"] == "cached" and statuses(ws)["sfm"] == "done"


@pytest.mark.parametrize("stage, remove", [("sfm", "sparse"), ("fusion", "dense/fused.ply")])
def test_a_file_size_limit_fails_the_stage_and_a_later_run_completes_it(images, reference, tmp_path, stage, remove):
    ws = copy_workspace(reference, tmp_path / "ws")
    target = ws / remove
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    limited = run(images, ws, limit_bytes=64 << 10)  # smaller than the model's images.bin and the fused cloud
    assert limited.returncode == 1, limited.stderr
    assert "file-size limit" in limited.stderr and limited.stderr.strip().count("\n") == 0, limited.stderr
    assert state(ws)[stage]["status"] != "done"
    again = run(images, ws)
    assert again.returncode == 0, again.stderr
    assert statuses(ws)[stage] == "done" and statuses(ws)["report"] == "cached"  # same outputs: the rest stays
    assert_same_results(ws, reference)


def test_damaged_files_are_found_and_repaired(images, reference, tmp_path):
    ws = copy_workspace(reference, tmp_path / "ws")
    # a truncated database: kept aside for the user, its stages run again, the model stays valid
    db = ws / "database.db"
    with open(db, "r+b") as handle:
        handle.truncate(db.stat().st_size // 2)
    result = run(images, ws)
    assert result.returncode == 0, result.stderr
    assert list(ws.glob("database.db.corrupt-*"))
    assert "database.db is damaged" in (ws / "log.txt").read_text()
    stages = statuses(ws)
    assert all(stages[s] == "done" for s in ("ingest", "features", "matches", "geometry"))
    assert all(stages[s] == "cached" for s in ("sfm", "dense", "fusion", "mesh")), stages
    assert database_digest(ws) == database_digest(reference)
    # a truncated model and a truncated cloud: found on the next run, their stages repaired
    # (Open3D's multi-threaded Poisson does not write the same bytes twice: the stages after mesh rerun)
    for damaged, stage, kept in (("sparse/0/points3D.bin", "sfm", "report"), ("dense/fused.ply", "fusion", "report"),
                                 ("mesh/mesh.ply", "mesh", "fusion")):
        path = ws / damaged
        with open(path, "r+b") as handle:
            handle.truncate(path.stat().st_size - 100)
        result = run(images, ws)
        assert result.returncode == 0, result.stderr
        stages = statuses(ws)
        assert stages[stage] == "done" and stages[kept] == "cached", (damaged, stages)
        assert damaged in (ws / "log.txt").read_text()
    # the same bytes changed in place (same size): the content hash tells
    model = ws / "sparse" / "0" / "cameras.bin"
    data = bytearray(model.read_bytes())
    data[-1] ^= 0xFF
    model.write_bytes(bytes(data))
    assert run(images, ws).returncode == 0 and statuses(ws)["sfm"] == "done"
    assert_same_results(ws, reference)
    # records that are not JSON: kept aside; without a trustworthy state every stage runs again
    (ws / "summary.json").write_text("{not json")
    result = run(images, ws, "--until", "pairs")
    assert result.returncode == 0 and list(ws.glob("summary.json.corrupt-*"))
    (ws / "state.json").write_text('{"ingest": ')
    result = run(images, ws, "--until", "sfm")
    assert result.returncode == 0, result.stderr
    assert list(ws.glob("state.json.corrupt-*")) and set(statuses(ws).values()) == {"done"}
    assert not (ws / "dense").exists()  # cleared: nothing after sfm is vouched for any more
    assert_same_results(ws, reference, dense=False)
    assert database_digest(ws) == database_digest(reference)


def test_a_moved_image_folder_is_re_pointed_when_its_files_are_the_same(images, reference, tmp_path):
    ws = copy_workspace(reference, tmp_path / "ws")
    moved = tmp_path / "moved"
    shutil.copytree(images, moved)  # a copy: same names and contents, other times
    result = recon("run", "--images", moved, "-o", ws, *SMALL)
    assert result.returncode == 0, result.stderr
    assert set(statuses(ws).values()) == {"cached", "skipped"} and statuses(ws)["check"] == "skipped"
    assert json.loads((ws / "workspace.json").read_text())["images_dir"] == str(moved.resolve())
    assert "image folder moved" in (ws / "log.txt").read_text()
    assert recon("run", "-o", ws, *SMALL).returncode == 0  # the folder is remembered
    other = copy_images(SAMPLE, tmp_path / "other", FIVE[:4] + ["templeSR0009.png"])
    refused = recon("run", other, "-o", ws, *SMALL)
    assert refused.returncode == 1 and "whose files differ" in refused.stderr


def test_unusable_entries_and_duplicates_in_the_folder(tmp_path):
    imgs = copy_images(SAMPLE, tmp_path / "imgs", FIVE[:3])
    (imgs / "loop.jpg").symlink_to("loop.jpg")
    (imgs / "folder.jpg").mkdir()
    (imgs / "sub").mkdir()
    (imgs / "sub" / "back").symlink_to("..")  # a folder loop
    (imgs / "broken.png").symlink_to("nowhere.png")
    (imgs / "z").mkdir()
    shutil.copy(imgs / FIVE[0], imgs / "z" / "copy.png")  # after the original by name: the copy is left out
    ws = tmp_path / "ws"
    result = recon("run", imgs, "-o", ws, "--until", "ingest", "--quiet")
    assert result.returncode == 0, result.stderr
    record = json.loads((ws / "ingest.json").read_text())
    rejected = {r["name"]: r["reason"] for r in record["rejected"]}
    assert rejected["loop.jpg"] == "symbolic link loop" and rejected["broken.png"] == "broken symbolic link"
    assert rejected["folder.jpg"].startswith("a folder")
    assert record["duplicates"] == [{"name": "z/copy.png", "same_as": FIVE[0]}]
    assert [im["name"] for im in record["images"]] == FIVE[:3]
    kept = recon("run", imgs, "-o", ws, "--until", "ingest", "--quiet", "--set", "ingest.keep_duplicates=true")
    assert kept.returncode == 0 and len(json.loads((ws / "ingest.json").read_text())["images"]) == 4


def test_sfm_without_a_model_exits_1_with_the_reason(tmp_path):
    imgs = tmp_path / "copies"
    imgs.mkdir()
    for k in range(5):
        shutil.copy(SAMPLE / FIVE[2], imgs / f"copy{k}.png")
    result = recon("sfm", imgs, "-o", tmp_path / "ws", "--quiet", "--set", "ingest.keep_duplicates=true")
    assert result.returncode == 1
    assert "no initial pair: all 5 images are copies of one photo" in result.stderr, result.stderr


def test_matches_and_geometries_do_not_depend_on_the_number_of_workers(images, reference, tmp_path):
    """One worker runs in-process with every BLAS thread, two run in a pool with one thread each."""
    one = run(images, tmp_path / "one", "--until", "geometry", "--workers", "1")
    assert one.returncode == 0, one.stderr
    assert database_digest(tmp_path / "one") == database_digest(reference)  # the reference ran 2 workers
