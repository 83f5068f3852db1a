"""SfM solvers on synthetic data with known answers: tracks, triangulation, registration, BA, pose metrics."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.camera.projection import param_map, project, to_unified
from recon.config import SfmOptions
from recon.eval.poses import evaluate_poses, pose_auc, umeyama
from recon.io.database import TwoViewGeometry
from recon.sfm.ba import (
    BAOptions,
    BAProblem,
    _Buffers,
    _layout,
    _linear_system,
    _reduced_system,
    intrinsics_covariance,
    multiple_correlation,
    solve,
)
from recon.sfm.mapper import IncrementalMapper, Model, SfmInput
from recon.sfm.structureless import Correspondences, register_structureless
from recon.sfm.tracks import build_tracks
from recon.sfm.triangulation import smallest_eigenvector


def ring_scene(n_img=10, n_pt=1500, seed=0, focal=800.0, k=-0.05):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n_pt, 3))
    R, t = [], []
    for i in range(n_img):
        a = 2 * np.pi * i / n_img / 2  # half a ring: 18° steps
        c = np.array([4 * np.sin(a), 1.0, -4 * np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        Ri = np.stack([x, np.cross(z, x), z])
        R.append(Ri)
        t.append(-Ri @ c)
    unified = to_unified(2, [focal, 320, 240, k])
    return X, np.array(R), np.array(t), unified


def observe(X, R, t, unified, noise=0.5, seed=1, keep=0.8):
    rng = np.random.default_rng(seed)
    oi, op, xy = [], [], []
    for i in range(len(R)):
        pix = project(X @ R[i].T + t[i], unified)
        vis = (pix[:, 0] > 0) & (pix[:, 0] < 640) & (pix[:, 1] > 0) & (pix[:, 1] < 480) & (rng.random(len(X)) < keep)
        oi += [i] * int(vis.sum())
        op += list(np.nonzero(vis)[0])
        xy.append(pix[vis] + rng.normal(0, noise, (int(vis.sum()), 2)))
    return np.array(oi), np.array(op), np.concatenate(xy)


def test_triangulation_is_exact_without_noise_for_tracks_of_every_length():
    """Tracks of 2 to 12 observations (two-view DLT, then multi-view DLT; past 11 views a subset of
    the pairs proposes), triangulated together."""
    X, R, t, unified = ring_scene(12, 11)
    pix = [project(X @ R[i].T + t[i], unified) for i in range(12)]
    # point k is seen by images 0 .. k + 1
    pairs = {(i, i + 1): np.array([[k, k] for k in range(11) if k >= i], np.uint32) for i in range(11)}
    data = SfmInput(pix, np.zeros(12, int), [2], unified[None], {})
    mapper = IncrementalMapper(data, SfmOptions())
    mapper.tracks = build_tracks([11] * 12, pairs)
    model = Model(unified[None].copy(), R={i: R[i] for i in range(12)}, t={i: t[i] for i in range(12)})
    assert mapper._triangulate(model, range(11)) == 11
    for track, el in enumerate(mapper.tracks.elements):
        k = int(el[0, 1])
        assert len(el) == k + 2 and model.active[track].all()
        np.testing.assert_allclose(model.points[track], X[k], atol=1e-9)


def test_smallest_eigenvector_matches_lapack_on_nearly_singular_normal_matrices():
    """The compiled Jacobi solver against LAPACK's eigh on DLT-like normal matrices AᵀA, from exactly
    singular (a point seen without noise) to well conditioned; the error bound is LAPACK's own,
    machine precision over the gap between the two smallest eigenvalues."""
    rng = np.random.default_rng(3)
    for k in range(500):
        A = rng.normal(size=(4, 4)) * 10.0 ** rng.uniform(-3, 3, 4)
        if k % 2:  # the last column a combination of the others: null vector (x, 1)
            A[:, 3] = A[:, :3] @ rng.normal(size=3) * (1 + 1e-6 * rng.normal())
        N = A.T @ A
        values, vectors = np.linalg.eigh(N)
        v = smallest_eigenvector(N)
        assert abs(np.linalg.norm(v) - 1) < 1e-12
        gap = (values[1] - values[0]) / values[-1]
        assert min(np.linalg.norm(v - vectors[:, 0]), np.linalg.norm(v + vectors[:, 0])) < 1e-13 / gap


def test_tracks_join_matches_and_split_inconsistent_ones():
    pairs = {(0, 1): np.array([[0, 0], [1, 1]]), (1, 2): np.array([[0, 5], [1, 6]]), (0, 2): np.array([[1, 7]])}
    tracks = build_tracks([3, 3, 8], pairs)
    found = sorted(sorted(map(tuple, e)) for e in tracks.elements)
    # keypoint 1 of image 0 reaches keypoints 6 and 7 of image 2: the weaker pair's match (0-2) is left out
    assert found == [[(0, 0), (1, 0), (2, 5)], [(0, 1), (1, 1), (2, 6)]]
    assert tracks.of_keypoint[2][7] == -1
    for k, e in enumerate(tracks.elements):
        assert len(set(e[:, 0])) == len(e)
        assert all(tracks.of_keypoint[i][j] == k for i, j in e)


def test_a_wrong_match_between_two_points_seen_around_triangles_is_dropped():
    """Points P (keypoint 0) and Q (keypoint 1) each matched in three images with every pair matched;
    one wrong match joins P in image 0 to Q in image 5. Image 6 sees P along a chain of one pair only."""
    pairs = {(a, b): np.array([[0, 0]]) for a, b in [(0, 1), (0, 2), (1, 2)]}
    pairs |= {(a, b): np.array([[1, 1]]) for a, b in [(3, 4), (3, 5), (4, 5)]}
    pairs[(0, 5)] = np.array([[0, 1]])
    pairs[(2, 6)] = np.array([[0, 0]])
    tracks = build_tracks([2] * 7, pairs)
    found = sorted(sorted(map(tuple, e)) for e in tracks.elements)
    assert found == [[(0, 0), (1, 0), (2, 0), (6, 0)], [(3, 1), (4, 1), (5, 1)]]
    # the same link from a point seen in two images only (no triangle on its side) stays
    del pairs[(0, 2)], pairs[(1, 2)], pairs[(2, 6)]
    assert sorted(len(e) for e in build_tracks([2] * 7, pairs).elements) == [5]


def test_bundle_adjustment_converges_with_noise_and_outliers():
    X, R, t, unified = ring_scene()
    oi, op, xy = observe(X, R, t, unified)
    rng = np.random.default_rng(2)
    outliers = rng.random(len(oi)) < 0.05
    xy[outliers] += rng.uniform(-40, 40, (outliers.sum(), 2))
    Rp = np.array([Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ r for r in R])
    tp = t + rng.normal(0, 0.05, t.shape)
    Rp[0], tp[0] = R[0], t[0]
    up = unified.copy()
    up[:2] *= 1.05
    var = np.ones(len(R), bool)
    var[0] = False
    problem = BAProblem(Rp, tp, X + rng.normal(0, 0.05, X.shape), up[None].copy(), [param_map(2, {"f", "k"})],
                        oi, op, xy, np.zeros(len(R), int), var)
    report = solve(problem)
    assert report.final_cost < 0.2 * report.initial_cost
    assert abs(problem.unified[0, 0] - 800) < 2 and abs(problem.unified[0, 4] + 0.05) < 0.005
    errors = np.linalg.norm(project(np.einsum("nij,nj->ni", problem.R[oi], problem.points[op]) + problem.t[oi],
                                    problem.unified[0]) - xy, axis=1)
    assert np.median(errors[~outliers]) < 0.7
    # the gauge: image 0 fixed; the rest agree with the truth up to the scale BA cannot see
    s, Rs, ts = umeyama(np.stack([-r.T @ tt for r, tt in zip(problem.R, problem.t)]),
                        np.stack([-r.T @ tt for r, tt in zip(R, t)]))
    rot_err = [np.degrees(np.linalg.norm(Rotation.from_matrix(a.T @ b).as_rotvec())) for a, b in zip(problem.R, R)]
    assert max(rot_err) < 0.1


@pytest.mark.parametrize("cameras", [1, 2])
def test_reduced_system_is_the_schur_complement_of_the_normal_equations(cameras):
    """Against the dense normal equations: one camera shared by every observation (its coupling
    summed per point) and two cameras in turn (observation by observation); image 0 fixed."""
    X, R, t, unified = ring_scene(6, 200)
    oi, op, xy = observe(X, R, t, unified, keep=0.9)
    image_camera = np.arange(6) % cameras
    var = np.ones(6, bool)
    var[0] = False
    p = BAProblem(R.copy(), t.copy(), X + 0.01, np.repeat(unified[None], cameras, 0),
                  [param_map(2, {"f", "cx", "cy", "k"})] * cameras, oi, op, xy, image_camera, var)
    lay = _layout(p)
    N, n_c, n_p = len(oi), lay.n_c, lay.n_p
    buf = _Buffers.of(lay)
    _linear_system(p, lay, 1.0, buf)
    lam = 1e-3
    _reduced_system(lay, buf, lam)
    r, Jc, Jp, S, rhs = buf.r, buf.Jc, buf.Jp, buf.S, buf.rhs
    # the dense Jacobian of the same residuals: camera-side columns, then 3 per point
    J = np.zeros((2 * N, n_c + 1 + 3 * n_p))
    for n in range(N):
        for row in range(2):
            np.add.at(J[2 * n + row], lay.obs_cols[n], Jc[n, row])
            J[2 * n + row, n_c + 1 + 3 * op[n]: n_c + 4 + 3 * op[n]] = Jp[n, row]
    J = np.delete(J, n_c, axis=1)  # the discarded slot of fixed columns
    H, g = J.T @ J, J.T @ r.ravel()
    H[np.diag_indices_from(H)] += lam * np.maximum(np.diag(H), 1e-9)
    A, B, C = H[:n_c, :n_c], H[:n_c, n_c:], H[n_c:, n_c:]
    Cinv = np.linalg.inv(C)
    np.testing.assert_allclose(S, A - B @ Cinv @ B.T, rtol=1e-9, atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(rhs, -(g[:n_c] - B @ Cinv @ g[n_c:]), rtol=1e-9, atol=1e-9 * np.abs(g).max())


def strip_scene(n_img=120, n_pt=3000, seed=0):
    """Cameras 0.5 m apart along a line, looking down at points 5 m below: only neighbours (up to
    about 14 images apart) share points, so the reduced camera system is banded."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-2, 0.5 * n_img + 2, n_pt), rng.uniform(-2, 2, n_pt), rng.uniform(4.5, 5.5, n_pt)]
    R = np.repeat(np.eye(3)[None], n_img, 0)
    t = -np.c_[0.5 * np.arange(n_img), np.zeros(n_img), np.zeros(n_img)]
    return X, R, t, to_unified(2, np.array([500.0, 320, 240, 0.0]))  # no distortion: far points cannot fold in


def test_banded_reduced_system_gives_the_dense_solution(monkeypatch):
    """A strip of 120 images: the pose block is factorised banded after a reverse Cuthill–McKee order
    (the images given shuffled), the intrinsics eliminated after it, and the BA ends where the dense
    factorisation ends."""
    import recon.sfm.ba as ba

    X, R, t, unified = strip_scene()
    shuffle = np.random.default_rng(3).permutation(len(R))
    R, t = R[shuffle], t[shuffle]
    oi, op, xy = observe(X, R, t, unified, keep=0.9)
    rng = np.random.default_rng(4)
    var = np.ones(len(R), bool)
    var[0] = False

    def problem():
        tp = t + np.where(var[:, None], rng.normal(0, 0.01, t.shape), 0)
        return BAProblem(R.copy(), tp, X + rng.normal(0, 0.02, X.shape), unified[None] * [1.02, 1.02, 1, 1, 1, 1, 1, 1],
                         [param_map(2, {"f", "k"})], oi, op, xy, np.zeros(len(R), int), var)

    lay = _layout(problem())
    assert 0 <= lay.band < 0.2 * 6 * var.sum()
    # the system itself: banded against numpy's dense solve
    p = problem()
    lay = _layout(p)
    buf = _Buffers.of(lay)
    _linear_system(p, lay, 1.0, buf)
    _reduced_system(lay, buf, 1e-4)
    expected = np.linalg.solve(buf.S, buf.rhs)
    np.testing.assert_allclose(ba._solve_banded(buf.S.copy(), buf.rhs, 6 * int(var.sum()), lay.band), expected,
                               rtol=1e-8, atol=1e-10 * np.abs(expected).max())
    results = []
    for fraction in (ba.BANDED_MAX_FRACTION, 0.0):  # banded, then dense
        monkeypatch.setattr(ba, "BANDED_MAX_FRACTION", fraction)
        rng = np.random.default_rng(4)
        p = problem()
        assert (_layout(p).band >= 0) == (fraction > 0)
        report = solve(p, BAOptions(max_iterations=8))
        results.append((report, p))
    (banded, a), (dense, b) = results
    assert banded.iterations == dense.iterations and banded.final_cost == pytest.approx(dense.final_cost, rel=1e-9)
    np.testing.assert_allclose(a.points, b.points, atol=1e-7)
    np.testing.assert_allclose(a.unified, b.unified, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("cameras", [1, 2])
def test_bundle_adjustment_does_not_depend_on_the_threads(cameras, monkeypatch):
    """The reduced system is the same bit for bit whatever rows each thread fills, and a whole solve
    the same on one thread as on all (the compiled loops' sums run in a fixed order)."""
    import numba

    import recon.sfm.ba as ba

    X, R, t, unified = ring_scene(6, 300)
    oi, op, xy = observe(X, R, t, unified, keep=0.9)
    var = np.ones(6, bool)
    var[0] = False

    def problem():
        return BAProblem(R.copy(), t.copy(), X + 0.01, np.repeat(unified[None], cameras, 0),
                         [param_map(2, {"f", "k"})] * cameras, oi, op, xy, np.arange(6) % cameras, var)

    p = problem()
    lay = _layout(p)
    buf = _Buffers.of(lay)
    _linear_system(p, lay, 1.0, buf)
    systems = []
    for bounds in ([0, 30], [0, 6, 30], [0, 12, 18, 24, 30]):
        lay.row_bounds = np.array(bounds, np.int64)
        _reduced_system(lay, buf, 1e-3)
        systems.append((buf.S.copy(), buf.rhs.copy()))
    for S, rhs in systems[1:]:
        assert np.array_equal(S, systems[0][0]) and np.array_equal(rhs, systems[0][1])
    monkeypatch.setattr(ba, "PARALLEL_MIN_OBSERVATIONS", 0)
    results = []
    for threads in (1, numba.config.NUMBA_NUM_THREADS):
        numba.set_num_threads(threads)
        p = problem()
        report = solve(p, BAOptions(max_iterations=5))
        results.append((report.final_cost, p.R, p.t, p.points, p.unified))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    for a, b in zip(results[0], results[1]):
        assert np.array_equal(a, b)


def test_principal_point_held_where_the_focal_length_explains_it():
    """A survey looking down at one tilt: the principal point's coordinate along the tilt is explained
    by the focal length (it would drift), and the mapper keeps it fixed; around a ring it is not."""
    from recon.synthetic.tracks import aerial_input

    data, R, t = aerial_input(25, points=6000)
    result = IncrementalMapper(data, SfmOptions()).run()
    model = result.models[0]
    assert len(model.R) == 25
    assert model.unified[0, 3] == 240.0 and model.unified[0, 2] != 320.0  # cy held, cx refined
    assert abs(model.unified[0, 0] - 600) < 1.0
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, {i: (R[i], t[i]) for i in range(25)})
    assert metrics["rot_err_deg_median"] < 0.05

    X, R, t, unified = ring_scene()
    oi, op, xy = observe(X, R, t, unified)
    var = np.ones(len(R), bool)
    var[0] = False
    ring = BAProblem(R.copy(), t.copy(), X.copy(), unified[None].copy(), [param_map(2, {"f", "cx", "cy", "k"})],
                     oi, op, xy, np.zeros(len(R), int), var)
    correlation = multiple_correlation(intrinsics_covariance(ring, BAOptions(0.3), [0])[0])  # f, cx, cy, k
    assert np.all(correlation[1:3] < SfmOptions().max_principal_point_correlation)


def test_principal_point_deviation_flags_views_of_one_wall():
    """Ten views of one wall from a sideways track: the principal point is explained by the cameras'
    tilts, not by the other intrinsics (correlation far below 0.99), and its standard deviation is far
    above 1 % of the image size, so the final BA holds it (``max_principal_point_deviation``)."""
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-6, 9, 3000), rng.uniform(-4, 4, 3000), 10 + rng.uniform(0, 0.3, 3000)]
    R = np.repeat(np.eye(3)[None], 10, axis=0)
    t = np.array([[-0.3 * i, 0.0, 0.0] for i in range(10)])
    unified = to_unified(2, [600.0, 320, 240, -0.02])
    oi, op, xy = observe(X, R, t, unified)
    var = np.ones(len(R), bool)
    var[0] = False
    wall = BAProblem(R.copy(), t.copy(), X.copy(), unified[None].copy(), [param_map(2, {"f", "cx", "cy", "k"})],
                     oi, op, xy, np.zeros(len(R), int), var)
    cov = intrinsics_covariance(wall, BAOptions(1.0), [0])[0]  # f, cx, cy, k
    deviation = 0.5 * np.sqrt(np.diag(cov)) / 640  # the noise's σ, over the image size
    assert np.all(multiple_correlation(cov)[1:3] < SfmOptions().max_principal_point_correlation)
    assert np.all(deviation[1:3] > 10 * SfmOptions().max_principal_point_deviation), deviation


def _synthetic_input(seed=0, noise=0.3):
    X, R, t, unified = ring_scene(seed=seed)
    oi, op, xy = observe(X, R, t, unified, noise=noise, keep=0.9)
    keypoints, index = [], {}
    for i in range(len(R)):
        m = oi == i
        keypoints.append(xy[m])
        index[i] = {p: k for k, p in enumerate(op[m])}
    geoms = {}
    for i in range(len(R)):
        for j in range(i + 1, min(len(R), i + 4)):
            common = sorted(set(index[i]) & set(index[j]))
            geoms[(i, j)] = TwoViewGeometry(3, np.array([[index[i][p], index[j][p]] for p in common], np.uint32))
    prior = unified.copy()
    prior[:2] = 1.2 * 640  # the usual untrusted prior
    prior[4] = 0.0
    return SfmInput(keypoints, np.zeros(len(R), int), [2], prior[None], geoms), R, t


def test_incremental_mapper_recovers_a_synthetic_scene():
    data, R, t = _synthetic_input()
    result = IncrementalMapper(data, SfmOptions()).run()
    assert len(result.models) == 1 and len(result.models[0].R) == len(R) and not result.unregistered
    model = result.models[0]
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R},
                             {i: (R[i], t[i]) for i in range(len(R))})
    assert metrics["rot_err_deg_median"] < 0.1 and metrics["auc5"] > 90
    assert abs(model.unified[0, 0] - 800) / 800 < 0.01


@pytest.mark.parametrize("noise", [0.05, 1.0])
def test_final_loss_scale_follows_the_noise(noise):
    """The final BA's Cauchy scale: ``ba_loss_scale`` (0.3 px) under little noise, else 2.4 σ of the
    errors (their σ after BA is a little under the noise's: each point absorbs three of its track's
    degrees of freedom)."""
    data, R, t = _synthetic_input(noise=noise)
    mapper = IncrementalMapper(data, SfmOptions())
    model = mapper.run().models[0]
    sigma = mapper._error_sigma(model)
    scale = mapper._final_loss_scale(sigma)
    if noise < 0.1:
        assert scale == SfmOptions().ba_loss_scale
    else:
        assert 0.8 * 2.4 * noise < scale < 1.05 * 2.4 * noise
    assert IncrementalMapper(data, SfmOptions(ba_loss_scale_sigmas=0))._final_loss_scale(sigma) == 0.3


def test_disconnected_images_give_two_models():
    data, R, t = _synthetic_input()
    # cut the graph between images 4 and 5
    data.geometries = {k: g for k, g in data.geometries.items() if (k[0] <= 4) == (k[1] <= 4)}
    result = IncrementalMapper(data, SfmOptions()).run()
    assert sorted(len(m.R) for m in result.models) == [5, 5]


def test_triangulation_ignores_observations_joined_by_a_wrong_match():
    X, R, t, unified = ring_scene(6, 1)
    unified = unified.copy()
    unified[4] = 0.0
    pix = np.stack([project((R[i] @ X[0] + t[i])[None], unified)[0] for i in range(6)])
    pix[4:] += [[60.0, -25.0], [-40.0, 30.0]]  # the last two observations belong to another point
    track = {(i, i + 1): np.array([[0, 0]], np.uint32) for i in range(5)}
    data = SfmInput([p[None] for p in pix], np.zeros(6, int), [2], unified[None], {})
    mapper = IncrementalMapper(data, SfmOptions(min_tri_angle_deg=1.0))
    mapper.tracks = build_tracks([1] * 6, track)
    model = Model(unified[None].copy(), R={i: R[i] for i in range(6)}, t={i: t[i] for i in range(6)})
    assert mapper._triangulate(model, [0]) == 1
    np.testing.assert_allclose(model.points[0], X[0], atol=1e-6)
    assert model.active[0].tolist() == [True] * 4 + [False] * 2
    # with an anchor, only the pairs with its observation propose points: from a right one the same
    # point; where that observation is one of the wrong ones, none or one that agrees with it only
    for anchor in [2, 5]:
        fresh = Model(unified[None].copy(), R={i: R[i] for i in range(6)}, t={i: t[i] for i in range(6)})
        made = mapper._triangulate(fresh, [0], anchor=anchor)
        if anchor == 2:
            assert made == 1 and fresh.active[0].tolist() == [True] * 4 + [False] * 2
            np.testing.assert_allclose(fresh.points[0], X[0], atol=1e-6)
        else:
            assert made == 0 or (fresh.active[0][anchor] and fresh.active[0][:4].sum() <= 1)


def test_a_growing_model_retries_a_failed_track_only_once_it_has_new_observations(monkeypatch):
    X, R, t, unified = ring_scene(6, 2)
    unified = unified.copy()
    unified[4] = 0.0
    pix = np.stack([project(np.stack([R[i] @ X[k] + t[i] for k in range(2)]), unified) for i in range(6)])
    pix[:, 1] += np.random.default_rng(0).uniform(-80, 80, (6, 2))  # track 1: no point fits its observations
    matches = {(i, i + 1): np.array([[0, 0], [1, 1]], np.uint32) for i in range(5)}
    data = SfmInput(list(pix), np.zeros(6, int), [2], unified[None], {})
    mapper = IncrementalMapper(data, SfmOptions(min_tri_angle_deg=1.0))
    mapper.tracks = build_tracks([2] * 6, matches)
    tried = []
    triangulate = mapper._triangulate
    monkeypatch.setattr(mapper, "_triangulate", lambda model, tracks: tried.append(sorted(tracks)) or
                        triangulate(model, tracks))
    model = Model(unified[None].copy(), R={i: R[i] for i in range(4)}, t={i: t[i] for i in range(4)})
    assert mapper._retriangulate(model, growing=True) == 1 and tried[-1] == [0, 1]
    assert 0 in model.points and 1 not in model.points
    mapper._retriangulate(model, growing=True)
    assert tried[-1] == []  # track 1 failed with these observations: not tried again
    model.R[4], model.t[4] = R[4], t[4]
    mapper._retriangulate(model, growing=True)
    assert tried[-1] == [1]  # a new registered observation: tried again
    mapper._retriangulate(model)
    assert tried[-1] == [1]  # the final retriangulations try every track without a point


def test_structureless_registration_from_2d2d_matches_only():
    X, R, t, unified = ring_scene(4, 400, seed=3)
    rng = np.random.default_rng(4)

    def normalised(i, pts):
        Xc = pts @ R[i].T + t[i]
        return Xc[:, :2] / Xc[:, 2:] + rng.normal(0, 0.3 / 800, (len(pts), 2))

    new, regs = 3, (1, 2)
    seen = [rng.choice(len(X), 150, replace=False) for _ in regs]
    c = Correspondences(
        X=np.zeros((0, 3)), uv=np.zeros((0, 2)),
        R=np.concatenate([np.repeat(R[o][None], 150, 0) for o in regs]),
        t=np.concatenate([np.repeat(t[o][None], 150, 0) for o in regs]),
        x_new=np.concatenate([normalised(new, X[s]) for s in seen]),
        x_reg=np.concatenate([normalised(o, X[s]) for o, s in zip(regs, seen)]),
        image=np.repeat(regs, 150))
    c.x_new[::10] += 0.05  # 10 % wrong matches
    pose = register_structureless(c, 2, R[2], t[2], 800.0, 12.0, 4.0)
    assert pose is not None and pose.scale_support > 100
    angle = np.degrees(Rotation.from_matrix(pose.R @ R[new].T).magnitude())
    centre, true_centre = -pose.R.T @ pose.t, -R[new].T @ t[new]
    assert angle < 0.05 and np.linalg.norm(centre - true_centre) < 0.01 * np.linalg.norm(true_centre)
    assert not pose.inliers_2d[::10].any()


def test_pose_metrics():
    assert pose_auc(np.zeros(10)) == pytest.approx([100, 100, 100])
    assert pose_auc(np.full(10, np.inf)) == pytest.approx([0, 0, 0])
    # the benchmarks' trapezoid from (0, 0) to the first error: (0.5 · 2.5 · 0.1 + 2.5 · 1) / 5
    assert pose_auc(np.array([2.5] * 10), (5,))[0] == pytest.approx(52.5)
    _, R, t, _ = ring_scene(6, 1)
    gt = {str(i): (R[i], t[i]) for i in range(6)}
    # the same cameras in another similarity frame score perfectly
    Q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    s, shift = 2.5, np.array([1.0, -2, 3])
    est = {}
    for n, (Ri, ti) in gt.items():
        c = -Ri.T @ ti
        Re = Ri @ Q.T
        est[n] = (Re, -Re @ (s * Q @ c + shift))
    m = evaluate_poses(est, gt)
    assert m["rot_err_deg_max"] < 1e-4 and m["pos_err_rel_max"] < 1e-6 and m["auc1"] > 99.9  # arccos precision
    del est["3"]
    m = evaluate_poses(est, gt)
    assert m["n_registered"] == 5 and m["unregistered"] == ["3"] and m["auc10"] < 70


def test_view_graph_split_gives_overlapping_clusters_of_bounded_size():
    from recon.sfm.clusters import split_view_graph

    n = 40
    weights = {(i, j): 100.0 / (j - i) for i in range(n) for j in range(i + 1, min(n, i + 5))}
    clusters = split_view_graph(n, weights, max_size=12, overlap=3)
    assert set().union(*map(set, clusters)) == set(range(n))
    assert all(len(c) <= 15 for c in clusters) and len(clusters) >= 4
    # a sequence is cut into runs of consecutive images, each sharing images with a neighbour
    for a, b in zip(clusters, clusters[1:]):
        assert set(a) & set(b)


def test_cluster_split_sfm_matches_the_unsplit_run():
    from recon.executor import LocalExecutor
    from recon.sfm.clusters import clustered_sfm
    from recon.synthetic.tracks import sequence_input

    data, R, t = sequence_input(36)
    gt = {i: (R[i], t[i]) for i in range(36)}
    executor = LocalExecutor(1)
    result = clustered_sfm(data, SfmOptions(max_cluster_size=14, cluster_overlap=4), executor)
    model = result.models[0]
    assert len(model.R) == 36 and not result.unregistered
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, gt)
    assert metrics["auc5"] > 90 and metrics["rot_err_deg_median"] < 0.2, metrics


def test_rotation_averaging_recovers_rotations_and_flags_wrong_pairs():
    from recon.sfm.global_mapper import average_rotations

    rng = np.random.default_rng(3)
    n = 12
    truth = Rotation.random(n, random_state=4).as_matrix()
    pairs = {}
    for i in range(n):
        for j in range(i + 1, min(n, i + 4)):
            noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.2), 3)).as_matrix()
            pairs[(i, j)] = (noise @ truth[j] @ truth[i].T, 100)
    wrong = [(0, 2), (5, 7)]
    for k in wrong:  # a repeated structure's pose: 30° off
        pairs[k] = (Rotation.from_euler("z", 30, degrees=True).as_matrix() @ pairs[k][0], 100)
    R, covered, (I, J, errors) = average_rotations(n, pairs)
    assert covered.all()
    # up to one global rotation: R_i = truth_i G
    G = truth[0].T @ R[0]
    error = [np.degrees(Rotation.from_matrix(R[i].T @ truth[i] @ G).magnitude()) for i in range(n)]
    assert max(error) < 0.5, error  # the pairs' noise: 0.35° rms
    by_pair = dict(zip(zip(I.tolist(), J.tolist()), errors))
    assert all(by_pair[k] > 20 for k in wrong) and np.median(errors) < 0.5


def test_global_positions_from_exact_bearings_up_to_similarity():
    from recon.sfm.global_mapper import global_positions

    rng = np.random.default_rng(5)
    centres = rng.uniform(-2, 2, (8, 3))
    points = rng.uniform(-1, 1, (300, 3)) + [0, 0, 6]
    obs_image = np.repeat(np.arange(8), 300)
    obs_point = np.tile(np.arange(300), 8)
    rays = points[obs_point] - centres[obs_image]
    bearings = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    c, X, angles = global_positions(bearings, obs_image, obs_point, 8, 300, iterations=300)
    s, R, t = umeyama(c, centres)
    fitted = s * c @ R.T + t
    # alternation converges linearly: close enough for the bundle adjustment that follows
    assert np.abs(fitted - centres).max() < 0.02 * np.ptp(centres)
    assert np.median(angles) < 0.1


def test_final_rounds_filter_observations_beyond_five_sigma():
    """Keypoints 2.5 px off their point (under the 4 px threshold, 8 σ of 0.3 px noise): the final
    rounds drop them (``sfm.final_max_reproj_error_sigmas``); with the option off most stay."""
    from recon.synthetic.tracks import sequence_input

    data, R, t = sequence_input(30, noise=0.3)
    rng = np.random.default_rng(1)
    moved = []
    for i, kp in enumerate(data.keypoints):
        k = rng.choice(len(kp), len(kp) // 30, replace=False)
        angle = rng.uniform(0, 2 * np.pi, len(k))
        kp[k] += 2.5 * np.c_[np.cos(angle), np.sin(angle)]
        moved.append(k)

    def active_share(options):
        mapper = IncrementalMapper(data, options)
        model = mapper.run().models[0]
        assert len(model.R) == 30
        tracks = mapper.tracks
        rows, _ = tracks.active_rows(list(model.points), model.active)
        active = {(int(i), int(k)) for i, k in tracks.flat[rows]}
        share = np.mean([(i, int(k)) in active for i, ks in enumerate(moved) for k in ks])
        metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, {i: (R[i], t[i]) for i in range(30)})
        return share, metrics["rot_err_deg_median"]

    share, rotation_error = active_share(SfmOptions())
    share_off, _ = active_share(SfmOptions(final_max_reproj_error_sigmas=0))
    assert share < 0.05 and share_off > 0.5, (share, share_off)
    assert rotation_error < 0.1


def test_global_mapper_on_a_synthetic_sequence():
    from recon.sfm.global_mapper import GlobalMapper
    from recon.synthetic.tracks import sequence_input

    data, R, t = sequence_input(30)
    result = GlobalMapper(data, SfmOptions(mapper="global")).run()
    model = result.models[0]
    assert len(result.models) == 1 and len(model.R) == 30 and not result.unregistered
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, {i: (R[i], t[i]) for i in range(30)})
    assert metrics["auc5"] > 90 and metrics["rot_err_deg_median"] < 0.2, metrics


def test_global_mapper_holds_on_repeated_facades():
    """A courtyard of alike façades, where a third of the verified pairs are wrong but consistent (GLOMAP
    on the same matches: AUC@5 40, median rotation error 70°): every image in one model, accurate."""
    from recon.geometry import skew
    from recon.sfm.global_mapper import GlobalMapper
    from recon.synthetic.tracks import FOCAL, HEIGHT, WIDTH, courtyard_input

    data, R, t = courtyard_input(60)
    Kinv = np.linalg.inv(np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1]]))
    wrong = 0
    for (i, j), g in data.geometries.items():
        rel = R[j] @ R[i].T
        F = Kinv.T @ skew(t[j] - rel @ t[i]) @ rel @ Kinv
        x1 = np.c_[data.keypoints[i][g.inliers[:, 0]], np.ones(len(g.inliers))]
        x2 = np.c_[data.keypoints[j][g.inliers[:, 1]], np.ones(len(g.inliers))]
        lines = x1 @ F.T
        distance = np.abs((lines * x2).sum(1)) / np.linalg.norm(lines[:, :2], axis=1)
        wrong += np.mean(distance < 3) < 0.5
    assert wrong > 0.25 * len(data.geometries), wrong
    result = GlobalMapper(data, SfmOptions(mapper="global")).run()
    model = result.models[0]
    assert len(result.models) == 1 and len(model.R) == 60 and not result.unregistered
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, {i: (R[i], t[i]) for i in range(60)})
    assert metrics["auc5"] > 90 and metrics["rot_err_deg_median"] < 0.2, metrics


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_incremental_mapper_holds_on_repeated_facades(caplog, seed):
    """The 30-view courtyard of alike façades: PnP on a look-alike place's points put images 180° off
    (AUC@5 38 without the check); a pose that the image's verified pairs with registered images
    contradict goes to the structure-less registration instead, and the model holds. Seed 3: the pose
    turned 180° about its pairs' baselines fits their epipolar geometry, not their cheirality (19.8
    without it). Seed 1: an image seen by the model only through look-alike pairs waits for its
    strong pairs (57.5 when it was registered first)."""
    from recon.synthetic.tracks import courtyard_input

    data, R, t = courtyard_input(30, seed=seed)
    with caplog.at_level(logging.INFO, logger="recon.sfm"):
        result = IncrementalMapper(data, SfmOptions(max_cluster_size=0)).run()
    model = result.models[0]
    assert len(result.models) == 1 and len(model.R) == 30
    assert any("contradicted by its pairs" in r.getMessage() for r in caplog.records)
    metrics = evaluate_poses({i: (model.R[i], model.t[i]) for i in model.R}, {i: (R[i], t[i]) for i in range(30)})
    assert metrics["auc5"] > 90 and metrics["rot_err_deg_median"] < 0.2, metrics


def test_refine_merged_triangulates_afresh():
    """Points triangulated from bent poses (a global mapper's coarse ones) lose the observations the
    bend put beyond the threshold; refined from the true poses, the model must be the one refined
    from no points at all."""
    from recon.synthetic.tracks import FOCAL, HEIGHT, WIDTH, courtyard_input

    data, R, t = courtyard_input(30)
    data.camera_unified[0, :5] = [FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2, -0.02]
    mapper = IncrementalMapper(data, SfmOptions())

    def observations(model):
        return sum(int(a.sum()) for a in model.active.values())

    bend = {i: Rotation.from_euler("y", 0.1 * i, degrees=True).as_matrix() for i in range(30)}
    model = Model(data.camera_unified.copy(), R={i: bend[i] @ R[i] for i in range(30)}, t=dict(enumerate(t)))
    mapper._retriangulate(model)
    bent_observations = observations(model)
    model.R = dict(enumerate(R))
    mapper.refine_merged(model, final=False)
    fresh = Model(data.camera_unified.copy(), R=dict(enumerate(R)), t=dict(enumerate(t)))
    mapper.refine_merged(fresh, final=False)
    assert bent_observations < observations(fresh) == observations(model)
    assert all(np.allclose(model.R[i], fresh.R[i], atol=1e-9) for i in range(30))


def test_initial_pair_along_a_sequence_is_wider_than_neighbours():
    """Along a sequence the pairs with most inliers are all neighbours 0.5 m apart (about 3° of
    triangulation angle): the best-connected images' wider pairs must be candidates too."""
    from recon.sfm.mapper import _ray_angles_deg, _triangulate_two
    from recon.synthetic.tracks import sequence_input

    data, _, _ = sequence_input(80)
    options = SfmOptions(init_max_candidates=5)  # 30 at 400 views, as 5 at 80
    top = sorted(data.geometries, key=lambda k: -len(data.geometries[k].inliers))[:options.init_max_candidates]
    assert all(j - i == 1 for i, j in top)  # the case: the most inliers are between neighbours only
    mapper = IncrementalMapper(data, options)
    i, j, R, t = mapper._initial_pair(set())
    g = data.geometries[(i, j)]
    model = Model(data.camera_unified.copy())
    n1, n2 = mapper._normalised(model, i, g.inliers[:, 0]), mapper._normalised(model, j, g.inliers[:, 1])
    angle = np.median(_ray_angles_deg(_triangulate_two(n1, n2, R, t), np.zeros(3), -R.T @ t))
    assert j - i > 1 and angle >= options.init_min_tri_angle_deg


def test_relative_rotations_are_refined_and_keep_only_the_matches_that_fit():
    """The global mapper's view graph on an aerial survey (0.5 px noise, 5 % wrong matches appended to
    each pair, no verified F: MAGSAC's E, whose rotations are 1.2° off in median): rotations refined
    on the inliers, wrong matches left out of the rows it returns."""
    from recon.geometry import rotation_angle_deg
    from recon.sfm.global_mapper import relative_rotations
    from recon.synthetic.tracks import FOCAL, aerial_input

    data, R, t = aerial_input(30)
    unified = data.camera_unified.copy()
    unified[0, :2], unified[0, 4] = FOCAL, -0.02  # the true intrinsics
    pairs = relative_rotations(data, unified, 30, 4.0)
    assert len(pairs) >= 0.9 * len(data.geometries)
    errors = [rotation_angle_deg(Rij @ R[i] @ R[j].T) for (i, j), (Rij, _, _) in pairs.items()]
    assert np.median(errors) < 0.3, np.median(errors)
    wrong = kept_wrong = right = kept_right = 0
    for (i, j), (_, _, rows) in pairs.items():
        n = len(data.geometries[(i, j)].inliers)
        n_wrong = n - round(n / 1.05)  # _observe appends int(5 % of the true matches) wrong ones
        wrong, right = wrong + n_wrong, right + n - n_wrong
        kept_wrong += int((rows >= n - n_wrong).sum())
        kept_right += int((rows < n - n_wrong).sum())
    assert kept_wrong < 0.05 * wrong and kept_right > 0.95 * right, (kept_wrong, wrong, kept_right, right)
