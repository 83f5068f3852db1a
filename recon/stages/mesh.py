"""The mesh stage: ``dense/fused.ply`` (or the depth maps, for TSDF) → ``mesh/mesh.ply``, the surface
where the cloud supports it (Poisson, solved for the cloud averaged over half its finest octree cell,
trimmed to within ``mesh.trim_distance`` octree cells of the cloud, and optionally its lowest density
quantile), and for Poisson ``mesh/mesh_closed.ply``, a
watertight, manifold surface (``recon.mesh``); parts smaller than ``mesh.min_component`` of the largest
(floating fragments) are removed."""

from __future__ import annotations

import numpy as np

from recon import ReconError
from recon.geometry.cloud import voxel_down
from recon.io.ply import PointCloud, read_point_cloud, write_mesh
from recon.mesh import (
    closed_surface,
    core_points,
    poisson_mesh,
    remove_small_components,
    trim_to_cloud,
    tsdf_mesh,
)


def clear(ws) -> None:
    ws.remove(ws.mesh_path, ws.mesh_dir / "mesh_closed.ply")


def run(ctx) -> dict:
    ws, opts = ctx.workspace, ctx.options.mesh
    with ctx.progress(1, f"mesh ({opts.method})") as bar:
        counts = _mesh(ws, opts)
        bar.update()
    return counts


def _mesh(ws, opts) -> dict:
    import trimesh

    if opts.method == "poisson":
        cloud = read_point_cloud(ws.fused_path)
        if cloud.normals is None:
            raise ReconError(f"{ws.fused_path}: the fused cloud has no normals, which Poisson meshing needs")
        core = cloud.points[core_points(cloud.points)]
        extent = float(np.max(core.max(0) - core.min(0)))  # Poisson's octree spans this (× 1.1)
        cell = 1.1 * extent / 2**opts.poisson_depth  # its finest cell
        # points denser than half a cell add memory, not detail: their mean per half cell is solved for
        cloud = voxel_down(PointCloud(cloud.points, cloud.colors, cloud.normals), cell / 2)
        vertices, faces, colors = poisson_mesh(cloud.points, cloud.normals, cloud.colors, opts.poisson_depth,
                                               opts.trim_quantile, opts.poisson_threads)
        core = cloud.points[core_points(cloud.points)]
        closed_vertices, closed_faces, closed_colors = closed_surface(vertices, faces, colors, support=core)
        write_mesh(ws.mesh_dir / "mesh_closed.ply", closed_vertices, closed_faces, closed_colors)
        closed = bool(trimesh.Trimesh(closed_vertices, closed_faces, process=False).is_watertight)
        vertices, faces, colors = trim_to_cloud(vertices, faces, colors, core, opts.trim_distance * cell)
    else:  # tsdf
        from recon.stages.dense import load_depth_views

        _, views, _ = load_depth_views(ws)
        # the far limit from up to 200 000 depths a view (the views are read one at a time)
        finite = np.concatenate([d[:: max(1, len(d) // 200_000)] for d in (v.depth[np.isfinite(v.depth)] for v in views)])
        cloud = read_point_cloud(ws.fused_path)
        extent = float(np.linalg.norm(np.percentile(cloud.points, 99, 0) - np.percentile(cloud.points, 1, 0)))
        vertices, faces, colors = tsdf_mesh(views, opts.tsdf_voxel or extent / 256, float(np.percentile(finite, 99.5)))
    vertices, faces, colors, floaters = remove_small_components(vertices, faces, colors, opts.min_component)
    if len(faces) == 0:
        raise ReconError(f"{opts.method} meshing returned an empty mesh")
    write_mesh(ws.mesh_path, vertices, faces, colors)
    tm = trimesh.Trimesh(vertices, faces, process=False)
    counts = {"vertices": len(vertices), "faces": len(faces), "floater_faces_removed": floaters,
              "watertight": bool(tm.is_watertight)}
    if opts.method == "poisson":
        counts["closed_mesh_watertight"] = closed
    return counts
