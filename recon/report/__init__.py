"""``WORKSPACE/report.html``: one self-contained page (pictures embedded, no network) of what a run
did: stage timings and memory, images used and rejected, keypoints, the match graph, the sparse
model (renders with camera frustums, reprojection-error and track-length histograms, per-model
statistics), the COLMAP comparison, depth and confidence maps, the fused cloud and the mesh, pose
evaluation when ground truth is given, and an interactive 3D view (our own canvas viewer).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

from recon.io.atomic import read_json, write_text

SECTIONS = ("overview", "images", "features", "matches", "sparse", "check", "depth", "dense", "mesh",
            "evaluation", "viewer")


class _Html(str):
    """A table cell that is already HTML (not escaped)."""


def _img(data: bytes, alt: str, width: int | None = None, mime: str = "image/png", css_class: str = "") -> str:
    size = f' width="{width}"' if width else ""
    kind = f' class="{css_class}"' if css_class else ""
    return (f'<img alt="{html.escape(alt)}"{size}{kind} '
            f'src="data:{mime};base64,{base64.b64encode(data).decode()}">')


def _table(header: list[str], rows: list[list]) -> str:
    def cell(c):
        return c if isinstance(c, _Html) else html.escape(str(c))

    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _section(key: str, title: str, body: str) -> str:
    return f'<section id="{key}"><h2>{html.escape(title)}</h2>{body}</section>'


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return "" if v is None else str(v)


def _overview(ws, summary) -> str:
    from recon.stages import format_counts
    from recon.workspace import workspace_info

    rows = []
    for r in workspace_info(ws):
        counts = format_counts(r["counts"], _fmt)
        status = "writing this page" if r["stage"] == "report" and r["status"] == "running" else r["status"]
        rows.append([r["stage"], status, _fmt(r["wall_s"]), _fmt(r["peak_rss_mb"]), counts])
    meta = read_json(ws.meta_path) or {}
    return (f"<p>Images: {html.escape(str(meta.get('images_dir', '')))} — recon {html.escape(str(summary.get('recon_version', '')))}</p>"
            + _table(["stage", "status", "wall s", "peak MiB", "counts"], rows))


def _images(ws) -> str:
    ingest = read_json(ws.ingest_path) or {}
    used = ingest.get("images", [])
    rows = [[_thumbnail(ws.images_dir / i["name"]), i.get("name"), f"{i.get('width')}×{i.get('height')}",
             i.get("camera_id"), "used"] for i in used]
    rejected = ingest.get("rejected", {})
    items = rejected.items() if isinstance(rejected, dict) else [(r.get("name"), r.get("reason")) for r in rejected]
    rows += [["", name, "", "", f"rejected: {reason}"] for name, reason in items]
    return (f"<p>{len(used)} used, {len(rows) - len(used)} rejected.</p>"
            + _table(["", "image", "size", "camera", "status"], rows))


def _thumbnail(path: Path, size: int = 96) -> _Html:
    """A small JPEG of an image as the model sees it (EXIF orientation applied), or nothing if unreadable."""
    import cv2

    from recon.io.images import thumbnail

    try:
        rgb = thumbnail(path, size)
    except (OSError, ValueError):
        return _Html("")
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 80])
    return _Html(_img(jpeg.tobytes(), path.name, mime="image/jpeg") if ok else "")


def _features_and_matches(ws) -> tuple[str, str]:
    from recon.report.render import figure_png

    if not ws.database_path.exists():
        return "<p>No database.</p>", "<p>No database.</p>"
    with ws.database(readonly=True) as db:
        images = {im.image_id: im.name for im in db.images()}
        keypoints = db.num_keypoints()
        geometries = db.two_view_geometries()
    names = [images[i] for i in sorted(images)]
    counts = [keypoints.get(i, 0) for i in sorted(images)]

    def bars(ax):
        ax.bar(range(len(counts)), counts, color="#4472c4")
        ax.set_xlabel("image")
        ax.set_ylabel("keypoints")
        if len(names) <= 30:
            ax.set_xticks(range(len(names)), names, rotation=90, fontsize=6)

    features = _img(figure_png(bars), "keypoints per image")
    ids = sorted(images)
    angle = {i: 2 * np.pi * k / max(len(ids), 1) for k, i in enumerate(ids)}
    edges = [(a, b, len(g.inliers)) for (a, b), g in geometries.items() if g.inliers is not None and len(g.inliers)]

    def graph(ax):
        top = max((n for *_, n in edges), default=1)
        for a, b, n in edges:
            ax.plot([np.cos(angle[a]), np.cos(angle[b])], [np.sin(angle[a]), np.sin(angle[b])],
                    color="#2f5597", alpha=0.25 + 0.75 * n / top, linewidth=0.3 + 2.5 * n / top)
        ax.scatter([np.cos(angle[i]) for i in ids], [np.sin(angle[i]) for i in ids], s=25, color="#c00000", zorder=3)
        if len(ids) <= 40:
            for i in ids:
                ax.annotate(images[i], (1.08 * np.cos(angle[i]), 1.08 * np.sin(angle[i])), fontsize=6, ha="center")
        ax.set_aspect("equal")
        ax.axis("off")

    inliers = [n for *_, n in edges]
    text = (f"<p>{len(edges)} verified pairs; inliers per pair median {np.median(inliers):.0f}, "
            f"p10 {np.percentile(inliers, 10):.0f}.</p>" if inliers else "<p>No verified pair.</p>")
    return features, text + _img(figure_png(graph, size=(6.4, 6.4)), "match graph")


def _cameras(rec) -> list:
    out = []
    for image in rec.images.values():
        if image.has_pose:
            cam = rec.cameras[image.camera_id]
            pose = image.cam_from_world()
            out.append((pose.rotation.matrix(), np.asarray(pose.translation), cam.calibration_matrix(),
                        cam.width, cam.height))
    return out


def _scene_up(ws) -> np.ndarray | None:
    """The SfM direction the GLB and OBJ files have up (``mesh/transform.json``), if exported."""
    record = read_json(ws.transform_path)
    return np.array(record["up_sfm"]) if record and "up_sfm" in record else None


def _sparse(ws, summary) -> tuple[str, object]:
    import pycolmap

    from recon.report.render import figure_png, render

    model = ws.model_dir(0)
    if not model.is_dir():
        return "<p>No sparse model.</p>", None
    rec = pycolmap.Reconstruction(str(model))
    pts = np.array([p.xyz for p in rec.points3D.values()]) if rec.num_points3D() else np.zeros((0, 3))
    cols = np.array([p.color for p in rec.points3D.values()]) if rec.num_points3D() else None
    errors = [p.error for p in rec.points3D.values()]
    tracks = [p.track.length() for p in rec.points3D.values()]
    stats = summary.get("stages", {}).get("sfm", {}).get("counts", {}).get("model_statistics", [])
    rows = [[s["model"], s["registered_images"], s["points"], _fmt(s["mean_track_length"]),
             _fmt(s["mean_reprojection_error"]), _fmt(s.get("ba_seconds"))] for s in stats]
    body = _table(["model", "images", "points", "mean track", "mean reproj px", "BA s"], rows)
    body += _intrinsics(ws, rec)
    unregistered = summary.get("stages", {}).get("sfm", {}).get("counts", {}).get("unregistered", {})
    if unregistered:
        body += "<p>Not registered:</p>" + _table(["image", "reason"], [[k, v] for k, v in unregistered.items()])
    renders = render(pts, cols, cameras=_cameras(rec), up=_scene_up(ws))
    body += "".join(_img(png, "sparse model render") for png in renders)
    body += _img(figure_png(lambda ax: (ax.hist(errors, bins=40, color="#4472c4"), ax.set_xlabel("reprojection error (px)"),
                                        ax.set_ylabel("points"))), "reprojection error histogram", 480)
    body += _img(figure_png(lambda ax: (ax.hist(tracks, bins=range(2, max(tracks, default=2) + 2), color="#70ad47"),
                                        ax.set_xlabel("track length"), ax.set_ylabel("points"))),
                 "track length histogram", 480)
    return body, rec


def _intrinsics(ws, rec) -> str:
    """Each camera's intrinsics as ingest set them (the prior) beside those SfM refined."""
    priors = {c["camera_id"]: c for c in (read_json(ws.ingest_path) or {}).get("cameras", [])}
    rows = []
    for camera_id, cam in sorted(rec.cameras.items()):
        prior = priors.get(camera_id, {})
        before = prior.get("params")
        rows.append([camera_id, cam.model.name, f"{cam.width}×{cam.height}",
                     _fmt(before[0]) if before else "", "trusted" if prior.get("prior_focal_length") else "guess",
                     _fmt(float(cam.params[0])), ", ".join(_fmt(float(v)) for v in cam.params)])
    return "<p>Intrinsics: the focal ingest started from and the parameters SfM refined.</p>" + _table(
        ["camera", "model", "size", "prior focal px", "prior", "refined focal px", "refined parameters"], rows)


def _check(ws) -> str:
    record = read_json(ws.check_dir / "colmap.json")
    if record is None:
        return "<p>Not run (<code>recon check-colmap WORKSPACE</code>, or <code>check_colmap = true</code>).</p>"
    from recon.stages.check import SIDES, format_table

    sides = tuple(s for s in SIDES if s in record)
    return f"<pre>{html.escape(format_table(record, sides))}</pre>"


def _depth(ws) -> str:
    from recon.io.maps import read_colmap_array

    views = read_json(ws.views_path)
    if not views:
        return "<p>No depth maps.</p>"
    cells = []
    for v in views[:: max(1, len(views) // 8)][:8]:
        path = ws.depth_map_path(v["name"])
        conf = ws.confidence_path(v["name"])
        if not path.exists():
            continue
        depth = read_colmap_array(path)
        pictures = [_map_figure(np.where(depth > 0, depth, np.nan), *v["depth_range"], "depth (model units)",
                                f"depth {v['name']}")]
        if conf.exists():
            pictures.append(_map_figure(read_colmap_array(conf), 0, 1, "NCC", f"confidence {v['name']}"))
        cells.append(f"<figure>{''.join(pictures)}<figcaption>{html.escape(v['name'])}</figcaption></figure>")
    return "".join(cells) or "<p>No depth maps.</p>"


def _map_figure(values: np.ndarray, lo: float, hi: float, label: str, alt: str) -> str:
    """A map in the turbo colours from ``lo`` to ``hi`` with its colour bar (unknown pixels black)."""
    from recon.report.render import figure_png

    def draw(ax):
        ax.set_facecolor("black")
        shown = ax.imshow(values, cmap="turbo", vmin=lo, vmax=hi, interpolation="nearest")
        ax.figure.colorbar(shown, ax=ax, label=label, fraction=0.04, pad=0.02)
        ax.axis("off")

    aspect = values.shape[1] / max(values.shape[0], 1)
    return _img(figure_png(draw, size=(2.0 * aspect + 0.9, 2.0)), alt)


def _dense_and_mesh(ws, rec) -> tuple[str, str, tuple]:
    from recon.io.ply import read_point_cloud
    from recon.report.render import render

    cams = _cameras(rec) if rec is not None else []
    fused = ws.fused_path
    viewer = None
    if fused.exists():
        cloud = read_point_cloud(fused)
        pick = np.random.default_rng(0).choice(len(cloud), min(len(cloud), 60_000), replace=False)
        dense = (f"<p>{len(cloud)} fused points.</p>"
                 + "".join(_img(p, "fused cloud render") for p in render(cloud.points[pick], cloud.colors[pick],
                                                                        cameras=cams, up=_scene_up(ws))))
        viewer = (cloud.points[pick], cloud.colors[pick])
    else:
        dense = "<p>No fused cloud.</p>"
    mesh_path = ws.mesh_path
    if mesh_path.exists():
        from recon.io.ply import read_mesh

        mesh = read_mesh(mesh_path)
        text = f"<p>{len(mesh.vertices)} vertices, {len(mesh.faces)} faces, watertight: {mesh.is_watertight}.</p>"
        meshes = text + "".join(_img(p, "mesh render") for p in render(mesh=mesh, cameras=cams, up=_scene_up(ws)))
    else:
        meshes = "<p>No mesh.</p>"
    if viewer is None and rec is not None and rec.num_points3D():
        viewer = (np.array([p.xyz for p in rec.points3D.values()]), np.array([p.color for p in rec.points3D.values()]))
    centres = np.array([-R.T @ t for R, t, *_ in cams]) if cams else np.zeros((0, 3))
    return dense, meshes, (viewer, centres)


def _evaluation(ws, gt: Path | None) -> str:
    if gt is None:
        return "<p>No ground truth given (<code>recon report WORKSPACE --gt CAMERAS</code>).</p>"
    from recon.eval.poses import evaluate_poses, read_colmap_poses, read_gt_poses

    m = evaluate_poses(read_colmap_poses(ws.model_dir(0)), read_gt_poses(gt))
    rows = [["registered", f"{m['n_registered']}/{m['n_gt']}"], ["AUC@1/5/10", f"{m['auc1']:.1f} / {m['auc5']:.1f} / {m['auc10']:.1f}"],
            ["rotation error median / max (°)", f"{m['rot_err_deg_median']:.3f} / {m['rot_err_deg_max']:.3f}"],
            ["centre error median (relative)", f"{m['pos_err_rel_median']:.4f}"]]
    return f"<p>Poses against {html.escape(str(gt))}.</p>" + _table(["metric", "value"], rows)


def _viewer_frame(ws, rec, points: np.ndarray) -> np.ndarray:
    """4×4 X_view = T X_sfm: the GLB files' Y-up frame (``mesh/transform.json``), or, before the export
    stage, the frame it would write (``stages.export.output_frame``)."""
    from recon.stages.export import output_frame

    record = read_json(ws.transform_path)
    if record:
        return np.array(record["T"])
    if rec is None or not _cameras(rec):
        return np.eye(4)
    return output_frame(ws, points, "auto")[0]


def _textured_mesh(path: Path, max_atlas: int = 2048):
    """The textured mesh of ``textured.glb`` (its Y-up frame) cut into chunks of at most 65 536 vertices:
    (vertices, uv, 16-bit faces of each chunk's own vertices, chunks [atlas, first vertex, first index,
    index count], atlas JPEGs reduced to ``max_atlas`` px)."""
    import cv2
    import trimesh

    scene = trimesh.load(path, force="scene")
    vertices, uv, faces, chunks, atlases = [], [], [], [], []
    first_vertex = first_index = 0
    for geometry in scene.dump():
        texture = getattr(getattr(geometry.visual, "material", None), "baseColorTexture", None)
        if texture is None or getattr(geometry.visual, "uv", None) is None:
            continue
        rgb = np.asarray(texture.convert("RGB"))
        scale = max_atlas / max(rgb.shape[:2])
        if scale < 1:
            rgb = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 85])
        atlases.append(jpeg.tobytes())
        f = np.asarray(geometry.faces)
        order = np.argsort(f.min(axis=1), kind="stable")  # faces of one chart together: few vertices shared
        for part in np.array_split(order, max(1, -(-len(f) // 21_000))):  # ≤ 63 000 vertices a chunk
            used, local = np.unique(f[part], return_inverse=True)
            vertices.append(np.asarray(geometry.vertices)[used])
            uv.append(np.asarray(geometry.visual.uv)[used])
            faces.append(local.reshape(-1, 3).astype("<u2"))
            chunks.append([len(atlases) - 1, first_vertex, first_index, 3 * len(part)])
            first_vertex, first_index = first_vertex + len(used), first_index + 3 * len(part)
    if not atlases:
        return None
    return np.concatenate(vertices), np.concatenate(uv), np.concatenate(faces), chunks, atlases


def _viewer(ws, rec, data) -> str:
    import json

    (points, colors), centres = data if data[0] is not None else ((None, None), data[1])
    if points is None:
        return "<p>Nothing to show.</p>"
    T = _viewer_frame(ws, rec, points)
    points = points @ T[:3, :3].T + T[:3, 3]
    textured = _textured_mesh(ws.mesh_dir / "textured.glb") if (ws.mesh_dir / "textured.glb").exists() else None
    shape = textured[0] if textured is not None else points
    centre = np.median(shape, axis=0)
    scale = float(np.percentile(np.linalg.norm(shape - centre, axis=1), 95)) or 1.0

    def b64(a):
        return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode()

    def unit(xyz):
        return ((np.asarray(xyz).reshape(-1, 3) - centre) / scale).astype("<f4")

    cams = unit(centres @ T[:3, :3].T + T[:3, 3]) if len(centres) else np.zeros((0, 3), "<f4")
    if textured is not None:  # the points are only the fallback: a sample is enough
        pick = np.random.default_rng(0).choice(len(points), min(len(points), 20_000), replace=False)
        points, colors = points[pick], colors[pick]
    attributes = f'data-xyz="{b64(unit(points))}" data-rgb="{b64(colors.astype(np.uint8))}" data-cams="{b64(cams)}"'
    atlases, what = "", f"{len(points)} points"
    if textured is not None:
        vertices, uv, faces, chunks, jpegs = textured
        xyz = unit(vertices)
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        quantised = np.round((xyz - lo) / np.maximum(hi - lo, 1e-9) * 65535).astype("<u2")
        box = html.escape(json.dumps([*map(float, lo), *map(float, hi)]))
        attributes += (f' data-mesh-xyz="{b64(quantised)}" data-mesh-box="{box}"'
                       f' data-mesh-uv="{b64(np.round(np.clip(uv, 0, 1) * 65535).astype("<u2"))}"'
                       f' data-mesh-index="{b64(faces)}" data-mesh-chunks="{html.escape(json.dumps(chunks))}"')
        atlases = "".join(_img(j, "texture atlas", mime="image/jpeg", css_class="viewer-atlas") for j in jpegs)
        what = f"the textured mesh, {len(faces)} faces (without WebGL2: {len(points)} points)"
    script = (Path(__file__).with_name("viewer.js")).read_text()
    return (f'<p>Drag to orbit, scroll to zoom: {what}, cameras in red, Y up.</p>'
            f'<canvas id="viewer-canvas" width="800" height="600"></canvas>'
            f'<div id="viewer-data" {attributes}></div><div style="display:none">{atlases}</div>'
            f'<script>{script}</script>')


STYLE = """body{font-family:sans-serif;margin:2em;max-width:1100px}table{border-collapse:collapse;font-size:13px}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:left}section{margin-bottom:2em}figure{display:inline-block;margin:4px}
img{margin:4px;border:1px solid #eee}pre{background:#f6f6f6;padding:8px;font-size:12px;overflow-x:auto}
canvas{border:1px solid #ccc}"""


def build_report(ws, gt: Path | None = None) -> Path:
    """Write ``WORKSPACE/report.html`` and return its path."""
    summary = ws.read_summary(repair=False)
    sparse, rec = _sparse(ws, summary)
    features, matches = _features_and_matches(ws)
    dense, mesh, viewer_data = _dense_and_mesh(ws, rec)
    parts = {
        "overview": ("Run overview", _overview(ws, summary)),
        "images": ("Images", _images(ws)),
        "features": ("Keypoints per image", features),
        "matches": ("Match graph", matches),
        "sparse": ("Sparse model", sparse),
        "check": ("COLMAP comparison", _check(ws)),
        "depth": ("Depth and confidence maps", _depth(ws)),
        "dense": ("Fused cloud", dense),
        "mesh": ("Mesh", mesh),
        "evaluation": ("Evaluation", _evaluation(ws, gt)),
        "viewer": ("3D view", _viewer(ws, rec, viewer_data)),
    }
    body = "".join(_section(k, *parts[k]) for k in SECTIONS)
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>recon report</title><style>{STYLE}</style>"
            f"</head><body><h1>recon report</h1>{body}</body></html>")
    out = ws.report_path
    write_text(out, page)
    return out
