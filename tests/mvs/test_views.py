"""Source-view selection and depth ranges from the sparse points (``recon.mvs.views.select_sources``)."""

from __future__ import annotations

import numpy as np

from recon.mvs.views import DenseView, select_sources


def _looking_at_origin(azimuth_deg: float, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera on the horizontal circle at ``azimuth_deg``, looking at the origin."""
    a = np.radians(azimuth_deg)
    centre = distance * np.array([np.sin(a), 0.0, -np.cos(a)])
    z = -centre / np.linalg.norm(centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ centre


def test_sources_are_ranked_by_triangulation_angle_and_scale():
    rng = np.random.default_rng(3)
    points = {int(i): xyz for i, xyz in zip(rng.permutation(10_000)[:400], rng.uniform(-0.5, 0.5, (400, 3)))}
    ids = np.array(list(points))
    cameras = {"ref": (0, 5), "10": (10, 5), "20": (20, 5), "60": (60, 5), "150": (150, 5), "far": (15, 20),
               "few": (12, 5)}
    views = []
    for name, (azimuth, distance) in cameras.items():
        R, t = _looking_at_origin(azimuth, distance)
        seen = ids[:8] if name == "few" else ids  # "few" shares 8 points, fewer than the 10 a source needs
        views.append(DenseView(name, np.eye(3), R, t, 100, 100, rng.permutation(seen)))
    select_sources(views, points, num_sources=4)
    ref = views[0]
    names = [views[s].name for s in ref.sources]
    # 10° and 20° of baseline: inside the angle weight's plateau; 60° beyond it; "far" sees the points
    # from four times the distance (and under 4° at most), "few" shares too few points
    assert set(names[:2]) == {"10", "20"} and names[2:] == ["60", "far"], names
    depth = np.array([(ref.R @ points[i] + ref.t)[2] for i in ids])
    lo, hi = ref.depth_range
    assert np.isclose(lo, 0.8 * np.percentile(depth, 1)) and np.isclose(hi, 1.2 * np.percentile(depth, 99))
    assert all(k not in v.sources for k, v in enumerate(views)) and views[-1].sources == []


def test_a_view_without_points_gets_no_sources():
    R, t = _looking_at_origin(0, 5)
    views = [DenseView("a", np.eye(3), R, t, 10, 10, np.zeros(0, np.int64)),
             DenseView("b", np.eye(3), R, t, 10, 10, np.zeros(0, np.int64))]
    select_sources(views, {}, num_sources=2)
    assert views[0].sources == [] and views[0].depth_range == (0.0, 0.0)
