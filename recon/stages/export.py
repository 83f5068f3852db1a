"""The export stage (``mesh/mesh.glb`` and ``mesh/mesh.obj`` beside ``mesh/mesh.ply``) and ``recon export``:
a workspace's results in one format, into an output folder.

    colmap      OUT/sparse/0/{cameras,images,points3D,...}.bin (``--text``: .txt) of ``sparse/0``, the layout
                COLMAP, nerfstudio and 3DGS read, and OUT/images/ as the model sees them (EXIF rotation
                applied: COLMAP ignores it)
    colmap-dense  COLMAP's undistorted workspace (OUT/images, OUT/sparse with PINHOLE cameras, OUT/stereo),
                as ``colmap image_undistorter`` writes it (pycolmap's, cropped to valid pixels: no black
                border), from the images as the model sees them: what OpenMVS's InterfaceCOLMAP, 3DGS and
                COLMAP's patch_match_stereo read
    ply         OUT/fused.ply (the dense cloud), or OUT/sparse.ply (sparse points) without a dense run
    glb | obj   OUT/mesh.glb | OUT/mesh.obj from ``mesh/mesh.ply``, Y up (glTF's frame, ``export.up``), with
                vertex normals; the GLB with vertex colours (OBJ has no standard for them)
    nerfstudio  OUT/transforms.json and OUT/images/*.png: the registered images undistorted to PINHOLE
                (longest side ≤ ``max_size`` px; 0 keeps the size), poses from ``sparse/0``, the sparse
                points OUT/sparse_pc.ply (``ply_file_path``), the dense depth maps as OUT/depths/*
                (``depth_file_path``), and OUT/images_N/, OUT/depths_N/ downscaled 2, 4 and 8 times
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from recon import ReconError
from recon.io.atomic import read_json, write_json
from recon.io.ply import read_mesh, write_mesh

FORMATS = ("colmap", "colmap-dense", "ply", "glb", "obj", "nerfstudio")


def _model(ws):
    import pycolmap

    model = ws.model_dir(0)
    if not (model / "images.bin").exists():
        raise ReconError(f"{model}: no sparse model in this workspace (run `recon sfm` first)")
    return pycolmap.Reconstruction(str(model))


def export(root: Path, fmt: str, out: Path, text: bool = False, max_size: int = 0) -> list[Path]:
    """Write ``fmt`` of workspace ``root`` into folder ``out``; returns the files written."""
    from recon.io.colmap_model import write_reconstruction
    from recon.workspace import Workspace

    ws, out = Workspace(root), Path(out)
    if fmt not in FORMATS:
        raise ReconError(f"export format {fmt!r}: one of {', '.join(FORMATS)}")
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "colmap":
        rec = _model(ws)
        tmp = out / ".sparse.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        write_reconstruction(rec, tmp / "0", text)
        shutil.rmtree(out / "sparse", ignore_errors=True)
        tmp.rename(out / "sparse")
        images = [_export_image(ws.images_dir / im.name, out / "images" / im.name) for im in rec.images.values()]
        return sorted((out / "sparse" / "0").iterdir()) + sorted(images)
    if fmt == "colmap-dense":
        return _colmap_dense(_model(ws), ws.images_dir, out)
    if fmt == "ply":
        fused = ws.fused_path
        if fused.exists():
            shutil.copyfile(fused, out / "fused.ply")
            return [out / "fused.ply"]
        _write_sparse_points(_model(ws), out / "sparse.ply")
        return [out / "sparse.ply"]
    if fmt in ("glb", "obj"):
        source = ws.mesh_path
        if not source.exists():
            raise ReconError(f"{source}: no mesh in this workspace (run the pipeline through the mesh stage)")
        record = read_json(ws.transform_path)
        mesh = read_mesh(source)
        T = np.array(record["T"]) if record else output_frame(ws, mesh.vertices, "auto")[0]
        target = out / f"mesh.{fmt}"
        _write_oriented(mesh, target, T)
        return [target]
    return _nerfstudio(ws, _model(ws), out, max_size)


def _nerfstudio(ws, rec, out: Path, max_size: int) -> list[Path]:
    """nerfstudio's data folder: transforms.json, images/ (undistorted) and images_2|4|8/, depths/ and
    depths_2|4|8/ from the dense depth maps where the workspace has them, and sparse_pc.ply."""
    import cv2

    from recon.io import nerfstudio as ns
    from recon.io.images import write_png
    from recon.mvs.views import load_views

    views, _ = load_views(rec, ws.images_dir, out / "images", max_size)
    ids = {im.name: image_id for image_id, im in rec.images.items()}
    dense = {v["name"]: v for v in read_json(ws.views_path) or [] if ws.depth_map_path(v["name"]).exists()}
    suffix = ns.depth_suffix(max((dense[v.name]["depth_range"][1] for v in views if v.name in dense), default=0))
    frames, written = [], []
    for v in views:
        stem = Path(v.name).stem
        frame = {"file_path": f"images/{stem}.png", "K": v.K, "R": v.R, "t": v.t, "width": v.width,
                 "height": v.height, "colmap_im_id": ids[v.name]}
        image = cv2.imread(str(out / frame["file_path"]), cv2.IMREAD_COLOR)
        written.append(out / frame["file_path"])
        for factor in ns.DOWNSCALES:
            written.append(out / f"images_{factor}" / f"{stem}.png")
            write_png(written[-1], ns.downscale(image, factor))
        if v.name in dense:
            depth = _depth_at(ws, dense[v.name], v.K, v.width, v.height)
            frame["depth_file_path"] = f"depths/{stem}{suffix}"
            written.append(out / frame["depth_file_path"])
            ns.write_depth(written[-1], depth)
            for factor in ns.DOWNSCALES:
                written.append(out / f"depths_{factor}" / f"{stem}{suffix}")
                ns.write_depth(written[-1], ns.downscale_depth(depth, factor))
        frames.append(frame)
    _write_sparse_points(rec, out / "sparse_pc.ply")
    ns.write_transforms(out / "transforms.json", frames, "sparse_pc.ply")
    return [out / "transforms.json", out / "sparse_pc.ply"] + written


def _write_sparse_points(rec, path: Path) -> None:
    from recon.io.ply import PointCloud, write_ply

    points = list(rec.points3D.values())
    write_ply(path, PointCloud(np.array([p.xyz for p in points]), np.array([p.color for p in points], np.uint8)))


def _depth_at(ws, view: dict, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """The dense depth map of ``view`` (a views.json record) resampled, nearest, onto the pixels of the same
    camera with intrinsics ``K`` and size ``width``×``height`` (z depth does not change with K); 0 where
    it has none."""
    import cv2

    from recon.io.maps import read_colmap_array

    depth = read_colmap_array(ws.depth_map_path(view["name"]))
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    H = np.asarray(view["K"]) @ np.linalg.inv(K)  # pixels of ``K`` → pixels of the dense map
    x = H[0, 0] * u + H[0, 1] * v + H[0, 2]
    y = H[1, 0] * u + H[1, 1] * v + H[1, 2]
    return cv2.remap(depth, (x - 0.5).astype(np.float32), (y - 0.5).astype(np.float32), cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _colmap_dense(rec, images_dir: Path, out: Path) -> list[Path]:
    """COLMAP's undistorted workspace of ``rec`` in ``out`` (its images, sparse and stereo folders)."""
    import tempfile

    import pycolmap

    from recon.io.colmap_model import write_reconstruction

    pycolmap.logging.minloglevel = 2
    for name in ("images", "sparse", "stereo"):
        shutil.rmtree(out / name, ignore_errors=True)
    with tempfile.TemporaryDirectory(dir=out, prefix=".colmap-dense.") as tmp:
        source = Path(tmp)
        for image in rec.images.values():
            _export_image(images_dir / image.name, source / "images" / image.name)
        write_reconstruction(rec, source / "sparse")
        options = pycolmap.UndistortCameraOptions()
        options.blank_pixels = 0.0  # crop to the pixels every ray of which the image saw
        pycolmap.undistort_images(str(out), str(source / "sparse"), str(source / "images"), output_type="COLMAP",
                                  undistort_options=options)
    if not (out / "sparse" / "images.bin").exists():
        raise ReconError(f"{out}: pycolmap wrote no undistorted model")
    return sorted(p for p in out.rglob("*") if p.is_file())


def _export_image(source: Path, target: Path) -> Path:
    """An image as the model sees it: the file itself, or, where EXIF rotates it (ingest applies the
    rotation, COLMAP does not), its rotated pixels under the same name (JPEG at quality 95)."""
    import cv2

    from recon.io.images import read_image

    rgb, info = read_image(source, 1 << 31)
    target.parent.mkdir(parents=True, exist_ok=True)
    if info.orientation == 1:
        shutil.copyfile(source, target)
    elif not cv2.imwrite(str(target), rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise ReconError(f"{target}: cannot write the rotated image")
    return target


def output_frame(ws, vertices: np.ndarray, up: str) -> tuple[np.ndarray, dict]:
    """The 4×4 transform X_file = T X_sfm of the GLB and OBJ files, and its record: ``up`` (auto: the
    ground's normal where the sparse points have a ground under the cameras, ``geometry.ground_up``, else
    the registered cameras' up, ``geometry.camera_up``) becomes +Y, the first camera (by name) looks along
    −Z, and the median of the mesh's vertices is the origin; ``none`` keeps the SfM frame."""
    from recon.config import UP_AXES
    from recon.eval.poses import poses_of
    from recon.geometry import camera_up, ground_up, y_up_frame

    if up == "none":
        return np.eye(4), {"up": up}
    rec = _model(ws)
    poses = poses_of(rec)
    names = sorted(poses)
    rotations = [poses[name][0] for name in names]
    source = "axis"
    if up == "auto":
        direction, source = camera_up(rotations), "cameras"
        centres = np.array([-R.T @ t for R, t in (poses[name] for name in names)])
        ground = ground_up(np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3), centres, direction)
        if ground is not None:
            direction, source = ground, "ground plane"
    else:
        direction = np.array(UP_AXES[up], float)
    T = y_up_frame(direction, rotations[0][2], np.median(np.asarray(vertices), axis=0))
    return T, {"up": up, "up_sfm": direction.tolist(), "up_from": source, "facing": names[0]}


def _write_oriented(mesh, target: Path, T: np.ndarray) -> None:
    """``mesh`` (trimesh, in the SfM frame) as GLB or OBJ in the frame of ``T``, with vertex normals."""
    colors = getattr(mesh.visual, "vertex_colors", None)
    colors = np.asarray(colors) if colors is not None and len(colors) == len(mesh.vertices) else None
    vertices = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    write_mesh(target, vertices, np.asarray(mesh.faces), None if target.suffix == ".obj" else colors)


def clear(ws) -> None:
    ws.remove(ws.mesh_dir / "mesh.glb", ws.mesh_dir / "mesh.obj", ws.transform_path)


def run(ctx) -> dict:
    ws = ctx.workspace
    mesh = read_mesh(ws.mesh_path)
    T, record = output_frame(ws, mesh.vertices, ctx.options.export.up)
    write_json(ws.transform_path, {"convention": "X_file = T X_sfm (mesh/*.glb, mesh/*.obj; PLY files are in the "
                                                 "SfM frame)", "T": T.tolist(), **record})
    out = {}
    with ctx.progress(2, "export") as bar:
        for suffix in ("glb", "obj"):
            path = ws.mesh_dir / f"mesh.{suffix}"
            _write_oriented(mesh, path, T)
            out[suffix] = path.stat().st_size
            bar.update()
    return {"files": ["mesh/mesh.ply", "mesh/mesh.glb", "mesh/mesh.obj", "dense/fused.ply", "sparse/0"],
            "up": ctx.options.export.up, "bytes": out}
