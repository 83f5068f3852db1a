"""The container files, checked without a Docker engine: hadolint when installed, else structure; and
the image's entry point (`recon`) with the presets directory it is given."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

import pytest

from tests.conftest import ROOT

DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"


def test_dockerfile_structure():
    text = DOCKERFILE.read_text()
    if shutil.which("hadolint"):
        result = subprocess.run(["hadolint", str(DOCKERFILE)], capture_output=True, text=True)
        assert result.returncode == 0, result.stdout
    stages = re.findall(r"^FROM\s+(\S+)(?:\s+AS\s+(\S+))?", text, flags=re.M)
    assert len(stages) >= 2, "multi-stage build"
    assert all(":" in image and not image.endswith(":latest") for image, _ in stages), "pinned base images"
    assert "-c constraints.txt" in text, "the lock file pins the dependencies"
    assert re.search(r"^USER\s+(?!root)\S+", text, flags=re.M), "a non-root user"
    assert "libusb-1.0-0" in text and "--no-install-recommends" in text
    assert re.search(r'^ENTRYPOINT \["recon"\]', text, flags=re.M)
    for copied in re.findall(r"^COPY\s+(?!--from)(.+)\s+\S+$", text, flags=re.M):
        for path in copied.split():
            assert (ROOT / path).exists(), f"COPY {path}: not in the repository"


def test_compose_has_scheduler_two_workers_and_a_driver_on_one_volume():
    import yaml

    spec = yaml.safe_load(COMPOSE.read_text())
    services = spec["services"]
    assert services["scheduler"]["entrypoint"][:2] == ["dask", "scheduler"]
    workers = [s for s in services.values() if s.get("entrypoint", [])[:2] == ["dask", "worker"]]
    assert len(workers) == 2
    driver = services["driver"]["command"]
    assert "--executor" in driver and "dask" in driver and "tcp://scheduler:8786" in driver
    volumes = {v.split(":")[0] for s in [*workers, services["driver"]] for v in s["volumes"]}
    assert volumes == {"data"} and "data" in spec["volumes"]


def test_the_image_dask_config_keeps_worker_arrays_on_the_heap():
    import yaml

    from recon.executor import DASK_WORKER_ENV

    config = yaml.safe_load((ROOT / "docker" / "dask.yaml").read_text())
    assert config["distributed"]["nanny"]["pre-spawn-environ"] == DASK_WORKER_ENV
    assert "COPY docker/dask.yaml /etc/dask/dask.yaml" in DOCKERFILE.read_text()


def test_the_image_entry_point_runs_with_its_presets_directory(tmp_path):
    presets = tmp_path / "presets"
    shutil.copytree(ROOT / "recon" / "pipelines", presets)
    env = {**os.environ, "RECON_PRESETS": str(presets)}
    code = ("import sys; from recon.cli import main; from recon.config import available_presets; "
            "print(available_presets()); sys.exit(main(['--version']))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "'default'" in result.stdout and "recon" in result.stdout


def _docker_engine() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.skipif(not _docker_engine(), reason="no reachable Docker engine on this machine")
def test_docker_build():  # runs only where a Docker engine is available
    result = subprocess.run(["docker", "build", "-f", str(DOCKERFILE), "-t", "recon-test", str(ROOT)],
                            capture_output=True, text=True, timeout=3600)
    assert result.returncode == 0, result.stderr[-2000:]
