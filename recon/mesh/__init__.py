"""Meshing of the fused cloud: screened Poisson (Open3D) or TSDF fusion of the depth maps
(Open3D VoxelBlockGrid), vertex colours, and the mesh and export stages.

Outputs: ``mesh/mesh.ply``, the surface where the cloud supports it, and for Poisson
``mesh/mesh_closed.ply``, Poisson's watertight surface before trimming (mesh stage);
``mesh/mesh.glb`` and ``mesh/mesh.obj`` (export stage). Trimming removes the vertices farther from
the fused cloud than ``mesh.trim_distance`` Poisson cells (and, optionally, those of the lowest
density quantile): Poisson closes every hole and invents surface where nothing was seen.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon import ReconError
from recon.io.ply import read_mesh, read_point_cloud, write_mesh


def mesh_dir(ws) -> Path:
    return ws.root / "mesh"


def clear(ws) -> None:
    ws.remove(mesh_dir(ws) / "mesh.ply", mesh_dir(ws) / "mesh_closed.ply")


def clear_exports(ws) -> None:
    ws.remove(mesh_dir(ws) / "mesh.glb", mesh_dir(ws) / "mesh.obj")


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None, depth: int,
                 trim_quantile: float = 0.0):
    """(vertices, faces, vertex colours uint8) of the screened Poisson surface of an oriented cloud,
    watertight unless ``trim_quantile`` > 0 drops the vertices of the lowest density quantile."""
    import open3d as o3d

    keep = core_points(points) & (np.linalg.norm(normals, axis=1) > 0.5)  # zero normal: no neighbours
    points, normals = points[keep], normals[keep]
    colors = None if colors is None else colors[keep]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    if trim_quantile > 0:
        densities = np.asarray(densities)
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, trim_quantile))
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    vertex_colors = None
    if colors is not None:
        vertex_colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    return vertices, faces, vertex_colors


def core_points(points: np.ndarray, quantile: float = 0.005, grow: float = 0.1) -> np.ndarray:
    """Mask of the points inside the box of the ``quantile``…1−``quantile`` coordinates grown by
    ``grow``: stray fused points far out would stretch Poisson's octree and coarsen the whole mesh."""
    lo, hi = np.quantile(points, quantile, axis=0), np.quantile(points, 1 - quantile, axis=0)
    margin = grow * (hi - lo)
    return np.all((points >= lo - margin) & (points <= hi + margin), axis=1)


def trim_to_cloud(vertices, faces, colors, points: np.ndarray, max_distance: float):
    """Drop the vertices (and their faces) farther than ``max_distance`` from every cloud point."""
    from scipy.spatial import cKDTree

    keep = cKDTree(points).query(vertices, distance_upper_bound=max_distance, workers=-1)[0] <= max_distance
    new_index = np.cumsum(keep) - 1
    faces = faces[keep[faces].all(axis=1)]
    return vertices[keep], new_index[faces], None if colors is None else colors[keep]


def tsdf_mesh(views, voxel: float, depth_max: float):
    """(vertices, faces, colours) by TSDF integration of depth maps (``recon.mvs.fusion.DepthView``)."""
    import open3d as o3d
    import open3d.core as o3c

    device = o3c.Device("CPU:0")
    grid = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                         attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                         attr_channels=((1), (1), (3)), voxel_size=voxel, block_resolution=8,
                                         block_count=50000, device=device)
    for v in views:
        depth = np.where(np.isfinite(v.depth), v.depth, 0).astype(np.float32)
        K = np.array(v.K, np.float64)
        K[0, 2] -= 0.5  # Open3D: pixel centres at integers
        K[1, 2] -= 0.5
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = v.R, v.t
        d = o3d.t.geometry.Image(o3c.Tensor(depth))
        c = o3d.t.geometry.Image(o3c.Tensor(v.colors.astype(np.float32) / 255))
        intr, extr = o3c.Tensor(K), o3c.Tensor(extrinsic)
        coords = grid.compute_unique_block_coordinates(d, intr, extr, 1.0, depth_max)
        grid.integrate(coords, d, c, intr, extr, 1.0, depth_max)
    mesh = grid.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    return np.asarray(mesh.vertices), np.asarray(mesh.triangles), colors


def run(ctx) -> dict:
    import trimesh

    ws, opts = ctx.workspace, ctx.options.mesh
    if opts.method == "poisson":
        cloud = read_point_cloud(ws.root / "dense" / "fused.ply")
        normals = _normals_of(ws.root / "dense" / "fused.ply")
        vertices, faces, colors = poisson_mesh(cloud.points, normals, cloud.colors, opts.poisson_depth,
                                               opts.trim_quantile)
        write_mesh(mesh_dir(ws) / "mesh_closed.ply", vertices, faces, colors)
        closed = bool(trimesh.Trimesh(vertices, faces, process=False).is_watertight)
        core = cloud.points[core_points(cloud.points)]
        extent = float(np.max(core.max(0) - core.min(0)))  # Poisson's octree spans this (× 1.1)
        vertices, faces, colors = trim_to_cloud(vertices, faces, colors, core,
                                                opts.trim_distance * 1.1 * extent / 2**opts.poisson_depth)
    elif opts.method == "tsdf":
        from recon.mvs.stage import load_depth_views

        _, views, _ = load_depth_views(ws)
        finite = np.concatenate([v.depth[np.isfinite(v.depth)] for v in views])
        cloud = read_point_cloud(ws.root / "dense" / "fused.ply")
        extent = float(np.linalg.norm(np.percentile(cloud.points, 99, 0) - np.percentile(cloud.points, 1, 0)))
        vertices, faces, colors = tsdf_mesh(views, opts.tsdf_voxel or extent / 256, float(np.percentile(finite, 99.5)))
    else:
        raise ReconError(f"mesh.method {opts.method!r}: choose poisson or tsdf")
    if len(faces) == 0:
        raise ReconError(f"{opts.method} meshing returned an empty mesh")
    write_mesh(mesh_dir(ws) / "mesh.ply", vertices, faces, colors)
    tm = trimesh.Trimesh(vertices, faces, process=False)
    counts = {"vertices": len(vertices), "faces": len(faces), "watertight": bool(tm.is_watertight)}
    if opts.method == "poisson":
        counts["closed_mesh_watertight"] = closed
    return counts


def _normals_of(path: Path) -> np.ndarray:
    """Per-vertex normals of a PLY written by ``write_ply``."""
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    if not pcd.has_normals():
        raise ReconError(f"{path}: the fused cloud has no normals, which Poisson meshing needs")
    return np.asarray(pcd.normals)


def run_export(ctx) -> dict:
    ws = ctx.workspace
    mesh = read_mesh(mesh_dir(ws) / "mesh.ply")
    colors = None
    if getattr(mesh.visual, "vertex_colors", None) is not None and len(mesh.visual.vertex_colors) == len(mesh.vertices):
        colors = np.asarray(mesh.visual.vertex_colors)
    out = {}
    for suffix in ("glb", "obj"):
        path = mesh_dir(ws) / f"mesh.{suffix}"
        write_mesh(path, np.asarray(mesh.vertices), np.asarray(mesh.faces), colors)
        out[suffix] = path.stat().st_size
    return {"files": ["mesh/mesh.ply", "mesh/mesh.glb", "mesh/mesh.obj", "dense/fused.ply", "sparse/0"],
            "bytes": out}
