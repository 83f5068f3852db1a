"""The HTML report (opened in headless Chromium where installed) and ``recon view``."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
import pytest

from recon.cli import main
from recon.report import SECTIONS
from tests.conftest import SAMPLE, copy_images, drawn_share, report_pictures, run_recon

FIVE = [f"templeSR000{i}.png" for i in range(1, 6)]


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    imgs = copy_images(SAMPLE, tmp / "imgs", FIVE)
    return run_recon(imgs, tmp / "ws", until="report", overrides=["dense.max_image_size=240"])


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("headless Chromium is not installed (Debian package chromium; .ci/run installs it)")


def test_report_is_self_contained_with_every_section(small_run):
    page = (small_run.root / "report.html").read_text()
    for key in SECTIONS:
        assert f'<section id="{key}">' in page
    assert not re.search(r"""(src|href)=["']https?://""", page)  # nothing fetched from the network
    assert page.count("data:image/png;base64,") >= 8
    # no stage shown as running or interrupted: the report's own row says it is being written
    assert ">interrupted<" not in page and ">running<" not in page and ">writing this page<" in page
    # the intrinsics ingest started from beside SfM's (the temple's guess 768 px moves to about 1 500)
    assert "prior focal px" in page and ">768<" in page


def test_report_renders_are_framed_on_the_object_and_images_have_thumbnails(small_run):
    """Every render panel is framed on the reconstruction, not on the camera ring: what is drawn spans at
    least half of the panel (its bounding box; measured 0.74–0.95 on this 5-view run, whose 240 px mesh
    is in fragments: ``tests/mvs/test_dense.py`` checks the pixels a whole mesh covers). Each used image
    has a thumbnail, each depth map a colour bar (the figure is wider than the 4:3 map)."""
    page = (small_run.root / "report.html").read_text()
    for alt in ("mesh render", "fused cloud render", "sparse model render"):
        panels = report_pictures(page, alt)
        assert len(panels) == 2, alt
        for rgb in panels:
            assert drawn_share(rgb)[1] >= 0.5, (alt, drawn_share(rgb))
    for name in FIVE:
        assert re.search(rf'<img alt="{name}"[^>]*src="data:image/jpeg;base64,', page), name
    depth = report_pictures(page, r"depth [^\"]+")
    assert depth and all(d.shape[1] / d.shape[0] > 4 / 3 + 0.3 for d in depth)


def test_the_temple_glb_has_the_cameras_up_along_y(small_run):
    """On the temple (a black background: no ground plane), the files' frame comes from the cameras: their
    mean up vector, taken into mesh.glb's frame, is within 10° of +Y."""
    import json

    import pycolmap

    from recon.eval.poses import poses_of

    record = json.loads((small_run.root / "mesh" / "transform.json").read_text())
    assert record["up_from"] == "cameras"
    T = np.array(record["T"])
    rotations = [R for R, _ in poses_of(pycolmap.Reconstruction(str(small_run.root / "sparse" / "0"))).values()]
    mean_up = T[:3, :3] @ -np.mean([R[1] for R in rotations], axis=0)
    assert np.degrees(np.arccos(mean_up[1] / np.linalg.norm(mean_up))) < 10


def test_report_renders_in_headless_chromium(small_run, tmp_path):
    browser = _chromium()
    url = (small_run.root / "report.html").as_uri()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader"]
    dom = subprocess.run([browser, *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120).stdout
    for key in SECTIONS:
        assert f'id="{key}"' in dom
    drawn = re.search(r'data-viewer-pixels="(\d+)"', dom)
    assert drawn and int(drawn.group(1)) > 1000  # the 3D view drew the model
    # with WebGL2 (Chromium's software renderer here) it shows the textured mesh, else the points
    assert 'data-viewer-mode="textured mesh"' in dom
    shot = tmp_path / "report.png"
    subprocess.run([browser, *flags, "--window-size=1200,4000", f"--screenshot={shot}", url], capture_output=True,
                   timeout=120)
    from PIL import Image

    image = Image.open(shot).convert("L")
    assert image.size == (1200, 4000) and len(np.unique(np.asarray(image))) > 50


def test_report_command_and_view_screenshot(small_run, tmp_path, capsys):
    assert main(["report", str(small_run.root), "--gt", str(SAMPLE / "templeSR_par.txt")]) == 0
    assert "AUC@1/5/10" in (small_run.root / "report.html").read_text()
    for what in ("sparse", "dense", "mesh"):
        out = tmp_path / f"{what}.png"
        assert main(["view", str(small_run.root), "--what", what, "--screenshot", str(out)]) == 0
        from PIL import Image

        assert len(np.unique(np.asarray(Image.open(out).convert("L")))) > 10
    capsys.readouterr()
