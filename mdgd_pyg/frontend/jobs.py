"""The per-scan and per-pair work of the pipeline as job functions: the unit a scheduler runs.

Each job is a module-level function of plain, picklable inputs (NumPy arrays, dataclasses of them, numbers) that
returns a small dataclass, so a process pool, Ray or Dask can run it with ``fn(*args)``. A job changes no state
outside itself: its thread count is an argument (``threads``), applied for the job's duration by
:func:`limit_threads` and restored after, and its randomness comes from its ``seed`` argument.

Thread settings are per process (torch's and Open3D's are process-wide), so parallel jobs belong in separate
processes, not threads of one process.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mdgd_pyg.errors import MdgdError
from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.io.sources import ScanSource, load_points

if TYPE_CHECKING:  # torch: the features jobs run without it (docs/architecture.md, background import)
    from mdgd_pyg.frontend.matching import Matches

__all__ = ["limit_threads", "features_job", "match_job", "register_job", "icp_job", "PairMatch", "PairRegistration"]


@contextmanager
def limit_threads(n: int) -> Iterator[None]:
    """Run a block with ``n`` torch intra-op threads and ``n`` Open3D threads, then restore both.

    Registration and ICP jobs get one thread (``PipelineConfig.threads``): Open3D's ICP sums in a thread-dependent
    order (poses reproducible only to ~1e-5 with more than one thread). Features, matching and pyramids get
    :meth:`~mdgd_pyg.config.PipelineConfig.job_threads` (every core when jobs run one after another): their results
    do not depend on it. On cores shared with other busy processes, OpenMP's waiting threads can make several
    threads much slower than one (matching once ran 10-20x slower with 2 threads at a load of 5-10): set
    ``feature_threads=1`` there.
    """
    import sys

    import open3d as o3d

    # torch only where it is imported already: the features jobs use none, and importing it here would make them
    # wait for it (mdgd register imports it on a background thread meanwhile)
    torch = sys.modules.get("torch")
    if torch is None or getattr(torch.__spec__, "_initializing", False):  # absent, or another thread imports it
        old_o3d = o3d.utility.get_max_threads()
        if old_o3d == int(n):
            yield
            return
        o3d.utility.set_max_threads(int(n))
        try:
            yield
        finally:
            o3d.utility.set_max_threads(old_o3d)
        return
    old_torch, old_o3d = torch.get_num_threads(), o3d.utility.get_max_threads()
    if old_torch == old_o3d == int(n):  # nothing to change (jobs on the threads of map_jobs: set once, there)
        yield
        return
    torch.set_num_threads(int(n))
    o3d.utility.set_max_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old_torch)
        o3d.utility.set_max_threads(old_o3d)


def features_job(points: ScanSource, voxel_size: float, max_keypoints: int, seed: int,
                 viewpoint: np.ndarray | None = None, normals: np.ndarray | None = None,
                 threads: int = 1) -> ScanFeatures:
    """Keypoints + FPFH of one scan (:func:`~mdgd_pyg.frontend.descriptors.compute_features`).

    Args: points ``(K, 3)``, or a :class:`~mdgd_pyg.io.sources.ScanFile` the job reads; normals ``(K, 3)`` or
    ``None`` (estimated); viewpoint ``(3,)`` or ``None``.
    Raises :class:`~mdgd_pyg.errors.ScanReadError` for a scan that gives no features (e.g. degenerate), or whose
    file cannot be read again.
    """
    from mdgd_pyg.frontend.descriptors import compute_features

    with limit_threads(threads):
        return compute_features(load_points(points), voxel_size=voxel_size, max_keypoints=max_keypoints, seed=seed,
                                viewpoint=viewpoint, normals=normals)


@dataclass(frozen=True)
class PairMatch:
    """Mutual matches of a pair and the size of their greedy length-consistent clique."""

    matches: Matches
    clique_size: int


def match_job(feat_a: ScanFeatures, feat_b: ScanFeatures, voxel_size: float, threads: int = 1) -> PairMatch:
    """Mutual nearest neighbours of two scans' descriptors and their pose-free geometric consistency."""
    from mdgd_pyg.frontend.matching import geometric_consistency, mutual_nn

    with limit_threads(threads):
        m = mutual_nn(feat_a.descriptors, feat_b.descriptors)
        q = geometric_consistency(feat_a.keypoints, feat_b.keypoints, m, voxel_size)
    return PairMatch(m, int(q.clique_size))


@dataclass(frozen=True)
class PairRegistration:
    """One registered pair ``(a, b)``: ``T (4, 4)`` maps scan b into scan a.

    ``ok``: RANSAC found a pose (with >= 3 inliers; the pipeline's own minimum is applied by the caller).
    ``residual``: median NN distance after ``T`` (the Pruned rule), ``None`` when not asked for or not ok.
    ``free_space``: :func:`~mdgd_pyg.frontend.visibility.free_space_violation` at ``T``, ``None`` when not asked
    for, not ok, or a scan has no viewpoint or no down-sampled points.
    """

    T: np.ndarray
    icr: float
    ipr: float
    n_inliers: int
    ok: bool
    reason: str = ""
    residual: float | None = None
    free_space: float | None = None


def register_job(feat_a: ScanFeatures, feat_b: ScanFeatures, matches: Matches, voxel_size: float, seed: int,
                 icp: bool = True, ransac_iterations: int = 50000, ransac_confidence: float = 0.999,
                 residual_range: float | None = None, threads: int = 1,
                 free_space: bool = True, icp_min_inliers: int = 0, sc2: str = "off",
                 sc2_below: int = 0) -> PairRegistration:
    """RANSAC + Procrustes (+ point-to-plane ICP when both scans have down-sampled points) of scan b onto scan a.

    ``residual_range``: also measure the median NN residual over distances below it (Pruned graphs; needs the
    down-sampled points). ``free_space``: also measure the free-space violation (when both scans have a viewpoint
    and down-sampled points; about 10-20 ms a pair). ``icp_min_inliers``: no ICP for a RANSAC pose with fewer
    inliers (:data:`~mdgd_pyg.frontend.pairwise.ICP_GATE`). ``sc2``: ``"all"``: the SC² pose competes with RANSAC's;
    ``"weak"``: it re-checks a RANSAC pose with fewer than ``sc2_below`` inliers
    (:func:`~mdgd_pyg.frontend.pairwise.register_pair`).
    """
    from mdgd_pyg.frontend.pairwise import median_nn_distance, register_pair
    from mdgd_pyg.frontend.visibility import free_space_violation

    use_icp = icp and feat_a.points is not None and feat_b.points is not None
    with limit_threads(threads):
        res = register_pair(feat_a.keypoints, feat_b.keypoints, matches, voxel_size, seed=seed, icp=use_icp,
                            max_iterations=ransac_iterations, confidence=ransac_confidence,
                            icp_min_inliers=icp_min_inliers, sc2=sc2 == "all",
                            sc2_below=sc2_below if sc2 == "weak" else 0, scan_a=feat_a if use_icp else None,
                            scan_b=feat_b if use_icp else None)
        T = np.asarray(res.T, dtype=np.float64)
        residual = None
        if residual_range is not None and res.ok:
            if feat_a.points is None or feat_b.points is None:
                raise MdgdError("graph='pruned' needs down-sampled points; user features (.npz) have none")
            residual = median_nn_distance(feat_b.points, feat_a.points, T, max_dist=residual_range)
        free = None
        if free_space and res.ok and all(f.points is not None and f.viewpoint is not None
                          for f in (feat_a, feat_b)):
            free = free_space_violation(feat_a.points, feat_a.viewpoint, feat_b.points, feat_b.viewpoint, T,
                                        voxel_size)
    return PairRegistration(T, float(res.icr), float(res.ipr), int(res.n_inliers), bool(res.ok), res.reason,
                            residual, free)


def icp_job(feat_a: ScanFeatures, feat_b: ScanFeatures, T_ab: np.ndarray, max_distance: float,
            threads: int = 1) -> np.ndarray:
    """Point-to-plane ICP of scan b's down-sampled points onto scan a's (with normals), started at ``T_ab``;
    returns ``T_ab`` itself when fewer than 3 correspondences remain (the pair lost its overlap)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    with limit_threads(threads):
        target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(feat_a.points, dtype=np.float64)))
        target.normals = o3d.utility.Vector3dVector(np.asarray(feat_a.normals, dtype=np.float64))
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(feat_b.points, dtype=np.float64)))
        res = reg.registration_icp(source, target, max_distance, np.asarray(T_ab, dtype=np.float64),
                                   reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=30))
    if len(res.correspondence_set) < 3:
        return np.asarray(T_ab, dtype=np.float64)
    return np.asarray(res.transformation, dtype=np.float64).copy()
