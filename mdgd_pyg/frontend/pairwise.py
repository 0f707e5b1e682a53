r"""Pairwise registration from mutual matches: RANSAC, two Procrustes passes, ICR, IPR (docs/method.md §2.3-§2.6).

``T`` maps scan *b* into scan *a* (``p_a = T p_b``, i.e. ``T_ab = P_a^{-1} P_b``), so a pose-graph edge ``(b -> a)``
carries it unchanged.

**Thresholds, tied to the voxel size ``v``** (the reference hard-codes 0.07 m, about 2 voxels of 3DMatch): RANSAC and
ICR inlier distance ``tau = inlier_factor * v`` (default ``2 v``); Procrustes passes at ``2 tau`` then ``tau`` (keep the
previous ``T`` if a pass has < 3 inliers); IPR plane distance ``plane_factor * v`` (default ``0.3 v``: the reference's
0.01 m is 1/7 of its 0.07 m, docs/method.md §2.6).

**RANSAC** (``method="torch"``, the default): ``max_iterations`` random 3-match samples, drawn in batches; samples
failing Open3D's edge-length check (every side within 10 % between the two scans) are dropped before any pose is
solved; the rest get a closed-form Kabsch pose at once (Horn's quaternion, leading eigenvector by repeated squaring
of the 4x4 matrix: no per-sample SVD) and are scored in one GEMM (``|R s + t - d|^2`` is bilinear in a 17-vector per
pose and per match). Stops when ``log(1 - confidence) / log(1 - w^3)`` samples have been drawn for the best inlier
ratio ``w`` so far, or at ``max_iterations``. ``method="open3d"`` calls
``registration_ransac_based_on_correspondence`` with the same checkers (edge length 0.9, distance ``tau``) and
``RANSACConvergenceCriteria(max_iterations, confidence)`` (open3d >= 0.12 semantics). ``benchmarks/bench_frontend.py``
compares the two.

**Clique hypothesis** (``clique=``, optional): the Procrustes pose of the pose-free consistency clique of
:func:`~mdgd_pyg.frontend.matching.geometric_consistency` competes with the sampled ones: a safety net when the
sampling budget is too small for the inlier ratio. (It cannot shorten the sampling: the stopping rule depends only
on the best inlier ratio, which the sampling finds too on the pairs where it stops early.)

**SC² hypothesis** (``sc2=True``, optional; or ``sc2_below=k``: only as a re-check of a RANSAC pose with fewer than
``k`` inliers): the pose of :func:`~mdgd_pyg.frontend.compatibility.sc2_register`
(second-order compatibility, docs/method.md §20) competes the same way (the better of it and the clique's). Unlike
the clique's, a good SC² pose does shorten the sampling: RANSAC starts from its inlier ratio, so the stopping rule
is met after fewer samples.

**ICR** = inliers at ``tau`` / ``|C|`` (the reference code's definition, docs/method.md §2.5; the paper divides by
``|F_a|``, the keypoint count, which is ``n_inliers / n_keypoints`` and can be recomputed from the result). **IPR** =
share of the ``2n`` merged inlier points (``a``'s and ``T b``'s) on the largest plane (Open3D ``segment_plane``,
seeded); 1 when ``n < 2``. Fewer than 3 matches or no 3-inlier hypothesis gives ``ok = False``, ``T = I``, ``icr = 0``,
``ipr = 1`` and the reason, never NaN.

**ICP** (``icp=True``, off by default): point-to-plane ICP (Open3D) of the down-sampled clouds, started at the
refined ``T``, correspondence distance ``tau``; ICR/IPR are then measured at the ICP pose. At most
``ICP_MAX_POINTS`` of scan b's points (a seeded random subset) are matched into all of scan a's: the source's
queries are the ICP's cost (on generated room fragments of 11-17 k points at 5 cm, 100 ms a pair with all of them,
37 ms with 4000, the median pair error unchanged; ``benchmarks/results/scale.md``), and the joint fine stage
refines the poses on the full clouds afterwards. With ``icp_min_inliers``, a pair whose RANSAC + Procrustes pose
has fewer inliers is not refined: such poses are nearly always wrong (two scans that do not overlap), and ICP on
them runs to its iteration cap. On a generated 50-scan floor, ICP took 235 ms a pair on those and 82 ms on pairs
with GT overlap above 0.3; of 221 registered pairs with fewer than 8 RANSAC inliers one reached the pipeline's 10
after ICP (``ICP_GATE``: the pipeline asks for 0.8 of its ``min_inliers``). The ICP stops at 30 iterations or
when fitness and RMSE change by less than ``ICP_RELATIVE`` = 1e-4 (Open3D's default is 1e-6): on the kitchen's
14 and the bunny's 23 registered pairs the median errors against the GT were the same to 0.003° and 0.4 mm, for
27 instead of 45 ms (kitchen) and 31 instead of 35 ms (bunny) a pair.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.geometry import quaternion_to_matrix, se3_apply, weighted_procrustes

__all__ = ["ICP_MAX_POINTS", "ICP_GATE", "ICP_RELATIVE", "PairResult", "register_pair", "kabsch_batched",
           "median_nn_distance"]

ICP_MAX_POINTS = 5000  # source points of the pairwise ICP (see the module docstring)
#: the pipeline runs the pairwise ICP only on a RANSAC pose with at least this share of its ``min_inliers``
#: (see the module docstring)
ICP_GATE = 0.8
#: the pairwise ICP stops when fitness and RMSE change by less than this fraction (see the module docstring)
ICP_RELATIVE = 1e-4


@dataclass
class PairResult:
    """Registration of one pair.

    Attributes:
        T: ``(4, 4)`` float64, maps scan b into scan a.
        icr: inlier correspondence ratio in ``[0, 1]``. ipr: inlier plane ratio in ``[0, 1]``.
        n_matches: ``|C|``. n_inliers: matches within ``tau`` at ``T``.
        ok: False when the pair could not be registered; ``reason`` says why ("" when ok).
        iterations: RANSAC samples drawn.
    """

    T: np.ndarray
    icr: float
    ipr: float
    n_matches: int
    n_inliers: int
    ok: bool
    reason: str = ""
    iterations: int = 0


@contextmanager
def _one_thread():
    """Run torch single-threaded inside the block (restored after). The RANSAC tensors are small: on 2 shared
    cores, OpenMP barriers between threads cost more than the arithmetic (measured 3-10x slower with 2 threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _failed(n_matches: int, reason: str, iterations: int = 0) -> PairResult:
    return PairResult(np.eye(4), 0.0, 1.0, n_matches, 0, False, reason, iterations)


def kabsch_batched(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid motions for many small point sets without SVD: ``(H, n, 3) x2 -> R (H, 3, 3), t (H, 3)``.

    Horn's method: the optimal unit quaternion is the leading eigenvector of a symmetric 4x4 matrix ``N``; it is
    found by squaring ``N + s I`` (shifted to be positive semi-definite) 16 times, so the eigen-gap ratio enters
    to the power 65536, then reading the largest column. Float64 inside.
    """
    s, d = src.double(), dst.double()
    cs, cd = s.mean(1, keepdim=True), d.mean(1, keepdim=True)
    S = (s - cs).transpose(1, 2) @ (d - cd)  # S[i, j] = sum s_i d_j
    xx, xy, xz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    yx, yy, yz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    zx, zy, zz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = torch.stack(
        (
            xx + yy + zz, yz - zy, zx - xz, xy - yx,
            yz - zy, xx - yy - zz, xy + yx, zx + xz,
            zx - xz, xy + yx, -xx + yy - zz, yz + zy,
            xy - yx, zx + xz, yz + zy, -xx - yy + zz,
        ),
        -1,
    ).reshape(-1, 4, 4)  # fmt: skip
    shift = S.flatten(1).norm(dim=1).clamp_min(1e-30) * math.sqrt(3.0)  # >= |every eigenvalue of N|
    A = N + shift[:, None, None] * torch.eye(4, dtype=N.dtype)
    for _ in range(16):  # gap ratio ^ 65536: converges even for nearly collinear samples (sigma_2 ~ 1e-3 sigma_1)
        A = A / A.flatten(1).norm(dim=1)[:, None, None]
        A = (A[:, :, :, None] * A[:, None, :, :]).sum(2)  # A @ A; broadcasting beats bmm on 4x4 blocks
    col = A.norm(dim=1).argmax(1)  # A ~ q q^T: its largest column is parallel to q
    q = torch.gather(A, 2, col[:, None, None].expand(-1, 4, 1)).squeeze(2)  # (w, x, y, z)
    R = quaternion_to_matrix(torch.cat((q[:, 1:], q[:, :1]), 1))
    t = cd.squeeze(1) - (R @ cs.squeeze(1)[..., None]).squeeze(-1)
    return R, t


def _ransac_torch(src: torch.Tensor, dst: torch.Tensor, tau: float, max_iterations: int, confidence: float,
                  seed: int, init: tuple[np.ndarray, int] | None = None, batch: int = 16000,
                  edge_ratio: float = 0.9) -> tuple[np.ndarray, int, int]:
    """Best pose (dst ~ R src + t) of sampled 3-match hypotheses; returns (T (4, 4), inliers, samples drawn).

    ``init = (T, inliers)`` is a hypothesis to beat (e.g. from the consistency clique).
    """
    m = len(src)
    g = torch.Generator().manual_seed(seed)
    # Centre both sets so the expanded residual below loses no float32 precision on far-off coordinates.
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s, d = (src - mu_s).float(), (dst - mu_d).float()
    ones = torch.ones(m, 1)
    # |R s + t - d|^2 = |s|^2 + |d|^2 + |t|^2 + 2 (R^T t).s - 2 vec(R).vec(d s^T) - 2 t.d : one GEMM per batch
    match_feat = torch.cat(((s * s).sum(1, keepdim=True) + (d * d).sum(1, keepdim=True), ones, s,
                            (d[:, :, None] * s[:, None, :]).flatten(1), d), 1).T.contiguous()  # (17, M)
    # Open3D's edge-length check, once for all match pairs: |s_i - s_j| and |d_i - d_j| within 10 % (False on the
    # diagonal, so samples repeating a match are rejected too).
    Ls, Ld = torch.cdist(s, s), torch.cdist(d, d)
    compat = ((Ls > edge_ratio * Ld) & (Ld > edge_ratio * Ls)).flatten()
    best_n, best_R, best_t, drawn = -1, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), 0
    if init is not None:  # express the given T in the centred frame: t_c = t + R mu_s - mu_d
        R0 = torch.from_numpy(init[0][:3, :3]).double()
        best_n, best_R = init[1], R0
        best_t = torch.from_numpy(init[0][:3, 3]).double() + R0 @ mu_s.double() - mu_d.double()
    tau2 = tau * tau
    log_fail = math.log(max(1.0 - confidence, 1e-12))
    n_batches = 0
    while drawn < max_iterations:
        # small first batches let easy pairs stop early; larger later ones amortise the per-batch overhead
        h = min(2000 * 2**n_batches, batch, max_iterations - drawn)
        n_batches += 1
        drawn += h
        i0, i1, i2 = torch.randint(m, (3, h), generator=g)
        good = compat[i0 * m + i1] & compat[i1 * m + i2] & compat[i0 * m + i2]
        if good.any():
            idx = torch.stack((i0[good], i1[good], i2[good]), 1)
            ps, pd = s[idx], d[idx]  # (H, 3, 3)
            R, t = kabsch_batched(ps, pd)
            Rf, tf = R.float(), t.float()
            # Open3D's distance checker: the three sample matches must themselves be inliers.
            r3 = ((ps @ Rf.transpose(1, 2) + tf[:, None]) - pd).square().sum(2)
            keep = (r3 < tau2).all(1)
            if keep.any():
                Rf, tf, R, t = Rf[keep], tf[keep], R[keep], t[keep]
                hyp = torch.cat((torch.ones(len(tf), 1), (tf * tf).sum(1, keepdim=True),
                                 2 * (Rf.transpose(1, 2) @ tf[..., None]).squeeze(-1), -2 * Rf.flatten(1),
                                 -2 * tf), 1)  # (H, 17)
                n_in = ((hyp @ match_feat) < tau2).sum(1)
                k = int(n_in.argmax())
                if int(n_in[k]) > best_n:
                    best_n, best_R, best_t = int(n_in[k]), R[k], t[k]
        w = max(best_n, 0) / m
        if w > 0 and drawn >= log_fail / math.log(max(1.0 - w**3, 1e-300)) - 1e-9:
            break
    T = np.eye(4)
    T[:3, :3] = best_R.numpy()
    # undo the centring: dst = R (src - mu_s) + t + mu_d
    T[:3, 3] = best_t.numpy() + mu_d.double().numpy() - best_R.numpy() @ mu_s.double().numpy()
    return T, best_n, drawn


def _ransac_open3d(src: np.ndarray, dst: np.ndarray, tau: float, max_iterations: int, confidence: float,
                   seed: int) -> tuple[np.ndarray, int, int]:
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    m = len(src)
    corr = o3d.utility.Vector2iVector(np.stack((np.arange(m), np.arange(m)), 1).astype(np.int32))
    res = reg.registration_ransac_based_on_correspondence(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst)),
        corr, tau, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(tau)],
        reg.RANSACConvergenceCriteria(max_iterations, confidence),
    )
    T = np.asarray(res.transformation, dtype=np.float64).copy()
    return T, len(res.correspondence_set), max_iterations  # Open3D does not report the iterations used


def _residuals(T: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)


def register_pair(
    kp_a: np.ndarray,
    kp_b: np.ndarray,
    matches: Matches,
    voxel_size: float,
    *,
    method: str = "torch",
    inlier_factor: float = 2.0,
    plane_factor: float = 0.3,
    max_iterations: int = 50000,
    confidence: float = 0.999,
    seed: int = 0,
    clique: np.ndarray | None = None,
    sc2: bool = False,
    sc2_below: int = 0,
    icp: bool = False,
    icp_max_points: int | None = None,
    icp_min_inliers: int = 0,
    scan_a: ScanFeatures | None = None,
    scan_b: ScanFeatures | None = None,
) -> PairResult:
    """Register scan b onto scan a from their mutual matches.

    Args:
        kp_a: ``(Ka, 3)`` keypoints of a. kp_b: ``(Kb, 3)`` keypoints of b. matches: ``kp_a[idx_a] ~ kp_b[idx_b]``.
        voxel_size: sets ``tau = inlier_factor * voxel_size`` and the plane distance ``plane_factor * voxel_size``.
        method: ``"torch"`` (batched, default) or ``"open3d"`` RANSAC.
        max_iterations, confidence: RANSAC stopping rule (samples drawn; probability of one all-inlier sample).
        seed: RANSAC and plane-fit seed.
        clique: optional indices into ``matches`` of mutually consistent matches (``Consistency.clique`` from
            :func:`~mdgd_pyg.frontend.matching.geometric_consistency`); their Procrustes pose is one more
            hypothesis.
        sc2: also estimate the SC² pose (:func:`~mdgd_pyg.frontend.compatibility.sc2_register`, same ``tau``) and
            let it compete with the sampled (and clique) hypotheses; off by default.
        sc2_below: a re-check instead: only when RANSAC's best hypothesis has fewer inliers than this, estimate the
            SC² pose and keep it if it has more (0: never).
        icp: refine with point-to-plane ICP on ``scan_a.points/normals`` and ``scan_b.points`` (both needed).
        icp_max_points: at most this many of ``scan_b.points`` in the ICP (seeded by ``seed``; default
            ``ICP_MAX_POINTS``, ``0``: all of them).
        icp_min_inliers: no ICP when the refined RANSAC pose has fewer inliers than this.

    Returns:
        :class:`PairResult`; ``ok = False`` (``T = I``, ``icr = 0``, ``ipr = 1``) with < 3 matches or when no
        hypothesis has 3 inliers.
    """
    if method not in ("torch", "open3d"):
        raise ValueError(f"method must be 'torch' or 'open3d', got {method!r}")
    if icp and (scan_a is None or scan_b is None or scan_a.points is None or scan_b.points is None):
        raise ValueError("icp=True needs scan_a and scan_b with down-sampled points and normals")
    m = len(matches)
    if m < 3:
        return _failed(m, f"only {m} mutual matches; need >= 3")
    tau = inlier_factor * float(voxel_size)
    src = np.asarray(kp_b, dtype=np.float64)[matches.idx_b]
    dst = np.asarray(kp_a, dtype=np.float64)[matches.idx_a]
    init = None
    if clique is not None and len(clique) >= 3:
        Tc = weighted_procrustes(src[clique], dst[clique])
        init = (Tc, int((_residuals(Tc, src, dst) < tau).sum()))
    if sc2:
        from mdgd_pyg.frontend.compatibility import sc2_register

        r2 = sc2_register(kp_a, kp_b, matches, voxel_size, inlier_factor=inlier_factor)
        if r2.ok and (init is None or r2.n_inliers > init[1]):
            init = (r2.T, r2.n_inliers)
    if method == "torch":
        with _one_thread():
            T, n0, drawn = _ransac_torch(torch.from_numpy(src), torch.from_numpy(dst), tau, max_iterations,
                                         confidence, seed, init)
    else:
        T, n0, drawn = _ransac_open3d(src, dst, tau, max_iterations, confidence, seed)
        if init is not None and init[1] > n0:  # Open3D cannot be seeded with a hypothesis: compare afterwards
            T, n0 = init
    if not sc2 and sc2_below > 0 and n0 < sc2_below:
        from mdgd_pyg.frontend.compatibility import sc2_register

        r2 = sc2_register(kp_a, kp_b, matches, voxel_size, inlier_factor=inlier_factor)
        if r2.ok and r2.n_inliers > n0:
            T, n0 = r2.T, r2.n_inliers
    if n0 < 3:
        return _failed(m, f"no RANSAC hypothesis with >= 3 inliers among {m} matches", drawn)
    for r in (2 * tau, tau):
        inl = _residuals(T, src, dst) < r
        if inl.sum() >= 3:
            T = weighted_procrustes(src[inl], dst[inl])
    inl = _residuals(T, src, dst) < tau
    if icp and inl.sum() >= icp_min_inliers:
        cap = ICP_MAX_POINTS if icp_max_points is None else icp_max_points
        T = _icp(scan_a, scan_b, T, tau, cap, seed)
        inl = _residuals(T, src, dst) < tau
    n = int(inl.sum())
    return PairResult(T, n / m, _ipr(dst[inl], src[inl] @ T[:3, :3].T + T[:3, 3], plane_factor * voxel_size, seed),
                      m, n, True, "", drawn)


def _ipr(pa: np.ndarray, pb: np.ndarray, dist: float, seed: int) -> float:
    if len(pa) < 2:
        return 1.0
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate((pa, pb))))
    _, idx = pcd.segment_plane(distance_threshold=dist, ransac_n=3, num_iterations=1000)
    return len(idx) / (2 * len(pa))


def _icp(scan_a: ScanFeatures, scan_b: ScanFeatures, T: np.ndarray, dist: float, max_points: int = 0,
         seed: int = 0) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan_a.points.astype(np.float64)))
    if scan_a.normals is not None:
        target.normals = o3d.utility.Vector3dVector(scan_a.normals.astype(np.float64))
    else:
        target.estimate_normals()
    src = scan_b.points
    if max_points and len(src) > max_points:
        src = src[np.sort(np.random.default_rng(seed).choice(len(src), max_points, replace=False))]
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src, dtype=np.float64)))
    res = reg.registration_icp(source, target, dist, T, reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(relative_fitness=ICP_RELATIVE, relative_rmse=ICP_RELATIVE,
                                                          max_iteration=30))
    return np.asarray(res.transformation, dtype=np.float64).copy()


def median_nn_distance(points_j, points_i, T_ij, max_dist: float = 0.2) -> float:
    """``sigma_ij``: median NN distance from ``T_ij``-mapped points of scan ``j`` to scan ``i``, over
    distances below ``max_dist`` (``inf`` if none). Points ``(K, 3)`` rows; ``max_dist`` in the scans' unit."""
    from scipy.spatial import cKDTree

    moved = np.asarray(se3_apply(torch.as_tensor(T_ij).double(), torch.as_tensor(points_j).double()))
    d, _ = cKDTree(np.asarray(points_i, dtype=np.float64)).query(moved, k=1, distance_upper_bound=max_dist)
    d = d[np.isfinite(d) & (d < max_dist)]
    return float(np.median(d)) if d.size else float("inf")
