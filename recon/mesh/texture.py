"""Texturing a mesh from calibrated photographs: per-face view selection with a smoothness term, a
texture atlas made of the chosen image patches, and exposure levelling between views.

As in Waechter et al. 2014 ("Let there be color!", the method of MVS-Texturing and OpenMVS): each face
takes one view. Its data cost prefers the view where it covers most pixels (near and frontal), among
its 8 best views that see it (in the image, facing the camera, not occluded: a ray from the camera
centre reaches the face first); a Potts term over edge-adjacent faces (weight ``smoothness``) makes
neighbours take the same view, minimised by loopy belief propagation and then iterated conditional
modes. Photographs are read when a pass needs them (``TextureView.read``), one at a time. Faces
that share a view and an edge form a chart; each chart's bounding box in its image (grown by
``padding`` pixels of the real image around it, against bleeding when a viewer filters) is copied
into an atlas, packed in shelves, as many atlases as needed. A gain per view and colour channel,
fitted robustly to the colour differences across the seams between views, levels exposure; what
steps remain along the seams are closed by corrections per chart vertex that fade into each chart
(local seam levelling, a sparse least-squares solve). Faces no view sees keep the mesh's vertex
colours, one small cell each.

Cameras are COLMAP's: x = K (R X + t), pixel centres at +0.5. UVs follow OBJ: origin at the bottom
left of the atlas.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class TextureView:
    """A view to texture from; its photograph is read only when needed, one view at a time."""

    K: np.ndarray  # 3×3, undistorted pinhole
    R: np.ndarray  # cam_from_world
    t: np.ndarray
    width: int
    height: int
    read: Callable[[], np.ndarray]  # the photograph, H×W×3 uint8 RGB

    @classmethod
    def of(cls, K: np.ndarray, R: np.ndarray, t: np.ndarray, image: np.ndarray) -> TextureView:
        """A view whose photograph is already in memory."""
        return cls(K, R, t, image.shape[1], image.shape[0], lambda: image)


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


def face_candidates(vertices: np.ndarray, faces: np.ndarray, views: list[TextureView],
                    candidates: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The ``candidates`` best views of each face by projected area in pixels, among the views where the
    face is visible (inside the image, facing the camera, not occluded: Open3D ray casting towards the
    face's centroid): (F, k) view indices (−1: none) and (F, k) areas (0: none), best first (ties: the
    lower view index). Kept as a running top-k, so memory does not grow with the number of views."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    corners = vertices[faces]  # (F, 3, 3)
    centroids = corners.mean(axis=1)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    k = max(1, min(candidates, len(views)))
    label = np.full((len(faces), k), -1, np.int32)
    area = np.zeros((len(faces), k), np.float32)
    for v, view in enumerate(views):
        centre = -view.R.T @ view.t
        uv, z = _project(view, corners.reshape(-1, 3))
        uv, z = uv.reshape(-1, 3, 2), z.reshape(-1, 3)
        inside = np.all((z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= view.width) & (uv[..., 1] >= 0)
                        & (uv[..., 1] <= view.height), 1)
        facing = np.einsum("ij,ij->i", normals, centre - centroids) > 0
        candidates_v = np.flatnonzero(inside & facing)
        if len(candidates_v) == 0:
            continue
        direction = centroids[candidates_v] - centre
        rays = np.concatenate([np.broadcast_to(centre, direction.shape), direction], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        first = hit["primitive_ids"].numpy().astype(np.int64)
        reach = hit["t_hit"].numpy()
        visible = candidates_v[(first == candidates_v) | (reach >= 1 - 1e-3)]
        a, b, c = uv[visible, 0], uv[visible, 1], uv[visible, 2]
        pixels = (0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
                  ).astype(np.float32)  # compared as stored
        worst = np.argmin(area[visible], axis=1)  # the slot this view may take (views come in index order,
        better = pixels > area[visible, worst]    # so on a tie the lower index stays)
        rows = visible[better]
        label[rows, worst[better]] = v
        area[rows, worst[better]] = pixels[better]
    order = np.lexsort((np.where(label >= 0, label, np.iinfo(np.int32).max), -area), axis=1)
    return np.take_along_axis(label, order, axis=1), np.take_along_axis(area, order, axis=1)


def select_views(label: np.ndarray, quality: np.ndarray, neighbours: np.ndarray, smoothness: float,
                 iterations: int = 20) -> np.ndarray:
    """(F,) a view per face, −1 where none sees it, from each face's candidate views ``label`` (F, k; −1:
    none) and their ``quality`` (F, k, best first; 0: none): minimises the energy Σ data + smoothness ·
    #(neighbours with another view), data = 1 − quality / the face's best quality, by min-sum loopy belief
    propagation (``iterations`` rounds; a Potts MRF as in Waechter et al., who use a graph cut), then
    iterated conditional modes from its labels down to a local minimum."""
    data = np.where(quality > 0, 1 - quality / np.where(quality[:, :1] > 0, quality[:, :1], 1), np.inf)
    seen = quality[:, 0] > 0
    belief = _min_sum_beliefs(label, data, neighbours, smoothness, iterations)
    current = np.where(seen, label[np.arange(len(label)), belief.argmin(axis=1)], -1)
    return _icm(current, label, quality, data, neighbours, smoothness)


def _min_sum_beliefs(label: np.ndarray, data: np.ndarray, neighbours: np.ndarray, smoothness: float,
                     iterations: int, damping: float = 0.5) -> np.ndarray:
    """(F, k) beliefs of min-sum belief propagation for the Potts energy of ``select_views``: the message
    from face f to neighbour g over g's candidate slots s is min(h_f(label of s), min h_f + smoothness),
    h_f = f's data + the messages f received from its other neighbours; messages are damped and shifted
    to a minimum of 0."""
    n_faces, k = label.shape
    large = np.float32(1e3)  # in place of an infinite cost: no NaN from inf − inf
    cost = np.where(np.isfinite(data), data, large).astype(np.float32)
    width = neighbours.shape[1]
    valid = neighbours >= 0
    other = np.where(valid, neighbours, 0)
    # back[f, j]: where f sits in the table of its j-th neighbour (only mutual entries carry messages)
    back = np.argmax(neighbours[other] == np.arange(n_faces)[:, None, None], axis=2)
    mutual = valid & (neighbours[other, back] == np.arange(n_faces)[:, None])
    f_idx, j_idx = np.nonzero(mutual)
    # same[f, j, s]: f's slot with the label of slot s of its j-th neighbour, −1: f has no such candidate
    equal = (label[other][:, :, :, None] == label[:, None, None, :]) & (label[other][:, :, :, None] >= 0)
    same = np.where(equal.any(axis=3), equal.argmax(axis=3), -1)
    del equal
    incoming = np.zeros((n_faces, width, k), np.float32)  # incoming[g, i]: from g's i-th neighbour
    for _ in range(iterations):
        h = (cost + incoming.sum(axis=1))[:, None, :] - incoming  # (F, width, k): f's costs without g's message
        keep = np.where(same >= 0, np.take_along_axis(h, np.maximum(same, 0), axis=2), large)
        out = np.minimum(keep, h.min(axis=2, keepdims=True) + smoothness)
        out -= out.min(axis=2, keepdims=True)
        fresh = np.zeros_like(incoming)
        fresh[other[f_idx, j_idx], back[f_idx, j_idx]] = out[f_idx, j_idx]
        incoming = damping * incoming + (1 - damping) * fresh
    return cost + incoming.sum(axis=1)


def _icm(current: np.ndarray, label: np.ndarray, quality: np.ndarray, data: np.ndarray, neighbours: np.ndarray,
         smoothness: float, sweeps: int = 30) -> np.ndarray:
    """Iterated conditional modes from ``current``: half of the faces move to their best label given their
    neighbours' per sweep, alternately, so that neighbours do not swap views together."""
    current = current.copy()
    seen = quality[:, 0] > 0
    choice_of = np.where(quality > 0, label, -3)  # an empty slot never agrees with a neighbour
    degree = (neighbours >= 0).sum(axis=1)
    parity = np.arange(len(label)) % 2
    for sweep in range(sweeps):
        around = np.where(neighbours >= 0, current[neighbours], -2)  # (F, width)
        agree = sum((choice_of == around[:, j:j + 1]).astype(np.int8) for j in range(neighbours.shape[1]))
        cost = data + smoothness * (degree[:, None] - agree)
        choice = np.take_along_axis(label, np.argmin(cost, axis=1)[:, None], axis=1)[:, 0]
        move = seen & (parity == sweep % 2) & (choice != current)
        if not move.any() and sweep > 0:
            break
        current[move] = choice[move]
    return current


def view_energy(labels: np.ndarray, label: np.ndarray, quality: np.ndarray, neighbours: np.ndarray,
                smoothness: float) -> float:
    """The energy ``select_views`` minimises, of a labelling (F,)."""
    seen = labels >= 0
    slot = np.argmax(label == labels[:, None], axis=1)
    data = 1 - quality[np.arange(len(labels)), slot] / np.where(quality[:, 0] > 0, quality[:, 0], 1)
    f, j = np.nonzero(neighbours >= 0)
    return float(data[seen].sum() + smoothness * np.sum(labels[f] != labels[neighbours[f, j]]) / 2)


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
    for v in np.unique(np.concatenate([va, vb])):
        image = views[v].read()
        for side, view_ids in enumerate((va, vb)):
            at = view_ids == v
            if at.any():
                uv, _ = _project(views[v], midpoints[at])
                colour[side, at] = sample(image, uv[:, 0] - 0.5, uv[:, 1] - 0.5)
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


def chart_vertex_colours(vertices: np.ndarray, faces: np.ndarray, source: np.ndarray, labels: np.ndarray,
                         views: list[TextureView], gains: np.ndarray, blur: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The colour (n, 3) each chart vertex has in its chart's view — the photograph blurred by ``blur`` px
    (the colour of the surface around it, not of one misregistered pixel) times the view's gains — and
    whether it has one (n,). ``faces`` index the chart vertices, ``source`` gives their mesh vertices,
    ``labels`` the view of each face (−1: none)."""
    n = len(source)
    view_of = np.full(n, -1)
    view_of[faces[labels >= 0].ravel()] = np.repeat(labels[labels >= 0], 3)
    colour = np.zeros((n, 3))
    for v in np.unique(view_of[view_of >= 0]):
        at = np.flatnonzero(view_of == v)
        image = cv2.GaussianBlur(views[v].read(), (0, 0), blur)
        uv, _ = _project(views[v], vertices[source[at]])
        colour[at] = sample(image, uv[:, 0] - 0.5, uv[:, 1] - 0.5) * gains[v]
    return colour, view_of >= 0


def seam_corrections(colour: np.ndarray, used: np.ndarray, faces: np.ndarray, source: np.ndarray,
                     textured: np.ndarray, smoothness: float = 1.0, robust: float = 5.0) -> tuple[np.ndarray, dict]:
    """(n, 3) additive colour corrections per chart vertex that close the colour steps at the seams (the
    local seam levelling of Waechter et al.): least squares of (c_a + g_a) − (c_b + g_b) = 0 for the
    copies a, b of a vertex in two charts, weighted down where the step exceeds ``robust`` levels (a step
    from misregistered texture, not exposure), and, weighted by ``smoothness``, g_a − g_b = 0 along every
    edge inside a chart (the correction fades into the chart), with a small pull towards 0. ``colour``, ``used``:
    ``chart_vertex_colours``; ``faces`` index the chart vertices, ``source`` gives each one's mesh vertex;
    only ``textured`` faces take part. Also returns the mean colour step across seams before and after."""
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import splu

    n = len(source)
    # seams: consecutive copies of one mesh vertex
    order = np.flatnonzero(used)[np.argsort(source[used], kind="stable")]
    same = source[order[1:]] == source[order[:-1]]
    a, b = order[:-1][same], order[1:][same]
    if len(a) == 0:
        return np.zeros((n, 3)), {"seam_step_before": 0.0, "seam_step_after": 0.0}
    edges = np.sort(faces[textured][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges = np.unique(edges, axis=0)

    def laplacian(i, j, w):
        rows = np.concatenate([i, j, i, j])
        cols = np.concatenate([i, j, j, i])
        return coo_matrix((np.concatenate([w, w, -w, -w]), (rows, cols)), shape=(n, n))

    step = colour[b] - colour[a]  # g_a − g_b should equal this
    weight = 1 / np.maximum(1, np.abs(step).max(axis=1) / robust)
    A = (laplacian(a, b, weight) + laplacian(edges[:, 0], edges[:, 1], np.full(len(edges), smoothness))
         + 1e-3 * identity(n)).tocsc()
    rhs = np.zeros((n, 3))
    np.add.at(rhs, a, weight[:, None] * step)
    np.add.at(rhs, b, -weight[:, None] * step)
    g = splu(A).solve(rhs)
    g[~used] = 0
    after = step - (g[a] - g[b])
    return g, {"seam_step_before": round(float(np.abs(step).mean()), 2),
               "seam_step_after": round(float(np.abs(after).mean()), 2)}


def apply_corrections(atlases: list[np.ndarray], pixel: np.ndarray, face_page: np.ndarray, faces: np.ndarray,
                      textured: np.ndarray, g: np.ndarray, reach: float = 1.5) -> None:
    """Add to each atlas pixel the correction ``g`` (per chart vertex) interpolated over the face it lies
    in (barycentric); pixels up to ``reach`` px outside every face (the charts' padding) take a nearby
    face's extrapolation, so that filtering does not bleed uncorrected colour. Faces are rasterised in
    batches of equal square boxes (4, 8, 16 … px)."""
    f_all = np.flatnonzero(textured)
    for p in np.unique(face_page[f_all]):
        f_ids = f_all[face_page[f_all] == p]
        h, w = atlases[p].shape[:2]
        correction = np.zeros((h, w, 3), np.int16)
        inside = np.zeros((h, w), bool)  # a pixel some face covers: no padding value may replace it
        v = pixel[f_ids].astype(np.float32)  # (F, 3, 2)
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        ok = np.abs(det) > 1e-6
        f_ids, v, e1, e2, det = f_ids[ok], v[ok], e1[ok], e2[ok], det[ok]
        lengths = np.stack([np.linalg.norm(v[:, 2] - v[:, 1], axis=1), np.linalg.norm(e2, axis=1),
                            np.linalg.norm(e1, axis=1)], axis=1)
        heights = np.abs(det)[:, None] / np.maximum(lengths, 1e-6)  # of each corner over its opposite edge
        lo = np.floor(v.min(axis=1) - reach).astype(np.int64)
        size = (np.ceil(v.max(axis=1) + reach).astype(np.int64) - lo).max(axis=1)
        tier = np.maximum(4, 2 ** np.ceil(np.log2(np.maximum(size, 1))).astype(np.int64))
        values = g[faces[f_ids]].astype(np.float32)  # (F, 3 corners, 3 channels)
        for side in np.unique(tier):
            in_tier = np.flatnonzero(tier == side)
            gy, gx = (a.ravel() for a in np.mgrid[0:side, 0:side])
            for chunk in np.array_split(in_tier, max(1, -(-len(in_tier) * side * side // 1_000_000))):
                x = lo[chunk, 0, None] + gx[None]  # (C, side²)
                y = lo[chunk, 1, None] + gy[None]
                dx = x + np.float32(0.5) - v[chunk, 0, 0, None]
                dy = y + np.float32(0.5) - v[chunk, 0, 1, None]
                beta = (dx * e2[chunk, 1, None] - dy * e2[chunk, 0, None]) / det[chunk, None]
                gamma = (dy * e1[chunk, 0, None] - dx * e1[chunk, 1, None]) / det[chunk, None]
                alpha = 1 - beta - gamma
                # how far outside the face, px (0 inside): the largest of the three edges' distances
                out = np.maximum(np.maximum(-alpha * heights[chunk, 0, None], -beta * heights[chunk, 1, None]),
                                 -gamma * heights[chunk, 2, None])
                near = (out <= reach) & (x >= 0) & (x < w) & (y >= 0) & (y < h)
                c, k = np.nonzero(near)
                yy, xx, own = y[c, k], x[c, k], out[c, k] <= 0
                write = np.flatnonzero(own | ~inside[yy, xx])
                write = write[np.argsort(own[write], kind="stable")]  # a face's own pixels written last win
                c, k, yy, xx, own = c[write], k[write], yy[write], xx[write], own[write]
                value = (alpha[c, k, None] * values[chunk[c], 0] + beta[c, k, None] * values[chunk[c], 1]
                         + gamma[c, k, None] * values[chunk[c], 2])
                correction[yy, xx] = np.clip(np.round(value), -255, 255).astype(np.int16)
                inside[yy[own], xx[own]] = True
        atlases[p][:] = np.clip(atlases[p].astype(np.int16) + correction, 0, 255).astype(np.uint8)


def texture_mesh(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None,
                 views: list[TextureView], atlas_size: int = 4096, smoothness: float = 0.3,
                 padding: int = 2, level_exposure: bool = True, level_seams: bool = True) -> TexturedMesh:
    """The textured mesh of ``vertices``/``faces`` (world frame) seen by ``views``."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    pairs = face_adjacency(faces)
    candidates, quality = face_candidates(vertices, faces, views)
    neighbours = _neighbour_table(pairs, len(faces))
    labels = select_views(candidates, quality, neighbours, smoothness)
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
        h, w = views[chart_view[c]].height, views[chart_view[c]].width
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
    for v in np.unique(chart_view[chart_view >= 0]):  # each photograph read once
        image = views[v].read()
        for c in np.flatnonzero(chart_view == v):
            x0, y0, x1, y1 = box[c]
            patch = image[y0:y1, x0:x1].astype(np.float32) * gains[v]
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
    seams = {}
    if level_seams:
        colour, used = chart_vertex_colours(vertices, new_faces, unique % len(vertices), labels, views, gains)
        g, seams = seam_corrections(colour, used, new_faces, unique % len(vertices), textured)
        apply_corrections(atlases, pixel, face_page, new_faces, textured, g)
    stats = {**seams, "view_energy": round(view_energy(labels, candidates, quality, neighbours, smoothness), 1),
             "faces": len(faces), "views_used": int(len(np.unique(labels[textured]))),
             "untextured_faces": int(untextured.sum()), "charts": int(len(np.unique(chart[textured]))),
             "atlases": n_pages, "seam_edges": int(np.sum(labels[pairs[:, 0]] != labels[pairs[:, 1]])),
             "gain_range": [round(float(gains.min()), 3), round(float(gains.max()), 3)]}
    return TexturedMesh(new_vertices, new_faces, new_uv, face_page, atlases, labels, unique % len(vertices), stats)


def _round_up(n: int, step: int = 64) -> int:
    return max(step, -(-n // step) * step)
