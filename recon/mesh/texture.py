"""Texturing a mesh from calibrated photographs: per-face view selection with a smoothness term, a
texture atlas made of the chosen image patches, and exposure levelling between views.

As in Waechter et al. 2014 ("Let there be color!", the method of MVS-Texturing and OpenMVS): each face
takes one view. Its data cost prefers the view where it covers most pixels (near, frontal, sharp),
among the views that see it (in the image, facing the camera, not occluded: a ray from the camera
centre reaches the face first); a Potts term over edge-adjacent faces (weight ``smoothness``) makes
neighbours take the same view, minimised by iterated conditional modes from the best views. Faces
that share a view and an edge form a chart; each chart's bounding box in its image (grown by
``padding`` pixels of the real image around it, against bleeding when a viewer filters) is copied
into an atlas, packed in shelves, as many atlases as needed. A gain per view and colour channel,
fitted robustly to the colour differences across the seams between views, levels exposure. Faces no
view sees keep the mesh's vertex colours, one small cell each.

Cameras are COLMAP's: x = K (R X + t), pixel centres at +0.5. UVs follow OBJ: origin at the bottom
left of the atlas.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class TextureView:
    K: np.ndarray  # 3×3, undistorted pinhole
    R: np.ndarray  # cam_from_world
    t: np.ndarray
    image: np.ndarray  # H×W×3 uint8 RGB


@dataclass
class TexturedMesh:
    vertices: np.ndarray  # (n, 3): the mesh's vertices, split where charts meet
    faces: np.ndarray  # (F, 3) into vertices, in the order of the input faces
    uv: np.ndarray  # (n, 2) in [0, 1], origin bottom left
    face_atlas: np.ndarray  # (F,) the atlas each face samples
    atlases: list[np.ndarray]  # RGB uint8, atlas_size × atlas_size (the last may be shorter)
    face_view: np.ndarray  # (F,) the view each face took, −1: none (vertex colour)
    source_vertex: np.ndarray  # (n,) the input vertex each vertex copies
    stats: dict = field(default_factory=dict)


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """(E, 2) pairs of faces sharing an edge (consecutive faces around a non-manifold edge)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(faces)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, owner = edges[order], owner[order]
    same = np.all(edges[1:] == edges[:-1], axis=1)
    return np.stack([owner[:-1][same], owner[1:][same]], axis=1)


def _neighbour_table(pairs: np.ndarray, n_faces: int, width: int = 3) -> np.ndarray:
    """(F, width) neighbours of each face, −1 where fewer (extra neighbours of non-manifold edges dropped)."""
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    starts = np.searchsorted(a, np.arange(n_faces))
    rank = np.arange(len(a)) - starts[a]
    keep = rank < width
    table = np.full((n_faces, width), -1, np.int64)
    table[a[keep], rank[keep]] = b[keep]
    return table


def _project(view: TextureView, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) and depths (N,) of world points."""
    Xc = X @ view.R.T + view.t
    z = Xc[:, 2]
    uv = Xc[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None] * np.diag(view.K)[:2] + view.K[:2, 2]
    return uv, z


def sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, channels) of ``image`` at array positions ``x``, ``y`` (pixel centres at integers),
    edges repeated outside."""
    n = len(x)
    side = 1024  # OpenCV's remap takes maps of fewer than 32 767 rows
    rows = max(1, -(-n // side))
    pad = rows * side - n
    grid = [np.concatenate([np.asarray(c, np.float32), np.zeros(pad, np.float32)]).reshape(rows, side) for c in (x, y)]
    out = cv2.remap(np.ascontiguousarray(image), grid[0], grid[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * side, -1)[:n]


def face_qualities(vertices: np.ndarray, faces: np.ndarray, views: list[TextureView]) -> np.ndarray:
    """(F, V) projected area in pixels of each face in each view where the face is visible: inside the
    image, facing the camera and not occluded (Open3D ray casting towards the face's centroid); 0 else."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    corners = vertices[faces]  # (F, 3, 3)
    centroids = corners.mean(axis=1)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    quality = np.zeros((len(faces), len(views)), np.float32)
    for k, view in enumerate(views):
        h, w = view.image.shape[:2]
        centre = -view.R.T @ view.t
        uv, z = _project(view, corners.reshape(-1, 3))
        uv, z = uv.reshape(-1, 3, 2), z.reshape(-1, 3)
        inside = np.all((z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= w) & (uv[..., 1] >= 0) & (uv[..., 1] <= h), 1)
        facing = np.einsum("ij,ij->i", normals, centre - centroids) > 0
        candidates = np.flatnonzero(inside & facing)
        if len(candidates) == 0:
            continue
        direction = centroids[candidates] - centre
        rays = np.concatenate([np.broadcast_to(centre, direction.shape), direction], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        first = hit["primitive_ids"].numpy().astype(np.int64)
        reach = hit["t_hit"].numpy()
        seen = (first == candidates) | (reach >= 1 - 1e-3)
        visible = candidates[seen]
        a, b, c = uv[visible, 0], uv[visible, 1], uv[visible, 2]
        area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
        quality[visible, k] = area
    return quality


def select_views(quality: np.ndarray, neighbours: np.ndarray, smoothness: float, candidates: int = 8,
                 iterations: int = 30) -> np.ndarray:
    """(F,) a view per face, −1 where none sees it: minimises Σ data + smoothness · #(neighbours with
    another view), data = 1 − quality / the face's best quality, by iterated conditional modes from the
    best view of each face (half of the faces move per sweep, alternately, so that neighbours do not
    swap views together)."""
    n_faces, n_views = quality.shape
    k = min(candidates, n_views)
    cand = np.argsort(-quality, axis=1, kind="stable")[:, :k]
    q = np.take_along_axis(quality, cand, axis=1)
    best = q[:, :1]
    seen = best[:, 0] > 0
    data = np.where(q > 0, 1 - q / np.where(best > 0, best, 1), np.inf)
    label = np.where(seen, cand[:, 0], -1)
    degree = (neighbours >= 0).sum(axis=1)
    parity = np.arange(n_faces) % 2
    for sweep in range(iterations):
        around = np.where(neighbours >= 0, label[neighbours], -2)  # (F, 3)
        agree = sum((cand == around[:, j:j + 1]).astype(np.int8) for j in range(neighbours.shape[1]))  # (F, k)
        cost = data + smoothness * (degree[:, None] - agree)
        choice = np.take_along_axis(cand, np.argmin(cost, axis=1)[:, None], axis=1)[:, 0]
        move = seen & (parity == sweep % 2) & (choice != label)
        if not move.any() and sweep > 0:
            break
        label[move] = choice[move]
    return label


def _charts(labels: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(F,) chart of each face: the connected parts of the faces that share a view; every face without a
    view is a chart of its own."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    same = (labels[pairs[:, 0]] == labels[pairs[:, 1]]) & (labels[pairs[:, 0]] >= 0)
    a, b = pairs[same, 0], pairs[same, 1]
    n = len(labels)
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    _, chart = connected_components(graph, directed=False)
    return chart


def exposure_gains(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, pairs: np.ndarray,
                   views: list[TextureView], regularise: float = 0.1) -> np.ndarray:
    """(V, 3) colour gains per view: log-gains fitted to the colour differences at the midpoints of the
    edges where two views meet (two reweighted passes against outliers: occlusions, misalignment), pulled
    towards 1; 1 where a view meets no other."""
    va, vb = labels[pairs[:, 0]], labels[pairs[:, 1]]
    seam = (va >= 0) & (vb >= 0) & (va != vb)
    gains = np.ones((len(views), 3))
    if not seam.any():
        return gains
    fa, fb, va, vb = pairs[seam, 0], pairs[seam, 1], va[seam], vb[seam]
    shared = (faces[fa][:, :, None] == faces[fb][:, None, :]).any(axis=2)  # (E, 3): fa's corners on the edge
    midpoints = (vertices[faces[fa]] * shared[..., None]).sum(axis=1) / shared.sum(axis=1, keepdims=True)
    colour = np.zeros((2, len(midpoints), 3))
    for side, view_ids in enumerate((va, vb)):
        for v in np.unique(view_ids):
            at = view_ids == v
            uv, _ = _project(views[v], midpoints[at])
            colour[side, at] = sample(views[v].image, uv[:, 0] - 0.5, uv[:, 1] - 0.5)
    difference = np.log1p(colour[1]) - np.log1p(colour[0])  # g_a − g_b should equal this
    n_views = len(views)
    for channel in range(3):
        d = difference[:, channel]
        weight = np.ones(len(d))
        for _ in range(3):
            A = np.zeros((n_views, n_views))
            rhs = np.zeros(n_views)
            np.add.at(A, (va, va), weight)
            np.add.at(A, (vb, vb), weight)
            np.add.at(A, (va, vb), -weight)
            np.add.at(A, (vb, va), -weight)
            np.add.at(rhs, va, weight * d)
            np.add.at(rhs, vb, -weight * d)
            A += regularise * max(1.0, weight.sum() / n_views) * np.eye(n_views)
            g = np.linalg.solve(A, rhs)
            residual = g[va] - g[vb] - d
            weight = 1 / np.maximum(1, np.abs(residual) / 0.05)  # Huber at 5 %
        gains[:, channel] = np.exp(g)
    return gains


def _pack(sizes: np.ndarray, atlas_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Shelf packing of (w, h) rectangles, tallest first: (atlas index, (x, y) of each rectangle)."""
    order = np.lexsort((-sizes[:, 0], -sizes[:, 1]))
    atlas = np.zeros(len(sizes), np.int64)
    origin = np.zeros((len(sizes), 2), np.int64)
    page, x, y, shelf = 0, 0, 0, 0
    for i in order:
        w, h = sizes[i]
        if x + w > atlas_size:  # next shelf
            x, y, shelf = 0, y + shelf, 0
        if y + h > atlas_size:  # next atlas
            page, x, y, shelf = page + 1, 0, 0, 0
        atlas[i], origin[i] = page, (x, y)
        x += w
        shelf = max(shelf, h)
    return atlas, origin


def texture_mesh(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None,
                 views: list[TextureView], atlas_size: int = 4096, smoothness: float = 0.3,
                 padding: int = 2, level_exposure: bool = True) -> TexturedMesh:
    """The textured mesh of ``vertices``/``faces`` (world frame) seen by ``views``."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    pairs = face_adjacency(faces)
    quality = face_qualities(vertices, faces, views)
    labels = select_views(quality, _neighbour_table(pairs, len(faces)), smoothness)
    chart = _charts(labels, pairs)
    gains = exposure_gains(vertices, faces, labels, pairs, views) if level_exposure else np.ones((len(views), 3))

    # per face corner: its pixel position in its face's view
    corner_uv = np.zeros((len(faces), 3, 2))
    for v in np.unique(labels[labels >= 0]):
        at = labels == v
        uv, _ = _project(views[v], vertices[faces[at]].reshape(-1, 3))
        corner_uv[at] = uv.reshape(-1, 3, 2)
    n_charts = int(chart.max()) + 1
    textured = labels >= 0
    chart_view = np.full(n_charts, -1)
    chart_view[chart[textured]] = labels[textured]
    lo = np.full((n_charts, 2), np.inf)
    hi = np.full((n_charts, 2), -np.inf)
    np.minimum.at(lo, chart[textured], corner_uv[textured].min(axis=1))
    np.maximum.at(hi, chart[textured], corner_uv[textured].max(axis=1))
    # the crop of each chart in its image, grown by the padding and clipped to the image
    box = np.zeros((n_charts, 4), np.int64)  # x0, y0, x1, y1
    cell = 2  # an untextured face: a cell of its mean vertex colour
    for c in np.flatnonzero(chart_view >= 0):
        h, w = views[chart_view[c]].image.shape[:2]
        box[c] = (max(0, int(np.floor(lo[c, 0])) - padding), max(0, int(np.floor(lo[c, 1])) - padding),
                  min(w, int(np.ceil(hi[c, 0])) + padding), min(h, int(np.ceil(hi[c, 1])) + padding))
    sizes = np.where(chart_view[:, None] >= 0, box[:, 2:] - box[:, :2], cell)
    if sizes.max() > atlas_size:
        raise ValueError(f"a chart of {sizes.max()} px does not fit an atlas of {atlas_size} px")
    page, origin = _pack(sizes, atlas_size)
    n_pages = int(page.max()) + 1
    heights = [int((origin[page == p, 1] + sizes[page == p, 1]).max()) for p in range(n_pages)]
    atlases = [np.zeros((atlas_size if p < n_pages - 1 else _round_up(heights[p]), atlas_size, 3), np.uint8)
               for p in range(n_pages)]
    for c in np.flatnonzero(chart_view >= 0):
        v = chart_view[c]
        x0, y0, x1, y1 = box[c]
        patch = views[v].image[y0:y1, x0:x1].astype(np.float32) * gains[v]
        ax, ay = origin[c]
        atlases[page[c]][ay:ay + y1 - y0, ax:ax + x1 - x0] = np.clip(patch + 0.5, 0, 255).astype(np.uint8)
    colors = np.full((len(vertices), 3), 128, np.uint8) if vertex_colors is None else vertex_colors[:, :3]
    for f in np.flatnonzero(~textured):
        ax, ay = origin[chart[f]]
        atlases[page[chart[f]]][ay:ay + cell, ax:ax + cell] = colors[faces[f]].mean(axis=0).round().astype(np.uint8)
        corner_uv[f] = ax + cell / 2, ay + cell / 2
        box[chart[f], :2] = 0
    # atlas pixel positions → UV (OBJ: v up); the chart's crop moves to its place in the atlas
    face_page = page[chart]
    pixel = corner_uv - box[chart, None, :2] + origin[chart, None, :]
    untextured = ~textured
    pixel[untextured] = corner_uv[untextured]
    heights_of = np.array([a.shape[0] for a in atlases])[face_page]
    uv = np.stack([pixel[..., 0] / atlas_size, 1 - pixel[..., 1] / heights_of[:, None]], axis=-1)
    # one vertex per (vertex, chart): charts meet at seams with different UVs
    keys = chart[:, None].astype(np.int64) * len(vertices) + faces
    unique, inverse = np.unique(keys.ravel(), return_inverse=True)
    new_faces = inverse.reshape(-1, 3)
    new_uv = np.zeros((len(unique), 2))
    new_uv[new_faces.ravel()] = uv.reshape(-1, 2)
    new_vertices = vertices[unique % len(vertices)]
    stats = {"faces": len(faces), "views_used": int(len(np.unique(labels[textured]))),
             "untextured_faces": int(untextured.sum()), "charts": int(len(np.unique(chart[textured]))),
             "atlases": n_pages, "seam_edges": int(np.sum(labels[pairs[:, 0]] != labels[pairs[:, 1]])),
             "gain_range": [round(float(gains.min()), 3), round(float(gains.max()), 3)]}
    return TexturedMesh(new_vertices, new_faces, new_uv, face_page, atlases, labels, unique % len(vertices), stats)


def _round_up(n: int, step: int = 64) -> int:
    return max(step, -(-n // step) * step)
