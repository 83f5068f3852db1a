"""The orchestrator: stage order, fingerprints, skip and resume, progress, ``summary.json``.

A stage (``recon.stages``) is ``run(ctx) -> dict`` (counts for the summary) plus ``clear(workspace)``
that removes its outputs. A stage's fingerprint hashes its options, the fingerprint and output digest
of the stage before it (side stages left out: no later stage reads the COLMAP check) and, for ingest,
the names, sizes and content hashes of the image files: a finished stage with an unchanged fingerprint
is skipped once its outputs are verified (``state.json`` holds each file's size and hash and each
table's row count); a changed one is cleared and rerun with everything after it; a stage that was
interrupted resumes with the same fingerprint from its last finished unit of work (image, pair, view).
A finished stage whose outputs were damaged since runs again (resuming where it can); when it writes
the same outputs as before, the stages after it stay valid. A stage its options disable (the check
without ``check_colmap``) is skipped and its outputs removed.

The whole run holds the workspace's exclusive lock (``Workspace.lock``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from recon import Interrupted, OptionError, __version__
from recon.config import RunOptions, validate
from recon.executor import Executor, make_executor, peak_rss_mb, reset_peak_rss
from recon.stages import STAGE_NAMES, STAGES, Stage, format_counts
from recon.workspace import Workspace, file_hash, now


@dataclass
class Context:
    """What a running stage may use; it does not choose paths or print."""

    workspace: Workspace
    options: RunOptions
    log: logging.Logger
    quiet: bool = False
    executor: Executor = field(default=None)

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


# outputs verified by size only on a cache hit (hashed when written): the bulk of a dense run
_SIZE_ONLY = ("dense/images/", "dense/stereo/")


def fingerprint(stage: Stage, ctx: Context, upstream: str) -> str:
    """A hash of the stage's options, ``upstream`` (the fingerprint and output digest of the stage before
    it) and its extra inputs: equal fingerprints mean equal inputs."""
    payload = {
        "stage": stage.name,
        "options": dataclasses.asdict(ctx.options.section(stage.section)) if stage.section else None,
        "upstream": upstream,
        "extra": stage.extra_fingerprint(ctx),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _output_files(stage: Stage, ws: Workspace) -> list[Path]:
    found = []
    for pattern in stage.outputs:
        for path in sorted(ws.root.glob(pattern)):
            if path.is_dir():
                found += sorted(p for p in path.rglob("*") if p.is_file() and not p.name.startswith("."))
            elif path.is_file():
                found.append(path)
    return found


def _record_outputs(stage: Stage, ws: Workspace) -> dict:
    """What a finished stage wrote: size and hash per file, row counts per table, and one digest of all
    of it (the next stage's fingerprint includes it)."""
    files = {p.relative_to(ws.root).as_posix(): [p.stat().st_size, file_hash(p)] for p in _output_files(stage, ws)}
    record = {"files": files}
    content = {"files": files}
    if stage.tables:
        with ws.database(readonly=True) as db:
            record["tables"] = db.table_counts(stage.tables)
            content["tables"] = db.table_digest(stage.tables)
    record["digest"] = hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]
    return record


def _damage(stage: Stage, record: dict, ws: Workspace) -> tuple[list[str], list[Path]]:
    """What no longer is as the finished stage left it: (reasons, damaged files)."""
    reasons, damaged = [], []
    for rel, (size, digest) in record.get("files", {}).items():
        path = ws.root / rel
        if not path.is_file():
            reasons.append(f"{rel} is missing")
            continue
        actual = path.stat().st_size
        if actual != size:
            reasons.append(f"{rel} has {actual} bytes, not the {size} written")
        elif not rel.startswith(_SIZE_ONLY) and file_hash(path) != digest:
            reasons.append(f"{rel} was changed or damaged (its content hash differs)")
        else:
            continue
        damaged.append(path)
    if stage.tables:
        with ws.database() as db:
            counts = db.table_counts(stage.tables)
        for table, expected in record.get("tables", {}).items():
            if counts.get(table) != expected:
                reasons.append(f"database table {table} holds {counts[table][0]} rows, not the {expected[0]} written")
    return reasons, damaged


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
    logging.raiseExceptions = False  # a log that cannot be written (full disk) must not hide the real error
    return log


def run_pipeline(ctx: Context, until: str | None = None) -> dict:
    """Run the stages in order up to and including ``until``, holding the workspace's lock; returns the
    summary."""
    if until is not None and until not in STAGE_NAMES:
        raise OptionError(f"unknown stage {until!r} (stages: {', '.join(STAGE_NAMES)})")
    validate(ctx.options)
    ws = ctx.workspace
    with ws.lock():
        return _run_locked(ctx, STAGE_NAMES.index(until) if until else len(STAGE_NAMES) - 1)


def _run_locked(ctx: Context, last: int) -> dict:
    ws, log = ctx.workspace, ctx.log
    state = ws.read_state()
    untrusted = state.pop("_untrusted", False)
    damaged_db = ws.check_database()
    if damaged_db:
        ws.notices.append(damaged_db)
    summary = ws.read_summary()
    for notice in ws.notices:
        log.warning(notice)
    ws.notices.clear()
    if any(state.get(stage.name, {}).get("status") != "done" and stage.enabled(ctx.options)
           for stage in STAGES[: last + 1]):
        ctx.executor.start()  # a stage will run: the workers start while the driver prepares it
    stages = STAGES
    if untrusted:  # nothing on disk can be vouched for: every stage starts from nothing
        for stage in stages:
            stage.clear(ws)
    summary.update({"recon_version": __version__, "workspace": str(ws.root), "options": ctx.options.to_dict()})
    summary.setdefault("stages", {})
    try:
        _run_stages(ctx, stages[: last + 1], state, summary)
    except BaseException:
        ctx.executor.close(abort=True)  # an interrupted or failed run does not wait for its workers
        raise
    finally:
        ctx.executor.close()
        _write_records(ws, state, summary)
    return summary


def _write_records(ws: Workspace, state: dict, summary: dict) -> None:
    """The final state and summary; after a failure (a full disk) the error that stopped the run matters
    more than these, which were also written as each stage ended."""
    try:
        ws.write_state(state)
        ws.write_summary(summary)
    except OSError:
        if sys.exc_info()[0] is None:
            raise


def _run_stages(ctx: Context, stages: list[Stage], state: dict, summary: dict) -> None:
    ws, log = ctx.workspace, ctx.log
    upstream = ""
    for index, stage in enumerate(stages):
        if not stage.enabled(ctx.options):
            if stage.name in state:
                stage.clear(ws)
                state.pop(stage.name)
            summary["stages"][stage.name] = {"status": "skipped"}
            continue
        fp = fingerprint(stage, ctx, upstream)
        record = state.get(stage.name)
        finished = bool(record and record["fingerprint"] == fp and record["status"] == "done")
        repair = None
        if finished:
            reasons, damaged = _damage(stage, record, ws)
            if not reasons:
                log.info(f"[{stage.name}] up to date (cached)")
                summary["stages"].setdefault(stage.name, {})["status"] = "cached"
                if not stage.side:
                    upstream = f"{fp}:{record['digest']}"
                continue
            repair = reasons
            log.warning(f"[{stage.name}] {'; '.join(reasons[:3])}{' …' if len(reasons) > 3 else ''}: running it "
                        "again (the stages after it too unless it gives the same outputs)")
            ws.remove(*damaged)
        elif record is None or record["fingerprint"] != fp:
            # new inputs or options: this stage and everything after it start again (a stage with no
            # record has written nothing: the state records it before it runs)
            for later in [stage] if stage.side else stages[index:]:
                if later.name in state:
                    later.clear(ws)
                state.pop(later.name, None)
                summary["stages"].pop(later.name, None)
        resumed = bool(record and record["fingerprint"] == fp)
        state[stage.name] = {"fingerprint": fp, "status": "running", "started": now()}
        ws.write_state(state)
        log.info(f"[{stage.name}] {'repairing' if repair else 'resuming' if resumed else 'running'}")
        ctx.executor.start()  # when the state said every stage was done but options have changed
        reset_peak_rss()
        ctx.executor.worker_peak_mb = 0.0
        started = now()
        try:
            stage.load()  # importing its module is start-up: left out of the stage's wall time
            t0 = time.perf_counter()
            counts = stage.run(ctx)
        except BaseException as exc:
            if isinstance(exc, Exception):
                exc.recon_stage = stage.name  # for the one-line message
            status = "interrupted" if isinstance(exc, (KeyboardInterrupt, Interrupted)) else "failed"
            summary["stages"][stage.name] = {"status": status, "started": started, "ended": now(),
                                             "reason": str(exc) or type(exc).__name__}
            raise
        wall = time.perf_counter() - t0
        outputs = _record_outputs(stage, ws)
        state[stage.name].update(status="done", ended=now(), **outputs)
        ws.write_state(state)
        summary["stages"][stage.name] = {
            "status": "done",
            "resumed": resumed,
            "repaired": repair,
            "started": started,
            "ended": now(),
            "wall_s": round(wall, 3),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "workers_peak_rss_mb": round(ctx.executor.worker_peak_mb, 1),
            "counts": counts,
            "options": dataclasses.asdict(ctx.options.section(stage.section)) if stage.section else None,
        }
        ws.write_summary(summary)
        log.info(f"[{stage.name}] done in {wall:.1f} s: {format_counts(counts)}")
        if repair and outputs["digest"] == record["digest"]:
            log.info(f"[{stage.name}] repaired: the same outputs as before, so the stages after it stay valid")
        if not stage.side:
            upstream = f"{fp}:{outputs['digest']}"
