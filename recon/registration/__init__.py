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


def _spread(points: np.ndarray) -> tuple[np.ndarray, float]:
    centre = np.median(points, axis=0)
    return centre, float(np.sqrt(np.mean(np.sum((points - centre) ** 2, axis=1))))


def coarse_sim3(src: np.ndarray, dst: np.ndarray, voxel: float | None = None, seed: int = 0,
                with_scale: bool = True) -> np.ndarray:
    """Scale from the ratio of RMS spreads (with ``with_scale``; for clouds of the same extent), then
    rotation and translation by FPFH feature matching with RANSAC on voxel-down-sampled copies
    (``voxel`` defaults to 1/40 of the target's spread)."""
    import open3d as o3d

    c_src, r_src = _spread(src)
    c_dst, r_dst = _spread(dst)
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
    _, r_dst = _spread(dst)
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
    # Point-to-plane is rigid: apply it after the scaled transform.
    a_scaled = o3d.geometry.PointCloud(a).transform(T)
    a_scaled.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    fine = reg.registration_icp(a_scaled, b, 1.5 * voxel, np.eye(4), reg.TransformationEstimationPointToPlane(),
                                reg.ICPConvergenceCriteria(max_iteration=50)).transformation
    return np.asarray(fine) @ np.asarray(T)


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


def merge_clouds(clouds: list[np.ndarray], voxel: float | None = None, with_scale: bool = False) -> list[np.ndarray]:
    """Transforms (4×4, into the first cloud's frame) that register every cloud with the others:
    pairwise coarse (FPFH + RANSAC) and ICP alignment of each cloud to every other one, then a
    multi-way pose graph (Open3D) whose optimisation spreads the pairwise errors. Rigid unless
    ``with_scale`` (clouds of separate SfM models differ in scale)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(clouds) < 2:
        return [np.eye(4) for _ in clouds]
    _, spread = _spread(clouds[0])
    voxel = voxel or spread / 50
    down = [_o3d_cloud(c, voxel) for c in clouds]  # for the information matrices, once per cloud
    graph = reg.PoseGraph()
    graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
    odometry = np.eye(4)
    for i in range(len(clouds)):
        for j in range(i + 1, len(clouds)):
            coarse = coarse_sim3(clouds[j], clouds[i], voxel, with_scale=with_scale)
            T = icp_sim3(clouds[j], clouds[i], coarse, voxel / 2, with_scale=with_scale)  # j → i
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
