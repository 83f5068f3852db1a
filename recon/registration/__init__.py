"""Registration of point clouds: coarse Sim(3) (scale from spread, FPFH + RANSAC) and ICP (Open3D).

Transforms are 4×4 matrices T = [sR | t] mapping source coordinates onto the target's frame.
"""

from __future__ import annotations

import numpy as np


def _o3d_cloud(points: np.ndarray, voxel: float, colors: np.ndarray | None = None):
    """Open3D cloud (uint8 RGB colours optional), voxel-down-sampled, with normals."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    pc = pc.voxel_down_sample(voxel)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    return pc


def spread(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(median, RMS distance from it) of a cloud: its centre and size for scale and voxel defaults."""
    centre = np.median(points, axis=0)
    return centre, float(np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=1))))


def coarse_sim3(src: np.ndarray, dst: np.ndarray, voxel: float | None = None, seed: int = 0,
                with_scale: bool = True) -> np.ndarray:
    """Scale from the ratio of RMS spreads (with ``with_scale``; for clouds of the same extent), then
    rotation and translation by FPFH feature matching with RANSAC on voxel-down-sampled copies
    (``voxel`` defaults to 1/40 of the target's spread)."""
    import open3d as o3d

    c_src, r_src = spread(src)
    c_dst, r_dst = spread(dst)
    scale = r_dst / r_src if with_scale else 1.0
    voxel = voxel or r_dst / 40
    scaled = (src - c_src) * scale + c_dst
    a, b = _o3d_cloud(scaled, voxel), _o3d_cloud(dst, voxel)
    feature = o3d.pipelines.registration.compute_fpfh_feature
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    fa, fb = feature(a, param), feature(b, param)
    o3d.utility.random.seed(seed)
    reg = o3d.pipelines.registration
    result = reg.registration_ransac_based_on_feature_matching(
        a, b, fa, fb, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(200000, 0.999))
    pre = np.eye(4)
    pre[:3, :3] *= scale
    pre[:3, 3] = c_dst - scale * c_src
    return np.asarray(result.transformation) @ pre


def icp_sim3(src: np.ndarray, dst: np.ndarray, init: np.ndarray, voxel: float | None = None,
             with_scale: bool = True, max_distance: float | None = None) -> np.ndarray:
    """Refine ``init`` by point-to-point ICP (with scale unless ``with_scale`` is False) with the
    correspondence distance halving from ``max_distance`` (default 8 voxels) to 2 voxels, then
    point-to-plane ICP. ``voxel`` (down-sampling) defaults to 1/100 of the target's spread."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    _, r_dst = spread(dst)
    voxel = voxel or r_dst / 100
    a, b = _o3d_cloud(src, voxel), _o3d_cloud(dst, voxel)
    T = np.asarray(init, np.float64)
    distance = max(max_distance or 8 * voxel, 2 * voxel)
    while True:
        T = reg.registration_icp(a, b, distance, T, reg.TransformationEstimationPointToPoint(with_scale),
                                 reg.ICPConvergenceCriteria(max_iteration=50)).transformation
        if distance <= 2 * voxel:
            break
        distance = max(distance / 2, 2 * voxel)
    if with_scale:  # point-to-point ICP biases the scale where the clouds only partly overlap
        return point_to_plane_sim3(np.asarray(a.points), np.asarray(a.normals), np.asarray(b.points),
                                   np.asarray(b.normals), T, (2 * voxel, 1.5 * voxel))
    # Point-to-plane is rigid: apply it after the scaled transform.
    a_scaled = o3d.geometry.PointCloud(a).transform(T)
    a_scaled.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    fine = reg.registration_icp(a_scaled, b, 1.5 * voxel, np.eye(4), reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(max_iteration=50)).transformation
    return np.asarray(fine) @ np.asarray(T)


def point_to_plane_sim3(src: np.ndarray, src_normals: np.ndarray, dst: np.ndarray, dst_normals: np.ndarray,
                        init: np.ndarray, distances=(0.02, 0.01), iterations: int = 50) -> np.ndarray:
    """Sim(3) refinement of ``init`` by symmetric point-to-plane ICP with a scale: Gauss–Newton on
    n·(s R p + t − q) over the nearest neighbours within each of ``distances`` in turn, both from the
    source into the target (target normals) and back (source normals), with Huber weights. One-way
    point-to-plane ICP with a scale shrinks a cloud that only partly overlaps the other one (0.565 for
    a true 0.588 in the merge test's scene): shrinking packs more of it into the overlap. The way back
    penalises that, since the target's points there lose partners (0.586 from the truth)."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    dst_tree, src_tree = cKDTree(dst), cKDTree(src)
    T = np.asarray(init, np.float64).copy()
    for distance in distances:
        for _ in range(iterations):
            if not np.isfinite(T).all() or np.linalg.det(T[:3, :3]) <= 0:
                return T  # a degenerate start (no overlap): nothing to refine
            scale = np.cbrt(np.linalg.det(T[:3, :3]))
            p = src @ T[:3, :3].T + T[:3, 3]
            d, k = dst_tree.query(p, distance_upper_bound=distance)
            ok = np.isfinite(d)
            # the way back in the source's frame (its tree is built once): distances shrink by the scale
            back = (dst - T[:3, 3]) @ T[:3, :3] / scale ** 2
            d2, k2 = src_tree.query(back, distance_upper_bound=distance / scale)
            ok2 = np.isfinite(d2)
            if ok.sum() < 10 or ok2.sum() < 10:
                return T
            pp = np.vstack([p[ok], p[k2[ok2]]])
            qq = np.vstack([dst[k[ok]], dst[ok2]])
            nn = np.vstack([dst_normals[k[ok]], src_normals[k2[ok2]] @ (T[:3, :3] / scale).T])
            c = pp.mean(0)
            r = np.sum(nn * (pp - qq), 1)
            J = np.c_[np.cross(pp - c, nn), nn, np.sum(nn * (pp - c), 1)]  # δ = (ω, τ, σ)
            w = np.minimum(1.0, 0.3 * distance / np.maximum(np.abs(r), 1e-12))
            delta = np.linalg.lstsq(J * w[:, None] ** 0.5, -r * w ** 0.5, rcond=None)[0]
            omega, tau, sigma = delta[:3], delta[3:6], delta[6]
            U = np.eye(4)
            U[:3, :3] = (1 + sigma) * Rotation.from_rotvec(omega).as_matrix()
            U[:3, 3] = c + tau - U[:3, :3] @ c
            T = U @ T
            if np.linalg.norm(omega) < 1e-7 and abs(sigma) < 1e-7 and np.linalg.norm(tau) < 1e-7 * distance:
                break
    return T


def icp_colored(src: np.ndarray, src_colors: np.ndarray, dst: np.ndarray, dst_colors: np.ndarray,
                init: np.ndarray, voxels=(0.04, 0.02, 0.01)) -> np.ndarray:
    """Rigid refinement of ``init`` by coloured ICP (Park et al. 2017) at decreasing ``voxels``: the
    photometric term pins down sliding along planes, where geometric ICP is weakly constrained.
    Colours are uint8 RGB per point."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(init, np.float64)
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=50)
    for voxel in voxels:
        a, b = _o3d_cloud(src, voxel, src_colors), _o3d_cloud(dst, voxel, dst_colors)
        T = reg.registration_colored_icp(a, b, 1.5 * voxel, T, reg.TransformationEstimationForColoredICP(),
                                         criteria).transformation
    return np.asarray(T)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def register_pair(src: np.ndarray, dst: np.ndarray, voxel: float, with_scale: bool, tries: int = 3) -> np.ndarray:
    """``src`` → ``dst``: coarse registration (FPFH + RANSAC) with ``tries`` seeds, each refined by ICP
    at ``voxel``; the one with the largest overlap both ways is refined again at ``voxel`` / 2. Boxes
    on a floor look alike turned by 180°: one RANSAC run can settle on the turned pose, which
    overlaps almost as well one way."""
    best, best_score = None, -1.0
    for seed in range(tries):
        T = icp_sim3(src, dst, coarse_sim3(src, dst, voxel, seed=seed, with_scale=with_scale), voxel,
                     with_scale=with_scale)
        if not (np.isfinite(T).all() and np.linalg.det(T[:3, :3]) > 0):
            continue
        score = overlap(src, dst, T, voxel) + overlap(dst, src, np.linalg.inv(T), voxel)
        if score > best_score:
            best, best_score = T, score
    if best is None:
        return np.eye(4)
    T = icp_sim3(src, dst, best, voxel / 2, with_scale=with_scale, max_distance=2 * voxel)
    return T if np.isfinite(T).all() and np.linalg.det(T[:3, :3]) > 0 else best


def merge_clouds(clouds: list[np.ndarray], voxel: float | None = None, with_scale: bool = False) -> list[np.ndarray]:
    """Transforms (4×4, into the first cloud's frame) that register every cloud with the others:
    pairwise coarse (FPFH + RANSAC) and ICP alignment of each cloud to every other one, then a
    multi-way pose graph (Open3D) whose optimisation spreads the pairwise errors. Rigid unless
    ``with_scale`` (clouds of separate SfM models differ in scale)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(clouds) < 2:
        return [np.eye(4) for _ in clouds]
    voxel = voxel or spread(clouds[0])[1] / 50
    down = [_o3d_cloud(c, voxel) for c in clouds]  # for the information matrices, once per cloud
    graph = reg.PoseGraph()
    graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    odometry = np.eye(4)
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            T = register_pair(clouds[j], clouds[i], voxel, with_scale)  # j → i
            info = reg.get_information_matrix_from_point_clouds(down[j], down[i], 1.5 * voxel, T)
            if j == i + 1:  # odometry edge: chains the initial poses
                odometry = odometry @ T
                graph.nodes.append(reg.PoseGraphNode(odometry.copy()))
            graph.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=j != i + 1))
    reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                            reg.GlobalOptimizationConvergenceCriteria(),
                            reg.GlobalOptimizationOption(max_correspondence_distance=1.5 * voxel,
                                                         edge_prune_threshold=0.25, reference_node=0))
    return [np.asarray(node.pose) for node in graph.nodes]


def overlap(src: np.ndarray, dst: np.ndarray, T: np.ndarray, voxel: float) -> float:
    """Share of ``src``'s voxel-down-sampled points within 2 voxels of ``dst`` after T."""
    import open3d as o3d

    a, b = _o3d_cloud(src, voxel), _o3d_cloud(dst, voxel)
    return float(o3d.pipelines.registration.evaluate_registration(a, b, 2 * voxel, np.asarray(T, np.float64)).fitness)


def refine_alignment(clouds: list[np.ndarray], voxel: float | None = None,
                     min_overlap: float = 0.05) -> tuple[list[np.ndarray], list[tuple[int, int, float]]]:
    """Rigid corrections (4×4, into the first cloud's frame) for clouds already roughly in one frame, as
    the parts of one SfM model: point-to-plane ICP between every pair whose overlap (share of points
    within 2 voxels) is at least ``min_overlap``, then a pose graph over those edges. ``voxel`` defaults
    to 1/200 of the first cloud's spread. Returns the transforms and the edges (i, j, overlap)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(clouds) < 2:
        return [np.eye(4) for _ in clouds], []
    voxel = voxel or spread(clouds[0])[1] / 200
    down = [_o3d_cloud(c, voxel) for c in clouds]
    graph = reg.PoseGraph()
    for _ in clouds:
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    edges = []
    criteria = reg.ICPConvergenceCriteria(max_iteration=50)
    for j in range(1, len(clouds)):
        shares = [float(reg.evaluate_registration(down[j], down[i], 2 * voxel, np.eye(4)).fitness) for i in range(j)]
        best = int(np.argmax(shares))
        for i, share in enumerate(shares):
            if share < min_overlap:
                continue
            T = np.eye(4)
            for distance in (4 * voxel, 2 * voxel, voxel):
                T = reg.registration_icp(down[j], down[i], distance, T, reg.TransformationEstimationPointToPlane(),
                                         criteria).transformation
            info = reg.get_information_matrix_from_point_clouds(down[j], down[i], 2 * voxel, T)
            # the edge to the most overlapping earlier cloud is kept (a spanning forest); others may be pruned
            graph.edges.append(reg.PoseGraphEdge(j, i, T, info, uncertain=i != best))
            edges.append((i, j, share))
    if edges:
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(),
                                reg.GlobalOptimizationOption(max_correspondence_distance=2 * voxel,
                                                             edge_prune_threshold=0.25, reference_node=0))
    return [np.asarray(node.pose) for node in graph.nodes], edges
