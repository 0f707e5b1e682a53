"""The GT-ICP floor and the pair set the fine-registration benchmarks score: helpers of ``bench_fine.py`` and
``bench_real.py`` (NumPy, SciPy through :mod:`mdgd_pyg.synth`, Open3D imported lazily; no torch).

* :func:`gt_icp_floor` -- point-to-plane ICP of each evaluated pair started at its GT relative pose
  ``T_ij = P_i^-1 P_j``: how far ICP moves it is how well the best geometric alignment of the two clouds agrees
  with that GT. A method scored against the GT cannot, on median, do much better than this.
* :func:`overlapping_pairs` -- the pairs ``i < j`` whose GT overlap is at least ``min_overlap``.
* :func:`pair_errors` -- rotation (deg) / translation errors of predicted poses on given pairs.
* :func:`data_spacing` -- the median nearest-neighbour distance of a cloud (the data's own resolution).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["FLOOR_SCALES", "gt_icp_floor", "overlapping_pairs", "pair_errors", "data_spacing", "gt_overlap"]

#: The floor's resolutions, in multiples of its ``voxel``: coarse to fine, each started where the last stopped.
FLOOR_SCALES = (4.0, 2.0, 1.0)


def _rot_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) of ``(..., 3, 3)`` rotations (arccos of the trace, clipped)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def pair_errors(pred: np.ndarray, gt: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(re_deg, te)`` of ``T_ij = P_i^-1 P_j`` of ``pred`` against ``gt`` on ``pairs`` ``(P, 2)`` (NaN where a
    predicted pose is not finite). Same definition as :func:`mdgd_pyg.metrics.relative_errors`."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    re, te = np.full(len(pairs), np.nan), np.full(len(pairs), np.nan)
    for k, (i, j) in enumerate(pairs):
        if not (np.isfinite(pred[i]).all() and np.isfinite(pred[j]).all()):
            continue
        T = np.linalg.inv(pred[i]) @ pred[j]
        G = np.linalg.inv(gt[i]) @ gt[j]
        re[k] = _rot_deg(G[:3, :3].T @ T[:3, :3])
        te[k] = np.linalg.norm(T[:3, 3] - G[:3, 3])
    return re, te


def data_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on up to ``sample`` query points): the library's
    :func:`mdgd_pyg.frontend.descriptors.point_spacing` (imported here, so this module imports no torch)."""
    from mdgd_pyg.frontend.descriptors import point_spacing

    return point_spacing(points, sample, seed)


def gt_overlap(scans: Sequence[np.ndarray], gt_poses: np.ndarray, voxel: float) -> np.ndarray:
    """SGHR overlap (:func:`mdgd_pyg.synth.overlap_matrix`) at ``voxel``, radius ``3 voxel``: ``(N, N)``."""
    from mdgd_pyg.synth import overlap_matrix

    return overlap_matrix(scans, gt_poses, voxel, 3.0 * voxel)


def overlapping_pairs(overlap: np.ndarray, min_overlap: float) -> np.ndarray:
    """``(P, 2)`` pairs ``i < j`` with ``overlap[i, j] >= min_overlap``, in row order."""
    ii, jj = np.triu_indices(len(overlap), k=1)
    keep = overlap[ii, jj] >= min_overlap
    return np.stack([ii[keep], jj[keep]], 1)


def gt_icp_floor(
    scans: Sequence[np.ndarray],
    gt_poses: np.ndarray,
    pairs: np.ndarray,
    voxel: float,
    *,
    distance_voxels: float = 2.0,
    scales: Sequence[float] = FLOOR_SCALES,
    max_iterations: int = 30,
) -> dict[str, np.ndarray]:
    """Point-to-plane ICP of each pair started at the GT relative pose, and how far it moves it.

    Settings: each scan is voxel-averaged (Open3D ``voxel_down_sample``) at ``s * voxel`` for ``s`` in
    ``scales`` (default 4, 2, 1: coarse to fine, each level started at the previous level's result, the first
    at ``T_ij = P_i^-1 P_j``), normals by PCA on a hybrid search of radius ``3 s voxel`` / 30 neighbours, and
    Open3D ``registration_icp`` point-to-plane (source ``j``, target ``i``) with maximum correspondence distance
    ``distance_voxels * s * voxel`` (2 voxels) and at most ``max_iterations`` iterations (30; relative fitness
    and RMSE 1e-5). ``voxel`` should be the data's own point spacing (:func:`data_spacing`), or a little above it.
    Open3D's ICP is reproducible with one thread only: run with ``OMP_NUM_THREADS=1``.

    Args:
        scans: ``N`` point sets ``(K_i, 3)``, each in its own frame.
        gt_poses: ``(N, 4, 4)`` scan -> world poses.
        pairs: ``(P, 2)`` pairs ``(i, j)`` to evaluate (use the accuracy metric's pairs).
        voxel: the finest resolution (scan units).

    Returns:
        ``re_deg (P,)`` and ``te (P,)``: rotation (degrees) and translation of ``T_icp`` against ``T_gt``;
        ``fitness (P,)`` (Open3D's inlier fraction at the finest level) and ``rmse (P,)``; ``seconds`` (0-d).
    """
    import time

    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    levels: dict[tuple[int, float], o3d.geometry.PointCloud] = {}

    def cloud(k: int, s: float) -> o3d.geometry.PointCloud:
        if (k, s) not in levels:
            v = s * voxel
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(scans[k], dtype=np.float64)))
            pc = pc.voxel_down_sample(v)
            pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * v, max_nn=30))
            levels[(k, s)] = pc
        return levels[(k, s)]

    used = sorted({int(k) for k in pairs.reshape(-1)})
    out = {name: np.full(len(pairs), np.nan) for name in ("re_deg", "te", "fitness", "rmse")}
    criteria = reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=max_iterations)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        for k, (i, j) in enumerate(pairs):
            G = np.linalg.inv(gt_poses[i]) @ gt_poses[j]
            T = G.copy()
            res = None
            for s in scales:
                res = reg.registration_icp(cloud(j, s), cloud(i, s), distance_voxels * s * voxel, T,
                                           reg.TransformationEstimationPointToPlane(), criteria)
                if len(res.correspondence_set) >= 6:  # too few matches at a level: keep the pose
                    T = np.asarray(res.transformation)
            out["re_deg"][k] = _rot_deg(G[:3, :3].T @ T[:3, :3])
            out["te"][k] = np.linalg.norm(T[:3, 3] - G[:3, 3])
            out["fitness"][k], out["rmse"][k] = res.fitness, res.inlier_rmse
        for k in used:  # free the clouds
            for s in scales:
                levels.pop((k, s), None)
    out["seconds"] = np.asarray(time.perf_counter() - t0)
    return out
