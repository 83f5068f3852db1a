"""The pipeline's stages, one module each, in the order data flows:

    ingest → features → pairs → matches → geometry → sfm → (check) → dense → fusion → mesh → export → texture
    → report

A stage module is the only code that sees the run's ``Context`` and ``Workspace``: ``run(ctx) -> dict``
loads its inputs through the workspace, calls the core (arrays and typed objects in and out, no paths),
writes its outputs atomically and returns counts for the summary; ``clear(workspace)`` removes what it
wrote; an optional ``start_up()`` loads compiled code before the stage's timer starts. The orchestrator
(``recon.pipeline``) owns order, fingerprints, caching and resuming. A stage module is imported only
when its stage is first called.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Stage:
    """A stage: its options section and the module ``recon.stages.<name>`` holding ``run`` and ``clear``."""

    name: str
    section: str | None  # the options section the stage reads
    extra_fingerprint_name: str | None = None  # a function of the context: inputs the options do not say
    outputs: tuple[str, ...] = ()  # workspace-relative files, folders or globs it writes
    tables: tuple[str, ...] = ()  # database tables it writes
    enabled_name: str | None = None  # a function of the options: False skips the stage
    side: bool = False  # no later stage reads its outputs: their fingerprints leave it out

    def _function(self, name: str) -> Callable:
        return getattr(importlib.import_module(f"recon.stages.{self.name}"), name)

    def load(self) -> None:
        """Import the stage's module and run its ``start_up()`` where it has one (loading compiled code):
        start-up, which the stage's wall time leaves out."""
        start_up = getattr(importlib.import_module(f"recon.stages.{self.name}"), "start_up", None)
        if start_up is not None:
            start_up()

    def run(self, ctx) -> dict:
        return self._function("run")(ctx)

    def clear(self, ws) -> None:
        self._function("clear")(ws)

    def extra_fingerprint(self, ctx):
        return self._function(self.extra_fingerprint_name)(ctx) if self.extra_fingerprint_name else None

    def enabled(self, options) -> bool:
        return self._function(self.enabled_name)(options) if self.enabled_name else True


STAGES = [
    Stage("ingest", "ingest", extra_fingerprint_name="folder_listing", outputs=("ingest.json",),
          tables=("cameras", "images")),
    Stage("features", "features", tables=("keypoints", "descriptors")),
    Stage("pairs", "pairs", extra_fingerprint_name="pairs_file_digest", outputs=("pairs.txt",)),
    Stage("matches", "matches", tables=("matches",)),
    Stage("geometry", "geometry", tables=("two_view_geometries", "cameras")),
    Stage("sfm", "sfm", outputs=("sparse",)),
    Stage("check", None, extra_fingerprint_name="check_inputs", outputs=("check",), enabled_name="enabled",
          side=True),
    Stage("dense", "dense", outputs=("dense/views.json", "dense/images", "dense/stereo")),
    Stage("fusion", "fusion", outputs=("dense/fused.ply", "dense/fused_model*.ply", "dense/parts.json")),
    Stage("mesh", "mesh", outputs=("mesh/mesh.ply", "mesh/mesh_closed.ply")),
    Stage("export", "export", outputs=("mesh/mesh.glb", "mesh/mesh.obj", "mesh/transform.json")),
    Stage("texture", "texture", outputs=("mesh/textured.glb", "mesh/textured.obj", "mesh/textured.mtl",
                                         "mesh/textured_*"), enabled_name="enabled"),
    Stage("report", None, extra_fingerprint_name="side_stage_digests", outputs=("report.html",)),
]
STAGE_NAMES = [stage.name for stage in STAGES]


def format_counts(counts: dict, number: Callable[[object], str] = str) -> str:
    """A stage's scalar counts as ``key=value, ...`` (lists and tables left to summary.json)."""
    return ", ".join(f"{k}={number(v)}" for k, v in counts.items() if isinstance(v, (int, float, str)))
