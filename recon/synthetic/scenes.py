"""Synthetic scenes with exact ground truth: textured meshes rendered from known cameras.

Each scene is a triangle mesh (metres, z up) with a non-repeating procedural albedo (3D value noise
over several octaves, so no two surface patches look alike; ``seed`` picks the noise) and Lambertian
shading from a fixed light, so a surface point has the same colour in every view. Scenes: ``object``
(boxes, a sphere and a cylinder on textured ground, a ring of 24 views), ``building`` (a house seen
along an arc of 14 views) and ``texture`` (what breaks matching and stereo: a textureless block
beside a wall of one repeated brick pattern, on textured ground; a ring of 24 views) and ``rings``
(the object's mesh seen from three rings at 12°, 30° and 52° elevation, a third of the views on
each: a capture whose rings look alike only within themselves) and ``street`` (façades of varied set-back
and height on both sides of a street, a curved tower among them, seen by 20 views walking down it and
looking 30° to the left and right in turn: grazing façades and far ground) and ``aerial`` (a drone
survey: a serpentine grid of views 8 m apart, 40 m over rolling terrain with buildings of 3–15 m,
looking down and 10° forward along the flight line, 100 views by default and any number up to the
hundreds of a real survey; the terrain grows with the grid). Rendering casts one ray per sub-pixel
(Open3D's CPU ray caster), 2×2 super-sampled for the colour; the depth is the exact z-depth of the ray
through each pixel centre.

Layout written by ``write_scene(name, out)``::

    out/images/view_XX.png      rendered photographs (8-bit RGB)
    out/gt/sparse/              COLMAP text model of the true PINHOLE cameras (cam_from_world)
    out/gt/depth/view_XX.pfm    z-depth in metres of each pixel centre, inf where the ray misses
    out/gt/mesh.ply             the scene mesh
    out/gt/points.ply           200 000 points sampled uniformly on the parts seen by a camera
    out/scene.json              name, image size, seed, extent (diagonal of the mesh's bounding box, m)

Conventions: x = K (R X + t), COLMAP's pixel centres (pixel (0, 0) is centred at (0.5, 0.5)).
Usage: ``recon synth OUT --scene object [--views N] [--size WxH] [--seed S]``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

SCENES = ("object", "building", "texture", "rings", "street", "aerial")
DEFAULT_VIEWS = {"object": 24, "building": 14, "texture": 24, "rings": 150, "street": 20, "aerial": 100}
RING_ELEVATIONS_DEG = (12.0, 30.0, 52.0)
DEFAULT_SEED = 7
LIGHT = np.array([0.4, -0.3, 0.85]) / np.linalg.norm([0.4, -0.3, 0.85])


@dataclass
class View:
    name: str
    K: np.ndarray
    R: np.ndarray  # cam_from_world
    t: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target`` (x right, y down, z forward)."""
    center, target = np.asarray(center, float), np.asarray(target, float)
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center


def _box(size, center):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(*size)
    m.translate(np.asarray(center, float) - np.asarray(size, float) / 2)
    return m


def _subdivide(mesh, max_edge: float):
    """Split big triangles so points sampled per vertex and per triangle stay dense."""
    while True:
        v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2).max()
        if edges <= max_edge:
            return mesh
        mesh = mesh.subdivide_midpoint(1)


def build_mesh(name: str, views: int | None = None):
    """The scene's triangle mesh (Open3D legacy), metres, z up, ground at z = 0 (the aerial scene's
    terrain rolls up to 2.6 m about it and covers the footprints of its ``views`` cameras)."""
    import open3d as o3d

    if name in ("object", "rings"):
        parts = [_box((4.0, 4.0, 0.02), (0, 0, -0.01)),
                 _box((0.8, 0.6, 0.5), (0, 0, 0.25)),
                 _box((0.3, 0.3, 0.3), (0.5, -0.45, 0.15))]
        sphere = o3d.geometry.TriangleMesh.create_sphere(0.3, resolution=40)
        sphere.translate((-0.1, 0.05, 0.8))
        cylinder = o3d.geometry.TriangleMesh.create_cylinder(0.15, 0.9, resolution=40)
        cylinder.translate((-0.6, 0.5, 0.45))
        parts += [sphere, cylinder]
    elif name == "texture":
        parts = [_box((4.0, 4.0, 0.02), (0, 0, -0.01)),
                 _box(*TEXTURELESS_BLOCK),
                 _box(*REPEATED_WALL)]
    elif name == "building":
        parts = [_box((14.0, 10.0, 0.05), (0, 0, -0.025)),
                 _box((5.0, 2.0, 3.0), (0, 0, 1.5)),          # main block
                 _box((2.0, 3.0, 2.0), (-3.5, 0.5, 1.0)),     # wing
                 _box((1.2, 0.6, 0.8), (1.0, 1.3, 0.4)),      # porch
                 _box((5.2, 2.2, 0.2), (0, 0, 3.1)),          # roof slab
                 _box((0.8, 0.8, 0.9), (1.6, -0.2, 3.65))]    # chimney block
    elif name == "street":
        parts = [_box((40.0, 16.0, 0.05), (0, 0, -0.025))]
        for side in (1, -1):
            x = -18.0
            for width, setback, height in STREET_BLOCKS[::side]:
                parts.append(_box((width, 4.0, height), (x + width / 2, side * (5.0 + setback + 2.0), height / 2)))
                x += width
        tower = o3d.geometry.TriangleMesh.create_cylinder(1.4, 10.0, resolution=48)  # a curved façade
        tower.translate((3.0, 5.4, 5.0))
        parts += [tower, _box((1.2, 1.2, 0.9), (-4.0, -3.6, 0.45)), _box((2.4, 0.8, 1.1), (6.0, 3.9, 0.55))]
    elif name == "aerial":
        centres = aerial_centres(views or DEFAULT_VIEWS[name])
        lo, hi = centres[:, :2].min(0) - AERIAL_MARGIN, centres[:, :2].max(0) + AERIAL_MARGIN
        parts = [_terrain(lo, hi)] + _buildings(lo, hi)
    else:
        raise ValueError(f"unknown synthetic scene {name!r}; choose from {', '.join(SCENES)}")
    mesh = o3d.geometry.TriangleMesh()
    for p in parts:
        mesh += p
    mesh.remove_duplicated_vertices()
    return mesh


# the street's blocks along each side, from x = −18 m: (width, set back from y = ±5 m, height), metres
STREET_BLOCKS = ((4.0, 0.0, 6.0), (5.0, 0.8, 8.5), (3.5, 0.3, 5.0), (6.0, 1.2, 9.0), (4.5, 0.0, 7.0),
                 (5.0, 0.6, 6.0), (4.0, 0.2, 8.0), (4.0, 1.0, 5.5))

# the aerial survey: altitude and grid spacing (m), forward tilt of the camera (degrees), terrain margin
# around the grid (m: beyond the widest footprint, 24 m to the side at 40 m) and building lots (m)
AERIAL_ALTITUDE, AERIAL_SPACING, AERIAL_TILT_DEG, AERIAL_MARGIN, AERIAL_LOT = 40.0, 8.0, 10.0, 36.0, 16.0


def terrain_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height of the aerial scene's terrain (m) at ground coordinates x, y (m)."""
    return 2.0 * np.sin(x / 23.0) * np.cos(y / 31.0) + 0.6 * np.sin(x / 7.3 + 1.0) * np.sin(y / 9.1)


def _terrain(lo, hi, step: float = 1.0):
    """A height-field mesh over the rectangle lo–hi, ``step`` metres between vertices."""
    import open3d as o3d

    xs = np.arange(lo[0], hi[0] + step / 2, step)
    ys = np.arange(lo[1], hi[1] + step / 2, step)
    X, Y = np.meshgrid(xs, ys)
    vertices = np.c_[X.ravel(), Y.ravel(), terrain_height(X, Y).ravel()]
    idx = np.arange(len(vertices)).reshape(len(ys), len(xs))
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    triangles = np.r_[np.c_[a, b, c], np.c_[a, c, d]]  # counter-clockwise seen from above
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))


def _buildings(lo, hi) -> list:
    """Boxes on lots of AERIAL_LOT metres: about 60 % of the lots built, 5–11 m wide, 3–15 m high, turned
    by up to 45°, sunk 1 m below the terrain's lowest point under them. A lot's building depends only on
    the lot, so a bigger survey contains a smaller one's."""
    out = []
    for i in range(int(np.floor(lo[0] / AERIAL_LOT)), int(np.ceil(hi[0] / AERIAL_LOT))):
        for j in range(int(np.floor(lo[1] / AERIAL_LOT)), int(np.ceil(hi[1] / AERIAL_LOT))):
            rng = np.random.default_rng([i + 10_000, j + 10_000])
            if rng.random() > 0.6:
                continue
            w, d, h = rng.uniform(5, 11), rng.uniform(5, 11), rng.uniform(3, 15)
            cx, cy = (np.array([i, j]) + 0.5 + rng.uniform(-0.12, 0.12, 2)) * AERIAL_LOT
            corners = np.array([[sx * w / 2, sy * d / 2] for sx in (-1, 1) for sy in (-1, 1)])
            base = terrain_height(cx + corners[:, 0], cy + corners[:, 1]).min() - 1.0
            box = _box((w, d, h + 1.0), (0, 0, 0))
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            box.rotate(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]), (0, 0, 0))
            box.translate((cx, cy, base + (h + 1.0) / 2))
            out.append(box)
    return out


def aerial_centres(n: int) -> np.ndarray:
    """Camera centres (n×3, m) of the aerial survey: rows AERIAL_SPACING apart, flown back and forth."""
    cols = int(np.ceil(np.sqrt(n)))
    grid = [(r, c if r % 2 == 0 else cols - 1 - c) for r in range(-(-n // cols)) for c in range(cols)][:n]
    return np.array([[c * AERIAL_SPACING, r * AERIAL_SPACING, AERIAL_ALTITUDE] for r, c in grid], float)


# the texture scene's parts: (size, centre), metres
TEXTURELESS_BLOCK = ((0.9, 0.7, 0.6), (-0.45, 0.3, 0.3))
REPEATED_WALL = ((0.1, 1.6, 0.9), (0.75, 0.0, 0.45))


def cameras(name: str, width: int = 640, height: int = 480, views: int | None = None) -> list[View]:
    """The scene's true cameras: ``views`` (default ``DEFAULT_VIEWS[name]``) spread along its path; with
    the default counts neighbouring views are at most 15° apart (periodic textures and wide gaps
    mislead SfM; the aerial survey turns by 20° between rows 8 m apart, under footprints 47 m wide)."""
    f = 0.85 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    if name not in SCENES:
        raise ValueError(f"unknown synthetic scene {name!r}; choose from {', '.join(SCENES)}")
    n = views or DEFAULT_VIEWS[name]
    centres = aerial_centres(n) if name == "aerial" else None
    out = []
    for i in range(n):
        if name in ("object", "texture"):
            a = 2 * np.pi * i / n
            c = (2.6 * np.cos(a), 2.6 * np.sin(a), 1.5 + 0.2 * np.sin(3 * a))
            R, t = look_at(c, (0, 0, 0.4))
        elif name == "rings":  # ring i % 3, views on it 360° / (n / 3) apart, staggered between rings
            ring, k, per_ring = i % 3, i // 3, -(-n // 3)
            a = 2 * np.pi * (k + ring / 3) / per_ring
            e = np.deg2rad(RING_ELEVATIONS_DEG[ring])
            c = (2.8 * np.cos(e) * np.cos(a), 2.8 * np.cos(e) * np.sin(a), 0.4 + 2.8 * np.sin(e))
            R, t = look_at(c, (0, 0, 0.4))
        elif name == "aerial":  # along the row's flight line, looking down and AERIAL_TILT_DEG forward
            c = centres[i]
            forward = np.array([1.0 if round(c[1] / AERIAL_SPACING) % 2 == 0 else -1.0, 0, 0])
            tilt = np.radians(AERIAL_TILT_DEG)
            z = np.cos(tilt) * np.array([0, 0, -1.0]) + np.sin(tilt) * forward
            x = np.cross(z, forward)
            x /= np.linalg.norm(x)
            R = np.stack([x, np.cross(z, x), z])
            t = -R @ c
        elif name == "street":  # walking down the street, looking 30° to the left and right in turn
            x = -8.0 + 16.0 * i / max(n - 1, 1)
            yaw = np.deg2rad(30.0 if i % 2 == 0 else -30.0)
            c = np.array([x, 0.4 if i % 2 == 0 else -0.4, 1.7])
            R, t = look_at(c, c + (np.cos(yaw), np.sin(yaw), -0.12))
        else:  # building: an arc of 120°
            a = np.deg2rad(-150 + 120 * i / max(n - 1, 1))
            c = (9.0 * np.cos(a), 9.0 * np.sin(a), 1.7)
            R, t = look_at(c, (-0.5, 0.3, 1.4))
        out.append(View(f"view_{i:02d}.png" if n <= 100 else f"view_{i:03d}.png", K, R, t, width, height))
    return out


def value_noise(points: np.ndarray, frequency: float, table: np.ndarray) -> np.ndarray:
    """Smooth, non-periodic noise in [0, 1], one column per column of ``table`` (a hashed lattice of
    random values), at ``frequency`` cells per metre: trilinear with smoothstep weights."""
    p = points * frequency
    base = np.floor(p).astype(np.int64)
    w = (p - base).astype(np.float32)
    w = w * w * (3 - 2 * w)
    out = np.zeros((len(points), table.shape[1]), np.float32)
    _accumulate_corners(base, w, table, out)
    return out


@njit(cache=True)
def _accumulate_corners(base, w, table, out):
    """out[i] = Σ over the 8 lattice corners of cell ``base[i]`` of trilinear weight × table[hash(corner)]."""
    mask = len(table) - 1
    one = np.float32(1)
    for i in range(len(base)):
        hx, hy, hz = base[i, 0] * 73856093, base[i, 1] * 19349663, base[i, 2] * 83492791
        for dx in range(2):
            wx = w[i, 0] if dx else one - w[i, 0]
            for dy in range(2):
                wxy = wx * (w[i, 1] if dy else one - w[i, 1])
                hxy = (hx + dx * 73856093) ^ (hy + dy * 19349663)
                for dz in range(2):
                    weight = wxy * (w[i, 2] if dz else one - w[i, 2])
                    row = (hxy ^ (hz + dz * 83492791)) & mask
                    for c in range(out.shape[1]):
                        out[i, c] += weight * table[row, c]


def scene_albedo(name: str, points: np.ndarray, seed: int = DEFAULT_SEED) -> np.ndarray:
    """RGB albedo in [0, 1] of surface points of scene ``name``: the noise everywhere, but in the texture
    scene a uniform grey block and a wall of identical bricks (0.2 × 0.1 m, light mortar), and in the
    aerial scene, seen from 40 m, noise cells 2.5 m wide and more rather than 33 cm."""
    rgb = albedo(points, seed, base_frequency=0.4 if name == "aerial" else 3.0)
    if name == "texture":
        def inside(part, margin=1e-3):
            size, centre = (np.asarray(v, float) for v in part)
            return np.all(np.abs(points - centre) <= size / 2 + margin, axis=1)

        rgb[inside(TEXTURELESS_BLOCK)] = 0.62
        wall = inside(REPEATED_WALL)
        y, z = points[wall, 1], points[wall, 2]
        row = np.floor(z / 0.1)
        u = np.mod(y + 0.1 * (row % 2), 0.2)  # bricks offset every other row
        mortar = (np.mod(z, 0.1) < 0.012) | (u < 0.012)
        rgb[wall] = np.where(mortar[:, None], [0.85, 0.83, 0.78], [0.62, 0.27, 0.18])
    return rgb


def albedo(points: np.ndarray, seed: int = DEFAULT_SEED, base_frequency: float = 3.0) -> np.ndarray:
    """RGB albedo in [0, 1] of surface points (N×3 metres), the same from every view."""
    table = np.random.default_rng(seed).random((1 << 16, 3), dtype=np.float32)
    rgb = np.zeros((len(points), 3), np.float32)
    total = 0.0
    for octave in range(6):
        amp = 0.7 ** octave
        total += amp
        rgb += amp * value_noise(points, base_frequency * 2**octave, table)
    rgb /= total
    grey = rgb.mean(1, keepdims=True)
    rgb = 0.5 + 2.2 * (rgb - 0.5) + 0.6 * (rgb - grey)  # stretch contrast: noise sums crowd 0.5
    return np.clip(rgb, 0.02, 0.98)


def _ray_scene(mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def _cast(scene, view: View, u: np.ndarray, v: np.ndarray):
    """Hit distance in units of the ray direction, whose camera-frame z is 1 (so t = z-depth)."""
    import open3d as o3d

    pix = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs = (np.linalg.inv(view.K) @ pix.T).T @ view.R  # camera rays rotated into the world
    origins = np.broadcast_to(view.center, dirs.shape)
    rays = o3d.core.Tensor(np.hstack([origins, dirs]).astype(np.float32))
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy().astype(np.float64)
    normals = hit["primitive_normals"].numpy().astype(np.float64)
    return t, origins + dirs * np.where(np.isfinite(t), t, 0)[:, None], normals


def render(scene, view: View, supersample: int = 2, name: str = "object",
           seed: int = DEFAULT_SEED) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 H×W×3, z-depth float32 H×W with inf where nothing is hit) of scene ``name``'s mesh
    (ray-casting ``scene``)."""
    h, w, s = view.height, view.width, supersample
    sub = (np.arange(s) + 0.5) / s
    u = (np.arange(w)[None, :, None, None] + sub[None, None, None, :]).repeat(h, 0).repeat(s, 2)
    v = (np.arange(h)[:, None, None, None] + sub[None, None, :, None]).repeat(w, 1).repeat(s, 3)
    t, points, normals = _cast(scene, view, u.ravel(), v.ravel())
    hit = np.isfinite(t)
    colour = np.tile([0.55, 0.62, 0.70], (len(t), 1))  # flat sky
    shade = 0.35 + 0.65 * np.abs(normals[hit] @ LIGHT)
    colour[hit] = scene_albedo(name, points[hit], seed) * shade[:, None]
    rgb = colour.reshape(h, w, s * s, 3).mean(axis=2)
    uc, vc = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    depth, _, _ = _cast(scene, view, uc.ravel(), vc.ravel())
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), depth.reshape(h, w).astype(np.float32)


def _visible_samples(mesh, scene, views: list[View], n: int, seed: int = 0) -> np.ndarray:
    """``n`` points sampled uniformly on the surface, kept where at least one camera sees them."""
    import trimesh

    tm = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False)
    pts, _ = trimesh.sample.sample_surface(tm, 4 * n, seed=seed)
    seen = np.zeros(len(pts), bool)
    for view in views:
        X = pts @ view.R.T + view.t
        z = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (X @ view.K.T)[:, :2] / z[:, None]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        idx = np.flatnonzero(inside & ~seen)
        if len(idx) == 0:
            continue
        t, _, _ = _cast(scene, view, uv[idx, 0], uv[idx, 1])
        seen[idx[np.abs(t - z[idx]) < 1e-3 * z[idx] + 1e-4]] = True
    pts = pts[seen]
    rng = np.random.default_rng(seed)
    return pts[rng.choice(len(pts), size=min(n, len(pts)), replace=False)]


def write_scene(name: str, out: Path, width: int = 640, height: int = 480, n_views: int | None = None,
                views: int | None = None, seed: int = DEFAULT_SEED) -> Path:
    """Render scene ``name`` into ``out`` (see the module docstring) from ``views`` cameras spread along its
    path (default: the scene's own count), only the first ``n_views`` of them when given; returns ``out``."""
    import cv2

    from recon.io.colmap_model import write_cameras_model
    from recon.io.maps import write_pfm
    from recon.io.ply import PointCloud, write_mesh, write_ply

    out = Path(out)
    mesh = build_mesh(name, views)
    views = cameras(name, width, height, views)[:n_views]
    scene = _ray_scene(mesh)
    (out / "images").mkdir(parents=True, exist_ok=True)
    for view in views:
        rgb, depth = render(scene, view, name=name, seed=seed)
        cv2.imwrite(str(out / "images" / view.name), rgb[..., ::-1])
        write_pfm(out / "gt" / "depth" / (Path(view.name).stem + ".pfm"), depth)
    write_cameras_model(out / "gt" / "sparse", {v.name: (v.K, v.R, v.t, v.width, v.height) for v in views})
    write_mesh(out / "gt" / "mesh.ply", np.asarray(mesh.vertices), np.asarray(mesh.triangles))
    write_ply(out / "gt" / "points.ply", PointCloud(_visible_samples(mesh, scene, views, 200_000)))
    lo, hi = mesh.get_min_bound(), mesh.get_max_bound()
    (out / "scene.json").write_text(json.dumps({
        "name": name, "width": width, "height": height, "seed": seed, "views": [v.name for v in views],
        "extent_m": float(np.linalg.norm(hi - lo)), "bbox_min": lo.tolist(), "bbox_max": hi.tolist()}, indent=2))
    return out


def stereo_pair(name: str, left: View, baseline: float):
    """A rectified stereo pair of the scene: the left camera ``left`` (e.g. one of ``cameras(name)``),
    the right one the same orientation moved ``baseline`` metres along the left camera's x axis.
    Returns (left RGB, right RGB, left z-depth), so the true disparity is f·B/Z."""
    scene = _ray_scene(build_mesh(name))
    right = View("right.png", left.K, left.R, left.t - np.array([baseline, 0.0, 0.0]), left.width, left.height)
    rgb_l, depth = render(scene, left, name=name)
    rgb_r, _ = render(scene, right, name=name)
    return rgb_l, rgb_r, depth


def load_views(root: Path) -> list[View]:
    """The true cameras of a scene written by ``write_scene``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(Path(root) / "gt" / "sparse"))
    views = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        views.append(View(image.name, cam.calibration_matrix(), pose.rotation.matrix(),
                          np.asarray(pose.translation), cam.width, cam.height))
    return views
