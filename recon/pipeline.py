"""The orchestrator: stage order, fingerprints, skip and resume, progress, ``summary.json``.

A stage is ``run(ctx) -> dict`` (counts for the summary) plus ``clear(workspace)`` that removes its
outputs. A stage's fingerprint hashes its options, the fingerprint of the stage before it and, for
ingest, the listing of the image folder: a finished stage with an unchanged fingerprint is skipped;
a changed one is cleared and rerun with everything after it; a stage that was interrupted resumes
with the same fingerprint from its last finished unit of work (image, pair).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from recon import ReconError, __version__
from recon.config import RunOptions
from recon.executor import LocalExecutor, make_executor, peak_rss_mb, reset_peak_rss
from recon.workspace import Workspace, now


@dataclass
class Context:
    """What a running stage may use; it does not choose paths or print."""

    workspace: Workspace
    options: RunOptions
    log: logging.Logger
    quiet: bool = False
    executor: LocalExecutor = field(default=None)  # or a DaskExecutor: the same interface

    def __post_init__(self):
        if self.executor is None:
            self.executor = make_executor(self.options.executor, self.options.workers, self.options.scheduler)

    def progress(self, total: int, desc: str):
        """A progress bar with ETA on stderr; silent with --quiet or when stderr is not a terminal."""
        if self.quiet or not sys.stderr.isatty():
            return _NoProgress()
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit="it", dynamic_ncols=True, leave=False)


class _NoProgress:
    """What a silent progress bar does: nothing (and no tqdm import, 0.08 s)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class Stage:
    name: str
    section: str | None  # the options section the stage reads
    run: Callable[[Context], dict]
    clear: Callable[[Workspace], None]
    extra_fingerprint: Callable[[Context], object] | None = None
    outputs: tuple[str, ...] = ()  # files (workspace-relative) it may write; those it did are recorded


def _written(stage: Stage, ws: Workspace) -> list[str]:
    return [name for name in stage.outputs if (ws.root / name).exists()]


def _lazy(module: str, name: str) -> Callable:
    """``module.name``, imported on the first call: a run up to the matches does not import SfM (0.4 s)."""

    def call(*args):
        return getattr(importlib.import_module(module), name)(*args)

    call.__qualname__ = f"{module}.{name}"
    return call


def _stages() -> list[Stage]:
    from recon import ingest, mesh, report
    from recon.features import extract, match, pairs, verify

    sfm, mvs = "recon.sfm.stage", "recon.mvs.stage"
    db = "database.db"
    return [
        Stage("ingest", "ingest", ingest.run, ingest.clear, extra_fingerprint=ingest.folder_listing,
              outputs=(db, "ingest.json")),
        Stage("features", "features", extract.run, extract.clear, outputs=(db,)),
        Stage("pairs", "pairs", pairs.run, pairs.clear, extra_fingerprint=pairs.pairs_file_digest,
              outputs=("pairs.txt",)),
        Stage("matches", "matches", match.run, match.clear, outputs=(db,)),
        Stage("geometry", "geometry", verify.run, verify.clear, outputs=(db,)),
        Stage("sfm", "sfm", _lazy(sfm, "run"), _lazy(sfm, "clear"),
              outputs=("sparse/0/images.bin", "sparse/0/points3D.bin")),
        Stage("dense", "dense", _lazy(mvs, "run"), _lazy(mvs, "clear"), outputs=("dense/views.json",)),
        Stage("fusion", "fusion", _lazy(mvs, "run_fusion"), _lazy(mvs, "clear_fusion"),
              outputs=("dense/fused.ply",)),
        Stage("mesh", "mesh", mesh.run, mesh.clear, outputs=("mesh/mesh.ply", "mesh/mesh_closed.ply")),
        Stage("export", None, mesh.run_export, mesh.clear_exports, outputs=("mesh/mesh.glb", "mesh/mesh.obj")),
        Stage("report", None, report.run, report.clear, outputs=("report.html",)),
    ]


STAGE_NAMES = [
    "ingest", "features", "pairs", "matches", "geometry", "sfm", "dense", "fusion", "mesh", "export", "report",
]


def fingerprint(stage: Stage, ctx: Context, upstream: str) -> str:
    payload = {
        "stage": stage.name,
        "options": dataclasses.asdict(ctx.options.section(stage.section)) if stage.section else None,
        "upstream": upstream,
        "extra": stage.extra_fingerprint(ctx) if stage.extra_fingerprint else None,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def setup_logging(workspace: Workspace, quiet: bool) -> logging.Logger:
    log = logging.getLogger("recon")
    log.setLevel(logging.DEBUG)
    for handler in list(log.handlers):
        log.removeHandler(handler)
        handler.close()
    workspace.root.mkdir(parents=True, exist_ok=True)
    file_handler = logging.FileHandler(workspace.log_path, encoding="utf-8")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(file_handler)
    if not quiet:
        console = logging.StreamHandler(sys.stderr)
        console.setLevel(logging.INFO)
        console.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(console)
    log.propagate = False
    return log


def run_pipeline(ctx: Context, until: str | None = None) -> dict:
    """Run the stages in order up to and including ``until``; returns the summary."""
    if until is not None and until not in STAGE_NAMES:
        raise ReconError(f"unknown stage {until!r} (stages: {', '.join(STAGE_NAMES)})")
    last = STAGE_NAMES.index(until) if until else len(STAGE_NAMES) - 1
    ws = ctx.workspace
    state = ws.read_state()
    if any(state.get(name, {}).get("status") != "done" for name in STAGE_NAMES[: last + 1]):
        ctx.executor.start()  # a stage will run: the workers start while the driver prepares it
    stages = _stages()
    summary = ws.read_summary()
    summary.update({"recon_version": __version__, "workspace": str(ws.root), "options": ctx.options.to_dict()})
    summary.setdefault("stages", {})
    try:
        _run_stages(ctx, stages[: last + 1], state, summary)
    finally:
        ctx.executor.close()
    ws.write_state(state)
    ws.write_summary(summary)
    return summary


def _run_stages(ctx: Context, stages: list[Stage], state: dict, summary: dict) -> None:
    ws, log = ctx.workspace, ctx.log
    upstream = ""
    for index, stage in enumerate(stages):
        fp = fingerprint(stage, ctx, upstream)
        record = state.get(stage.name)
        lost = [name for name in (record or {}).get("outputs", []) if not (ws.root / name).exists()]
        if lost and record["fingerprint"] == fp and record["status"] == "done":
            log.warning(f"[{stage.name}] {', '.join(lost)} missing: running it again, and the stages after it")
            record = None
        if record and record["fingerprint"] == fp and record["status"] == "done":
            log.info(f"[{stage.name}] up to date (cached)")
            summary["stages"].setdefault(stage.name, {})["status"] = "cached"
            upstream = fp
            continue
        if record is None or record["fingerprint"] != fp:
            # new inputs or options: this stage and everything after it start again (a stage with no
            # record has written nothing: the state records it before it runs)
            for later in stages[index:]:
                if later.name in state:
                    later.clear(ws)
                state.pop(later.name, None)
                summary["stages"].pop(later.name, None)
        resumed = bool(record and record["fingerprint"] == fp)
        state[stage.name] = {"fingerprint": fp, "status": "running", "started": now()}
        ws.write_state(state)
        log.info(f"[{stage.name}] {'resuming' if resumed else 'running'}")
        ctx.executor.start()  # when the state said every stage was done but options have changed
        reset_peak_rss()
        ctx.executor.worker_peak_mb = 0.0
        started, t0 = now(), time.perf_counter()
        try:
            counts = stage.run(ctx)
        except BaseException:
            summary["stages"][stage.name] = {"status": "failed", "started": started, "ended": now()}
            ws.write_summary(summary)
            raise
        wall = time.perf_counter() - t0
        state[stage.name].update(status="done", ended=now(), outputs=_written(stage, ws))
        ws.write_state(state)
        summary["stages"][stage.name] = {
            "status": "done",
            "resumed": resumed,
            "started": started,
            "ended": now(),
            "wall_s": round(wall, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "workers_peak_rss_mb": round(ctx.executor.worker_peak_mb, 1),
            "counts": counts,
            "options": dataclasses.asdict(ctx.options.section(stage.section)) if stage.section else None,
        }
        ws.write_summary(summary)
        log.info(f"[{stage.name}] done in {wall:.1f} s: " + ", ".join(f"{k}={v}" for k, v in _flat(counts)))
        upstream = fp


def _flat(counts: dict):
    for key, value in counts.items():
        if isinstance(value, (int, float, str)):
            yield key, value


def workspace_info(ws: Workspace) -> list[dict]:
    """What is in a workspace, per stage, for ``recon info``."""
    ws.require()
    state, summary = ws.read_state(), ws.read_summary()
    rows = []
    for name in STAGE_NAMES:
        entry = summary.get("stages", {}).get(name, {})
        status = state.get(name, {}).get("status") or entry.get("status") or "not run"
        rows.append(
            {
                "stage": name,
                "status": status,
                "wall_s": entry.get("wall_s"),
                "peak_rss_mb": entry.get("peak_rss_mb"),
                "counts": entry.get("counts", {}),
            }
        )
    return rows

