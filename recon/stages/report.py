"""The report stage: ``report.html`` (``recon.report``)."""

from __future__ import annotations

from recon.report import build_report


def run(ctx) -> dict:
    with ctx.progress(1, "report") as bar:
        path = build_report(ctx.workspace)
        bar.update()
    return {"report": str(path.name), "bytes": path.stat().st_size}


def clear(ws) -> None:
    ws.remove(ws.report_path)


def side_stage_digests(ctx) -> dict:
    """The report shows the COLMAP check, which no stage before it depends on."""
    return {"check": ctx.workspace.read_state().get("check", {}).get("digest")}
