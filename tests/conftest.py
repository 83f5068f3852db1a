"""Shared fixtures: the shared datasets (skipped with the reason when absent) and pipeline runs on them."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from recon.synthetic.datasets import shared_datasets_dir

ROOT = Path(__file__).resolve().parent.parent

SAMPLE = ROOT / "datasets" / "temple_sparse_ring"

# `make test` runs the suite in two processes (pytest-xdist, `--dist loadgroup --no-loadscope-reorder`).
# Each module is one group, so its module fixtures are computed once; modules that share
# ``pipeline_runs`` keys share one. The longest groups (a cold run on 2 cores: 172, 145, 89, 59 s)
# are handed out first, so that no process is left with a long one at the end.
SHARED_RUNS = {"tests/features/test_real_data.py": "real_sfm_runs", "tests/sfm/test_sfm_real.py": "real_sfm_runs"}
LONGEST_FIRST = ("tests/mvs/test_dense.py", "real_sfm_runs", "tests/test_faults.py", "tests/test_pipeline.py")


def pytest_collection_modifyitems(config, items):
    group = {}
    for item in items:
        module = item.path.relative_to(ROOT).as_posix()
        group[item] = SHARED_RUNS.get(module, module)
        item.add_marker(pytest.mark.xdist_group(group[item]))
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(group[item], len(rank)))  # stable: the rest keep their order


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``../shared/datasets`` or ``$RECON_DATA``; the test is skipped, with the reason, when neither exists."""
    found = shared_datasets_dir()
    if found is None:
        pytest.skip("shared datasets not found: set RECON_DATA or place them in ../shared/datasets")
    return found


def dataset(data_dir: Path, name: str) -> Path:
    path = data_dir / name
    if not path.is_dir():
        pytest.skip(f"dataset {name} not found in {data_dir}")
    return path


def run_recon(images: Path, workspace: Path, until: str = "geometry", overrides=(), workers: int = 0, **ingest):
    """Run the pipeline in-process; returns the Workspace."""
    from recon.config import load_options, set_option
    from recon.pipeline import Context, run_pipeline
    from recon.workspace import Workspace

    options = load_options("default", list(overrides))
    options.workers = workers
    for key, value in ingest.items():
        set_option(options, f"ingest.{key}", value)
    ws = Workspace(workspace)
    ws.create(images)
    log = logging.getLogger("recon.test")
    run_pipeline(Context(ws, options, log, quiet=True), until=until)
    return ws


@pytest.fixture(scope="session")
def pipeline_runs(tmp_path_factory):
    """Pipeline runs up to sfm, computed once per session for each (name, options)."""
    cache = {}

    def get(images: Path, name: str, overrides=(), **kwargs):
        key = (name, tuple(overrides), tuple(sorted(kwargs.items())))
        if key not in cache:
            ws_dir = tmp_path_factory.mktemp(name)
            cache[key] = run_recon(images, ws_dir / "ws", until="sfm", overrides=overrides, **kwargs)
        return cache[key]

    yield get
    cache.clear()


def copy_images(src: Path, dst: Path, names=None) -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        if p.suffix.lower() in (".png", ".jpg", ".jpeg") and (names is None or p.name in names):
            shutil.copy(p, dst / p.name)
    return dst


@pytest.fixture(scope="session")
def synthetic_scene(tmp_path_factory):
    """Synthetic scenes rendered once per session: ``synthetic_scene(name, n_views)`` → its folder."""
    from recon.synthetic.scenes import write_scene

    cache = {}

    def get(name: str, n_views: int | None = None) -> Path:
        key = (name, n_views)
        if key not in cache:
            cache[key] = write_scene(name, tmp_path_factory.mktemp(f"synthetic_{name}"), n_views=n_views)
        return cache[key]

    return get


def report_pictures(page: str, alt: str) -> list[np.ndarray]:
    """The pictures embedded in a report page whose alt text matches ``alt`` (a regex), as RGB arrays."""
    import base64
    import io

    from PIL import Image

    found = re.findall(rf'<img alt="{alt}"[^>]*src="data:image/[a-z]+;base64,([^"]+)"', page)
    return [np.asarray(Image.open(io.BytesIO(base64.b64decode(b))).convert("RGB")) for b in found]


def drawn_share(rgb: np.ndarray) -> tuple[float, float]:
    """(share of a render's pixels that are not background, share of it inside their bounding box)."""
    foreground = (rgb < 245).any(axis=2)
    rows, cols = np.nonzero(foreground)
    return float(foreground.mean()), float((np.ptp(rows) + 1) * (np.ptp(cols) + 1) / foreground.size)
