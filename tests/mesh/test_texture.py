"""Texturing on a plane with a known pattern: view selection, atlas, exposure levelling and the files."""

from __future__ import annotations

import numpy as np
import pytest

from recon.mesh.render import psnr, render
from recon.mesh.texture import TextureView, face_adjacency, select_views, texture_mesh


def checker(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """RGB uint8 of a fine pattern on the plane z = 0: 2 cm checks, one colour per check."""
    i, j = np.floor(x / 0.02).astype(int), np.floor(y / 0.02).astype(int)
    r = (37 * i + 11 * j) % 200 + 40
    return np.stack([r, (i + j) % 2 * 160 + 60, 255 - r], -1).astype(np.uint8)


def look_down(centre, target=(0.0, 0.0, 0.0)):
    from recon.synthetic.scenes import look_at

    return look_at(np.asarray(centre, float), np.asarray(target, float), up=(0.0, 1.0, 0.0))


def photograph(K, R, t, width, height, gain=1.0) -> np.ndarray:
    """The plane z = 0 seen by a camera: the pattern where each pixel's ray meets it."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([cols, rows, np.ones_like(cols)], -1) @ np.linalg.inv(K).T @ R
    centre = -R.T @ t
    depth = -centre[2] / rays[..., 2]
    X = centre + rays * depth[..., None]
    return np.clip(checker(X[..., 0], X[..., 1]) * gain, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def plane():
    n = 21  # a 1 m square of 800 faces: far coarser than the pattern
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    vertices = np.c_[xs.ravel(), ys.ravel(), np.zeros(n * n)]
    k = np.arange(n * n).reshape(n, n)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, 1:].ravel(), k[1:, :-1].ravel()
    faces = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    # faces towards +z (the cameras): the winding must give normals facing them
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    faces[normals[:, 2] < 0] = faces[normals[:, 2] < 0][:, ::-1]
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    views = []
    for centre, gain in (((-0.3, 0.0, 1.2), 1.0), ((0.3, 0.0, 1.2), 1.3)):  # the second one brighter
        R, t = look_down(centre)
        views.append(TextureView.of(K, R, t, photograph(K, R, t, 640, 480, gain)))
    colors = checker(vertices[:, 0], vertices[:, 1])
    return vertices, faces, colors, views, K


def test_face_adjacency_and_the_smoothness_of_the_view_selection():
    faces = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    assert sorted(map(tuple, np.sort(face_adjacency(faces), axis=1))) == [(0, 1), (1, 2), (2, 3)]
    # a strip where views 0 and 1 alternate as the best by a little, and only view 0 sees the last face:
    # with smoothness the optimum is view 0 everywhere (energy 0.2), which belief propagation finds;
    # iterated conditional modes alone stopped in a local minimum with a seam before the last face
    label = np.array([[0, 1], [1, 0], [0, 1], [1, 0], [0, -1]])  # each face's candidates, best first
    quality = np.array([[1.0, 0.9], [1.0, 0.9], [1.0, 0.9], [1.0, 0.9], [1.0, 0.0]])
    neighbours = np.array([[1, -1, -1], [0, 2, -1], [1, 3, -1], [2, 4, -1], [3, -1, -1]])
    assert list(select_views(label, quality, neighbours, smoothness=0.0)) == [0, 1, 0, 1, 0]
    assert list(select_views(label, quality, neighbours, smoothness=0.5)) == [0, 0, 0, 0, 0]
    unseen_label, unseen = np.array([[-1, -1], [0, 1]]), np.array([[0.0, 0.0], [1.0, 0.5]])
    assert list(select_views(unseen_label, unseen, np.array([[1, -1, -1], [0, -1, -1]]), 0.5)) == [-1, 0]


def test_face_candidates_keep_the_best_views_by_projected_area(plane):
    """The running top-2 is the first two of all four views ranked (by projected area, ties to the lower
    index: view 3 is view 0 again), and the nearer copy of view 0 ranks above view 0 wherever both see a
    face."""
    from recon.mesh.texture import face_candidates

    vertices, faces, _, views, _ = plane
    nearer = TextureView.of(views[0].K, views[0].R, views[0].t * 0.8, np.zeros((480, 640, 3), np.uint8))
    four = [views[0], views[1], nearer, views[0]]
    label, area = face_candidates(vertices, faces, four, candidates=2)
    all_label, all_area = face_candidates(vertices, faces, four, candidates=4)
    assert np.array_equal(label, all_label[:, :2]) and np.array_equal(area, all_area[:, :2])
    assert np.all(np.diff(all_area, axis=1) <= 0)
    assert np.all(all_label[all_area[:, 0] == all_area[:, 1], 1] != 0)  # a tie keeps index order
    both = (all_label == 2).any(axis=1) & (all_label == 0).any(axis=1)
    assert both.mean() > 0.3
    assert np.all(np.argmax(all_label[both] == 2, axis=1) < np.argmax(all_label[both] == 0, axis=1))


def test_the_texture_reproduces_the_pattern_from_a_new_view(plane):
    vertices, faces, colors, views, K = plane
    textured = texture_mesh(vertices, faces, colors, views, atlas_size=1024)
    assert textured.stats["untextured_faces"] == 0 and set(textured.face_view) <= {0, 1}
    assert textured.stats["atlases"] == 1 and len(textured.uv) == len(textured.vertices)
    assert np.all((textured.uv >= 0) & (textured.uv <= 1))
    gains = textured.stats["gain_range"]
    R, t = look_down((0.0, 0.2, 1.0))
    truth = photograph(K, R, t, 640, 480)
    ours, hit = render(textured.vertices, textured.faces, K, R, t, 640, 480, uv=textured.uv,
                       texture=textured.atlases[0])
    coloured, _ = render(vertices, faces, K, R, t, 640, 480, vertex_colors=colors)
    inner = hit.copy()
    inner[:, :40] = inner[:, -40:] = False  # away from the plane's border
    assert inner.mean() > 0.5
    assert psnr(ours, truth, inner) > psnr(coloured, truth, inner) + 8
    # the two views are levelled: their gains (the smallest and the largest) are 1.3 apart
    assert gains[1] / gains[0] == pytest.approx(1.3, rel=0.08)


def test_photographs_are_read_on_demand_a_few_times_each_and_seams_are_levelled(plane):
    """The views' photographs are read when texturing needs them — at most three times each (exposure
    gains, seam colours, atlas), never all held for the stage — and seam levelling closes the colour step
    between the plane's two views (one 30 % brighter, vignetted towards its right edge), measured in the
    atlases: the colours of each vertex's two copies."""
    from recon.mesh.texture import sample

    vertices, faces, colors, views, K = plane
    reads = [0] * len(views)
    y, x = np.mgrid[0:480, 0:640]
    shade = 1 - 0.35 * np.clip((x - 320) / 320, 0, 1) ** 2

    def reader(k):
        def read():
            reads[k] += 1
            image = views[k].read()
            return np.clip(image * shade[..., None], 0, 255).astype(np.uint8) if k == 1 else image
        return read

    def seam_step(textured) -> float:
        atlas = textured.atlases[0]
        h, w = atlas.shape[:2]
        colour = sample(atlas, textured.uv[:, 0] * w - 0.5, (1 - textured.uv[:, 1]) * h - 0.5).astype(float)
        order = np.argsort(textured.source_vertex, kind="stable")
        same = textured.source_vertex[order[1:]] == textured.source_vertex[order[:-1]]
        return float(np.abs(colour[order[1:][same]] - colour[order[:-1][same]]).mean())

    counted = [TextureView(v.K, v.R, v.t, v.width, v.height, reader(k)) for k, v in enumerate(views)]
    levelled = texture_mesh(vertices, faces, colors, counted, atlas_size=1024, smoothness=0.0)
    assert 1 <= max(reads) <= 3
    plain = texture_mesh(vertices, faces, colors, counted, atlas_size=1024, smoothness=0.0, level_seams=False)
    assert seam_step(levelled) < 0.7 * seam_step(plain)  # measured 1.95 against 3.22 levels


def test_textured_files_read_back_in_trimesh(plane, tmp_path):
    import cv2
    import trimesh

    from recon.io.textured import write_textured_glb, write_textured_obj

    vertices, faces, colors, views, K = plane
    textured = texture_mesh(vertices, faces, colors, views, atlas_size=1024)
    atlas = cv2.imencode(".png", textured.atlases[0][..., ::-1])[1].tobytes()
    normals = np.tile([0.0, 0.0, 1.0], (len(textured.vertices), 1))
    args = (textured.vertices, normals, textured.uv, textured.faces, textured.face_atlas, [atlas])
    write_textured_glb(tmp_path / "t.glb", *args)
    files = write_textured_obj(tmp_path / "t.obj", *args)
    assert [f.name for f in files] == ["t.obj", "t.mtl", "t_0.png"]
    for path in (tmp_path / "t.glb", tmp_path / "t.obj"):
        mesh = trimesh.load(path, force="mesh")
        assert len(mesh.faces) == len(faces) and mesh.visual.kind == "texture"
        image = np.asarray(mesh.visual.material.baseColorTexture if path.suffix == ".glb"
                           else mesh.visual.material.image)
        assert image.shape[:2] == textured.atlases[0].shape[:2]
        R, t = look_down((0.0, 0.0, 1.0))
        seen, hit = render(mesh.vertices, mesh.faces, K, R, t, 320, 240, uv=mesh.visual.uv,
                           texture=np.asarray(image)[..., :3])
        assert hit.mean() > 0.5 and seen[hit].std(axis=0).min() > 20  # the pattern, not one colour
