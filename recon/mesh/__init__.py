"""Meshing of the fused cloud: screened Poisson (Open3D) or TSDF fusion of the depth maps
(Open3D VoxelBlockGrid) with vertex colours; a watertight, manifold surface made from Poisson's
untrimmed one (``closed_surface``); trimming to the cloud (``trim_to_cloud``): Poisson closes every
hole and invents surface where nothing was seen; removing floating fragments; decimation. Texturing:
``recon.mesh.texture``.
"""

from __future__ import annotations

import numpy as np

from recon.camera import integer_centred


def poisson_mesh(points: np.ndarray, normals: np.ndarray, colors: np.ndarray | None, depth: int,
                 trim_quantile: float = 0.0, threads: int = 0):
    """(vertices, faces, vertex colours uint8) of the screened Poisson surface of an oriented cloud,
    watertight unless ``trim_quantile`` > 0 drops the vertices of the lowest density quantile.
    Open3D's parallel solver is not deterministic: ``threads=1`` gives the same surface on every run,
    0 uses all cores."""
    import open3d as o3d

    keep = core_points(points) & (np.linalg.norm(normals, axis=1) > 0.5)  # zero normal: no neighbours
    points, normals = points[keep], normals[keep]
    colors = None if colors is None else colors[keep]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals.astype(np.float64))
    if colors is not None:
        pcd.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth,
                                                                              n_threads=threads or -1)
    if trim_quantile > 0:
        densities = np.asarray(densities)
        mesh.remove_vertices_by_mask(densities < np.quantile(densities, trim_quantile))
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    vertex_colors = None
    if colors is not None:
        vertex_colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    return vertices, faces, vertex_colors


def closed_surface(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, resolution: int = 320,
                   seal: int = 2, support: np.ndarray | None = None, reach: int = 8):
    """(vertices, faces, colours) of a watertight, manifold surface close to an oriented, almost
    closed mesh: Open3D's Poisson surface has a few non-manifold edges and small holes, and where the
    cloud is open (the unseen underside of an object) it runs out to its bounding box.

    The mesh is sampled into voxels (``resolution`` along the longest side of its box), grown by
    ``seal`` voxels to seal small holes. Each region of the space left (6-connected) is inside or
    outside by the vote of the faces next to it: a point just behind a face (against its normal) votes
    inside, one just in front votes outside. The occupancy (inside 1, band ½, outside 0) is smoothed
    over the band's width and its ½ level contoured by VTK's flying edges on a grid padded with
    outside voxels, so the surface closes — at the box where the mesh ran out to it — and cannot stay
    open. With ``support`` (the fused cloud), voxels more than ``reach`` voxels from every support
    point are outside: the solid ends where the surface was invented far from what was seen (Poisson's
    extrapolation under an object), closed there, and only the largest solid piece is kept.
    Accuracy: about one voxel. Colours come from the nearest input vertex."""
    import pyvista as pv
    import trimesh
    from scipy import ndimage
    from scipy.spatial import cKDTree

    lo, hi = vertices.min(0), vertices.max(0)
    voxel = float(np.max(hi - lo)) / resolution
    origin = lo
    dims = np.ceil((hi - lo) / voxel).astype(int) + 1
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    count = int(min(2e7, 4 * mesh.area / voxel**2))

    def cell(points):
        return tuple(np.clip(np.floor((points - origin) / voxel).astype(int), 0, dims - 1).T)

    band = np.zeros(dims, bool)
    band[cell(vertices)] = True
    for k, n in enumerate(np.diff(np.r_[0:count:1_000_000, count])):  # samples a million at a time
        band[cell(trimesh.sample.sample_surface(mesh, int(n), seed=k)[0])] = True
    band = ndimage.binary_dilation(band, iterations=seal)
    labels, n = ndimage.label(~band)  # no margin: a sheet running out to the box splits the space there
    centres, normals = mesh.triangles_center, mesh.face_normals
    step = (seal + 1.5) * voxel
    votes = np.zeros((n + 1, 2))
    np.add.at(votes[:, 0], labels[cell(centres - step * normals)], mesh.area_faces)
    np.add.at(votes[:, 1], labels[cell(centres + step * normals)], mesh.area_faces)
    solid = votes[:, 0] > votes[:, 1]
    solid[0] = False
    inside = solid[labels]
    del labels
    pad = 2 * seal + 2
    field = np.where(band, np.float32(0.5), inside.astype(np.float32))
    if support is not None:
        near = np.zeros(dims, bool)
        seen = support[np.all((support >= lo) & (support <= hi), axis=1)]
        near[cell(seen)] = True
        field[~ndimage.binary_dilation(near, iterations=reach)] = 0
        pieces, n_pieces = ndimage.label(field > 0)
        if n_pieces > 1:  # the largest piece: stray points leave bubbles of surface about them
            sizes = np.bincount(pieces.ravel())
            sizes[0] = 0
            field[pieces != np.argmax(sizes)] = 0
        del pieces
    field = np.pad(field, pad)  # outside all round
    field = ndimage.gaussian_filter(field, max(1.0, 0.75 * seal))
    field[[0, -1]], field[:, [0, -1]], field[:, :, [0, -1]] = 0, 0, 0
    grid = pv.ImageData(dimensions=field.shape, spacing=(voxel,) * 3, origin=tuple(origin + (0.5 - pad) * voxel))
    grid.point_data["occupancy"] = field.ravel(order="F")
    contour = grid.contour([0.5], scalars="occupancy", method="flying_edges").triangulate().clean()
    out_vertices = np.asarray(contour.points, np.float64)
    out_faces = np.asarray(contour.faces).reshape(-1, 4)[:, 1:]
    out_colors = None
    if colors is not None and len(out_vertices):
        out_colors = colors[cKDTree(vertices).query(out_vertices, workers=-1)[1]]
    return out_vertices, out_faces, out_colors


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
        K = integer_centred(v.K)  # Open3D: pixel centres at integers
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


def remove_small_components(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None,
                            min_share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """The mesh without its edge-connected parts of fewer faces than ``min_share`` of the largest part's
    (floating fragments), unreferenced vertices dropped; and the number of faces removed."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from recon.mesh.texture import face_adjacency

    if min_share <= 0 or len(faces) == 0:
        return vertices, faces, colors, 0
    pairs = face_adjacency(faces)
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(faces),) * 2)
    _, part = connected_components(graph, directed=False)
    sizes = np.bincount(part)
    keep = sizes[part] >= min_share * sizes.max()
    used = np.unique(faces[keep])
    index = np.full(len(vertices), -1)
    index[used] = np.arange(len(used))
    return (vertices[used], index[faces[keep]], None if colors is None else colors[used],
            int((~keep).sum()))


def decimate(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None,
             target_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Quadric edge-collapse decimation (Open3D) to about ``target_faces``, boundaries weighted so that
    open edges stay; the mesh as it is when it has no more faces than that."""
    import open3d as o3d

    if target_faces <= 0 or len(faces) <= target_faces:
        return vertices, faces, colors
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    if colors is not None:
        mesh.vertex_colors = o3d.utility.Vector3dVector(colors[:, :3].astype(np.float64) / 255)
    small = mesh.simplify_quadric_decimation(target_faces, boundary_weight=10.0)
    small.remove_unreferenced_vertices()
    out_colors = None
    if colors is not None:
        out_colors = (np.clip(np.asarray(small.vertex_colors), 0, 1) * 255).round().astype(np.uint8)
    return np.asarray(small.vertices), np.asarray(small.triangles), out_colors
