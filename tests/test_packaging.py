"""recon as a user installs it: a wheel (not the editable checkout), run from another folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.conftest import ROOT, SAMPLE


def test_a_wheel_install_runs_a_preset_from_another_folder(tmp_path):
    wheels = tmp_path / "wheels"
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(ROOT)],
                           capture_output=True, text=True)
    assert built.returncode == 0, built.stderr[-2000:]
    (wheel,) = wheels.glob("recon-*.whl")
    site = tmp_path / "site"
    installed = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site),
                                str(wheel)], capture_output=True, text=True)
    assert installed.returncode == 0, installed.stderr[-2000:]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    # the installed copy comes first on the path; the dependencies come from this environment
    env = {**os.environ, "PYTHONPATH": str(site)}

    def recon(*args):
        return subprocess.run([sys.executable, "-m", "recon", *map(str, args)], cwd=elsewhere, env=env,
                              capture_output=True, text=True)

    where = subprocess.run([sys.executable, "-c", "import recon; print(recon.__file__)"], cwd=elsewhere, env=env,
                           capture_output=True, text=True)
    assert where.stdout.startswith(str(site)), where.stdout
    result = recon("run", SAMPLE, "-o", "out", "--preset", "fast", "--until", "sfm", "--quiet")
    assert result.returncode == 0, result.stderr
    summary = json.loads((elsewhere / "out" / "summary.json").read_text())
    assert summary["options"]["features"]["max_num_features"] == 4096  # the fast preset, from the wheel
    report = recon("report", "out")  # the 3D viewer's script is package data too
    assert report.returncode == 0, report.stderr
    assert "<canvas" in (elsewhere / "out" / "report.html").read_text()
