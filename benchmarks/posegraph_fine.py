"""The alternative to the joint fine stage that issue 11 asks to measure: a pose graph whose edges carry ICP
information matrices, optimised by Open3D and iterated with re-association (docs/method.md §15.2).

Per resolution ``s`` of the joint stage's pyramid (``v, v/2, ...``) and round: every pair of placed scans whose
clouds overlap at the current poses is registered by Open3D's point-to-plane ICP started at ``T_ij = P_i^-1 P_j``
(correspondences within ``2 s``); the edge carries ``get_information_matrix_from_point_clouds``; Open3D's
``global_optimization`` (Levenberg-Marquardt, line process, edge prune 0.25, the root held) gives new poses. Rounds
repeat until no scan moves by more than ``0.1 s`` (at most ``rounds``). Used by ``bench_fine.py``; not a library
feature (the library's stage is :mod:`mdgd_pyg.fine.joint`).
"""

from __future__ import annotations

import time

import numpy as np


def posegraph_fine(points: list[np.ndarray], poses: np.ndarray, voxel_size: float, root: int = 0,
                   rounds: int = 4, min_fitness: float = 0.05) -> tuple[np.ndarray, float]:
    """Refined scan->world poses ``(N, 4, 4)`` and the seconds it took."""
    import open3d as o3d

    from mdgd_pyg.fine.clouds import SPACING_SAMPLE, fine_scales, pyramid_job
    from mdgd_pyg.fine.stage import MAX_POINTS
    from mdgd_pyg.frontend.descriptors import point_spacing

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    spacing = float(np.median([point_spacing(p, SPACING_SAMPLE) for p in points[:3]]))
    scales = fine_scales(voxel_size, spacing)
    pyr = [pyramid_job(p, scales, MAX_POINTS) for p in points]
    P = np.asarray(poses, dtype=np.float64).copy()
    n = len(points)
    for level, s in enumerate(scales):
        clouds = []
        for p in pyr:
            c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p.points[level].astype(np.float64)))
            c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
            clouds.append(c)
        for _ in range(rounds):
            graph = reg.PoseGraph()
            for k in range(n):
                graph.nodes.append(reg.PoseGraphNode(P[k]))
            for i in range(n):
                for j in range(i + 1, n):
                    T0 = np.linalg.solve(P[i], P[j])  # maps j into i; Open3D's edge (source j, target i)
                    icp = reg.registration_icp(clouds[j], clouds[i], 2 * s, T0,
                                               reg.TransformationEstimationPointToPlane())
                    if icp.fitness < min_fitness:
                        continue
                    info = reg.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 2 * s,
                                                                        icp.transformation)
                    # Open3D's PoseGraphEdge(s, t, T) asks T to map node s into node t: our j -> i.
                    graph.edges.append(reg.PoseGraphEdge(j, i, icp.transformation, info, uncertain=True))
            option = reg.GlobalOptimizationOption(max_correspondence_distance=2 * s, edge_prune_threshold=0.25,
                                                  reference_node=root)
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
                reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                        reg.GlobalOptimizationConvergenceCriteria(), option)
            new = np.stack([np.asarray(node.pose) for node in graph.nodes])
            moved = np.linalg.norm(new[:, :3, 3] - P[:, :3, 3], axis=1).max()
            P = new
            if moved < 0.1 * s:
                break
    return P, time.perf_counter() - t0
