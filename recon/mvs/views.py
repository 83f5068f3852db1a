"""Dense views from a sparse model: undistortion to PINHOLE at the dense processing size, source-view
selection and depth ranges from the sparse points."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recon import ReconError
from recon.camera.projection import project, to_unified
from recon.io.images import write_png


@dataclass
class DenseView:
    name: str
    K: np.ndarray          # PINHOLE intrinsics of the undistorted, resized image (COLMAP convention)
    R: np.ndarray          # cam_from_world
    t: np.ndarray
    width: int
    height: int
    point_ids: np.ndarray  # sparse points the view observes
    sources: list[int] = field(default_factory=list)  # indices of the selected source views
    depth_range: tuple[float, float] = (0.0, 0.0)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def _scaled_pinhole(camera, max_size: int) -> tuple[np.ndarray, int, int, float]:
    from recon.camera import model_id

    unified = to_unified(model_id(camera.model.name), np.asarray(camera.params))
    scale = min(1.0, max_size / max(camera.width, camera.height)) if max_size else 1.0
    w, h = int(round(camera.width * scale)), int(round(camera.height * scale))
    sx, sy = w / camera.width, h / camera.height
    K = np.array([[unified[0] * sx, 0, unified[2] * sx], [0, unified[1] * sy, unified[3] * sy], [0, 0, 1]])
    return K, w, h, unified


def undistort_maps(camera, max_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(map_x, map_y, K, width, height): for cv2.remap from the original image to a PINHOLE image with
    the same focal lengths and principal point, scaled so the longer side is at most ``max_size``."""
    K, w, h, unified = _scaled_pinhole(camera, max_size)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1], np.ones(u.size)], axis=1)
    pix = project(rays, unified) - 0.5  # COLMAP → OpenCV pixel convention for remap
    return (pix[:, 0].reshape(h, w).astype(np.float32), pix[:, 1].reshape(h, w).astype(np.float32), K, w, h)


def load_views(rec, images_dir: Path, out_dir: Path, max_size: int) -> tuple[list[DenseView], dict[int, np.ndarray]]:
    """Undistort every registered image of ``rec`` (pycolmap.Reconstruction) into ``out_dir``/NAME.png;
    returns the views (sorted by name) and the sparse points (id → xyz)."""
    maps = {}
    views = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        if image.camera_id not in maps:
            maps[image.camera_id] = undistort_maps(cam, max_size)
        mx, my, K, w, h = maps[image.camera_id]
        target = out_dir / (Path(image.name).stem + ".png")
        if not target.exists():
            src = cv2.imread(str(images_dir / image.name), cv2.IMREAD_COLOR)
            if src is None:
                raise ReconError(f"{images_dir / image.name}: cannot be read for the dense stage")
            if src.shape[1] != cam.width or src.shape[0] != cam.height:
                raise ReconError(f"{image.name}: {src.shape[1]}x{src.shape[0]} px on disk but "
                                 f"{cam.width}x{cam.height} in the sparse model")
            write_png(target, cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        pose = image.cam_from_world()
        ids = np.array([p.point3D_id for p in image.points2D if p.has_point3D()], np.int64)
        views.append(DenseView(image.name, K, pose.rotation.matrix(), np.asarray(pose.translation), w, h, ids))
    points = {pid: np.asarray(p.xyz) for pid, p in rec.points3D.items()}
    return views, points


def _angle_weight(angle_deg: np.ndarray, lo: float = 5.0, hi: float = 30.0) -> np.ndarray:
    """1 inside [lo, hi] degrees, falling off quadratically outside."""
    return np.where(angle_deg < lo, (angle_deg / lo) ** 2, np.where(angle_deg > hi, (hi / angle_deg) ** 2, 1.0))


def select_sources(views: list[DenseView], points: dict[int, np.ndarray], num_sources: int = 5,
                   margin: float = 0.2) -> None:
    """Fill each view's ``sources`` (ranked by the triangulation-angle-weighted count of shared sparse
    points, penalised by a scale ratio far from 1; at least 10 shared) and ``depth_range`` (1st–99th
    percentile of its sparse points' depths, widened by ``margin``). Per view, every observation of
    its points by another view is scored at once: the cost is Σ over points of (views seeing it)²."""
    ids = np.array(sorted(points), np.int64)
    X_all = np.stack([points[i] for i in ids]) if len(ids) else np.zeros((0, 3))
    seen = []  # per view: the rows of X_all it observes, each once
    for v in views:
        wanted = np.unique(v.point_ids)
        rows = np.minimum(np.searchsorted(ids, wanted), max(len(ids) - 1, 0))
        seen.append(rows[ids[rows] == wanted] if len(ids) else np.zeros(0, np.int64))
    # the observations sorted by point: for each point, the views that see it
    obs_view = np.concatenate([np.full(len(r), k) for k, r in enumerate(seen)]) if views else np.zeros(0, np.int64)
    obs_point = np.concatenate(seen) if views else np.zeros(0, np.int64)
    order = np.argsort(obs_point, kind="stable")
    obs_view = obs_view[order]
    counts = np.bincount(obs_point, minlength=len(ids))
    first = np.cumsum(counts) - counts
    centres = np.stack([v.center for v in views]) if views else np.zeros((0, 3))
    for r, ref in enumerate(views):
        rows = seen[r]
        if len(rows) == 0:
            continue
        X = X_all[rows]
        depth = (X @ ref.R.T + ref.t)[:, 2]
        depth = depth[depth > 0]
        if len(depth) == 0:
            continue
        lo, hi = np.percentile(depth, 1), np.percentile(depth, 99)
        ref.depth_range = (lo * (1 - margin), hi * (1 + margin))
        # every (other view, point of this view) it also sees
        n = counts[rows]
        local = np.repeat(np.arange(len(rows)), n)
        src = obs_view[first[rows][local] + np.arange(int(n.sum())) - (np.cumsum(n) - n)[local]]
        other = src != r
        local, src = local[other], src[other]
        a = X - ref.center  # per point of the reference
        na = np.sqrt(np.einsum("ij,ij->i", a, a))[local]
        a = a[local]
        b = X[local] - centres[src]
        nb = np.sqrt(np.einsum("ij,ij->i", b, b))
        angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b) / (na * nb), -1, 1)))
        shared = np.bincount(src, minlength=len(views))
        weight = np.bincount(src, _angle_weight(angle), minlength=len(views))
        # the median distance ratio per source view: the middle of its sorted ratios
        ratio = nb / na
        by_ratio = np.argsort(ratio)
        view_key = src[by_ratio].astype(np.int16 if len(views) < 2**15 else np.int64)  # 16 bits: a radix sort
        ratio = ratio[by_ratio[np.argsort(view_key, kind="stable")]]
        start = np.cumsum(shared) - shared
        candidates = np.flatnonzero(shared >= 10)
        mid = start[candidates] + shared[candidates] // 2
        median = np.where(shared[candidates] % 2 == 1, ratio[mid], (ratio[mid - 1] + ratio[mid]) / 2)
        penalty = np.minimum(median, 1 / median) ** 2
        score = weight[candidates] * penalty
        ranked = np.lexsort((-candidates, -score))  # best first; ties: the later view first
        ref.sources = candidates[ranked][:num_sources].tolist()


def slanted_planes(view: DenseView, planes: list[tuple[np.ndarray, float]], points: dict[int, np.ndarray],
                   max_planes: int = 2, min_slant: float = 60.0, min_support: int = 10,
                   margin: float = 0.2) -> list[tuple[np.ndarray, tuple[float, float]]]:
    """The scene planes a view sees at a grazing angle (normal more than ``min_slant`` degrees from its
    optical axis) with at least ``min_support`` of its sparse points on them, most supported first and
    none within 10° of another, as plane families for its sweep: [(unit normal n in the camera frame,
    range of nᵀX over the view's points on the plane, widened by ``margin``)]. Up to about 60° the
    fronto-parallel windows still correlate, and each family costs a sweep. ``min_support`` 10: the
    synthetic building's two end views see the ground with 15 and 18 sparse points; without its family
    68–80 % of their textured pixels were within 1 % of the true depth, with it 92–95 %."""
    if not planes or len(view.point_ids) < min_support:
        return []
    Xw = np.stack([points[i] for i in view.point_ids])
    Xc = Xw @ view.R.T + view.t
    threshold = 0.005 * float(np.median(np.abs(Xc[:, 2])))
    found = []
    for n_w, c_w in planes:
        on_plane = np.abs(Xw @ n_w - c_w) < threshold
        support = int(on_plane.sum())
        n = view.R @ n_w  # the camera-frame normal; nᵀX_cam = c_w + nᵀt
        c = c_w + float(n @ view.t)
        if c < 0:  # orient it so that the plane is at nᵀX = c > 0 (in front of the camera)
            n, c = -n, -c
        if support < min_support or c <= 0 or np.degrees(np.arccos(min(1.0, abs(n[2])))) < min_slant:
            continue
        # the family sweeps about the plane itself (the rest is the fronto-parallel sweep's): a wide
        # range of nᵀX would space its planes too far apart there
        values = Xc[on_plane] @ n
        lo, hi = min(float(np.percentile(values, 1)), c), max(float(np.percentile(values, 99)), c)
        found.append((support, n, (lo * (1 - margin), hi * (1 + margin))))
    chosen = []
    for _, n, r in sorted(found, key=lambda f: -f[0]):
        if len(chosen) < max_planes and all(abs(n @ m) < np.cos(np.radians(10)) for m, _ in chosen):
            chosen.append((n, r))
    return chosen
