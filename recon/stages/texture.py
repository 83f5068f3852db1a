"""The texture stage: ``mesh/mesh.ply`` decimated to ``texture.target_faces`` and textured from the
undistorted images of the dense stage (``recon.mesh.texture``), written in the frame of the GLB and OBJ
files (``mesh/transform.json``, from the export stage): ``mesh/textured.glb`` (atlases embedded) and
``mesh/textured.obj`` with ``textured.mtl`` and the atlases ``textured_N.jpg``."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.io.atomic import read_json
from recon.io.ply import read_mesh, unit_normals
from recon.io.textured import write_textured_glb, write_textured_obj
from recon.mesh import decimate
from recon.mesh.texture import TextureView, texture_mesh


def enabled(options) -> bool:
    return options.texture.enabled


def clear(ws) -> None:
    ws.remove(*ws.mesh_dir.glob("textured*"))


def load_texture_views(ws) -> list[TextureView]:
    """The undistorted views of model 0 (the mesh's frame), from ``dense/views.json``; each reads its
    image when texturing needs it."""
    record = read_json(ws.views_path)
    if record is None:
        raise ReconError(f"{ws.views_path}: missing; run the dense stage first")
    views = []
    for v in record:
        if str(v.get("part", "0")).split(".")[0] != "0":
            continue
        path = ws.dense_images_dir / f"{Path(v['name']).stem}.png"
        if not path.is_file():
            raise ReconError(f"{path}: missing; run the dense stage again")
        views.append(TextureView(np.array(v["K"]), np.array(v["R"]), np.array(v["t"]), int(v["width"]),
                                 int(v["height"]), partial(_read_rgb, path)))
    if not views:
        raise ReconError(f"{ws.views_path}: no view of model 0 to texture from")
    return views


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ReconError(f"{path}: cannot be read")
    return bgr[..., ::-1].copy()


def run(ctx) -> dict:
    import trimesh

    ws, opts = ctx.workspace, ctx.options.texture
    mesh = read_mesh(ws.mesh_path)
    colors = getattr(mesh.visual, "vertex_colors", None)
    colors = np.asarray(colors)[:, :3] if colors is not None and len(colors) == len(mesh.vertices) else None
    vertices, faces, colors = decimate(np.asarray(mesh.vertices), np.asarray(mesh.faces), colors, opts.target_faces)
    with ctx.progress(1, "texture") as bar:
        textured = texture_mesh(vertices, faces, colors, load_texture_views(ws), opts.atlas_size, opts.smoothness,
                                opts.padding, opts.level_exposure, opts.level_seams)
        bar.update()
    record = read_json(ws.transform_path)
    T = np.array(record["T"]) if record else np.eye(4)
    normals = unit_normals(trimesh.Trimesh(vertices, faces, process=False).vertex_normals[textured.source_vertex]
                           @ T[:3, :3].T)
    points = textured.vertices @ T[:3, :3].T + T[:3, 3]
    jpeg = opts.image_format == "jpg"
    suffix, flags = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, opts.jpeg_quality]) if jpeg else (".png", [])
    atlases = [cv2.imencode(suffix, atlas[..., ::-1], flags)[1].tobytes() for atlas in textured.atlases]
    args = (points, normals, textured.uv, textured.faces, textured.face_atlas, atlases)
    write_textured_glb(ws.mesh_dir / "textured.glb", *args)
    write_textured_obj(ws.mesh_dir / "textured.obj", *args)
    return {**textured.stats, "decimated_from": len(mesh.faces),
            "glb_bytes": (ws.mesh_dir / "textured.glb").stat().st_size}
