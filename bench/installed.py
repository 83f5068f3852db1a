"""Benchmarks time recon as an installed package runs: with its modules' bytecode compiled, as pip
compiles it on install. Without it, every process started with PYTHONDONTWRITEBYTECODE set (as on our
CI machines) compiles each module again, the driver and every worker: 0.3–0.5 s of a 2 s run."""

from __future__ import annotations

import compileall
from pathlib import Path


def compile_recon() -> None:
    compileall.compile_dir(Path(__file__).resolve().parent.parent / "recon", quiet=1)
