"""The Dask executor: the same database and model as the local one, and a killed worker loses nothing."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

import numpy as np
import pytest

from recon.config import load_options
from recon.executor import DaskExecutor
from recon.pipeline import Context, run_pipeline
from recon.workspace import Workspace
from tests.conftest import SAMPLE, copy_images


def _run(images, root, executor=None, until="sfm", kind="local"):
    options = load_options("default")
    options.workers = 2
    options.executor = kind
    ws = Workspace(root)
    ws.create(images)
    run_pipeline(Context(ws, options, logging.getLogger("test"), quiet=True, executor=executor), until=until)
    return ws


def _database(ws) -> dict:
    with ws.database(readonly=True) as db:
        images = {im.image_id: im.name for im in db.images()}
        out = {"images": images}
        for i, name in images.items():
            out[f"kp {name}"] = db.read_keypoints(i).tobytes()
            out[f"desc {name}"] = db.read_descriptors(i).tobytes()
        for (a, b), g in db.two_view_geometries().items():
            out[f"tvg {images[a]} {images[b]}"] = (g.config, None if g.inliers is None else g.inliers.tobytes())
        for pid in sorted(db.matched_pair_ids()):
            from recon.io.database import pair_ids

            a, b = pair_ids(pid)
            out[f"m {images[a]} {images[b]}"] = db.read_matches(a, b).tobytes()
    return out


def _poses(ws) -> dict:
    from recon.eval.poses import read_colmap_poses

    return read_colmap_poses(ws.root / "sparse" / "0")


def test_dask_local_cluster_gives_the_same_database_and_model(tmp_path):
    local = _run(SAMPLE, tmp_path / "local")
    dask = _run(SAMPLE, tmp_path / "dask", kind="dask")
    assert _database(dask) == _database(local)
    a, b = _poses(local), _poses(dask)
    assert sorted(a) == sorted(b) and len(a) == 16
    for name in a:
        assert np.abs(a[name][0] - b[name][0]).max() < 1e-6
        assert np.abs(a[name][1] - b[name][1]).max() < 1e-6


def test_a_killed_dask_worker_loses_no_image(tmp_path):
    images = copy_images(SAMPLE, tmp_path / "imgs")
    executor = DaskExecutor(2)
    delivered = []
    original = executor.map_unordered

    def recording(fn, items, chunk=1):
        for item, result in original(fn, items, chunk):
            delivered.append((getattr(fn, "__name__", ""), repr(item)))
            yield item, result

    executor.map_unordered = recording
    pids = list(executor.client.run(os.getpid).values())
    killed = threading.Event()

    def kill_one():
        while not any(name == "extract_file" for name, _ in delivered):
            time.sleep(0.01)
        os.kill(pids[0], signal.SIGKILL)  # mid-extraction: the rest of its units go elsewhere
        killed.set()

    threading.Thread(target=kill_one, daemon=True).start()
    try:
        ws = _run(images, tmp_path / "ws", executor=executor, until="features")
    finally:
        executor.close()
    assert killed.is_set()
    extracted = [item for name, item in delivered if name == "extract_file"]
    assert len(extracted) == len(set(extracted)) == 16  # each image's result arrived exactly once
    with ws.database(readonly=True) as db:
        assert len(db.image_ids_with_features()) == 16


def test_unreachable_scheduler_is_a_clear_error():
    import dask

    from recon import ReconError
    from recon.executor import make_executor

    # the client gives up after the connect timeout (30 s by default)
    with dask.config.set({"distributed.comm.timeouts.connect": "3s"}), pytest.raises(ReconError, match="scheduler"):
        make_executor("dask", 1, "tcp://127.0.0.1:1")
