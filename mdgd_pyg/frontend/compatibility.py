r"""Second-order spatial compatibility (SC²) pose estimation from putative matches (docs/method.md §20).

After Chen, Yang, Wang, Zhang, Xiang & Cui, "SC²-PCR: A Second Order Spatial Compatibility for Efficient and Robust
Point Cloud Registration", CVPR 2022. A pose-free alternative to RANSAC for match sets with few inliers: instead of
sampling random 3-match hypotheses, it grows one small, highly consistent match set around each of a few seed
matches and solves one pose per set.

With matches ``k = 1..N``, ``p_k`` in scan a and ``q_k`` in scan b (``p ~ T q``), the steps are:

1. **First-order compatibility** (the paper's length consistency, hard-thresholded): two correct matches preserve
   lengths,

   .. math:: C_{ij} = [\, |\,\lVert p_i - p_j\rVert - \lVert q_i - q_j\rVert\,| < d \,], \qquad C_{ii} = 0,

   with ``d = compat_factor * v`` (default ``2 v``, the RANSAC inlier distance ``tau`` of
   :func:`~mdgd_pyg.frontend.pairwise.register_pair`: two inliers within ``tau`` of their targets differ in length
   by at most ``2 tau``, but most pairs of inliers are far below that, and a tighter ``d`` rejects more outliers).
2. **Second-order compatibility**: ``SC² = C ⊙ (C C)``; ``SC²_ij`` counts the matches compatible with both
   ``i`` and ``j`` when ``i`` and ``j`` are compatible themselves. An outlier may be compatible with an inlier by
   chance, but it rarely shares many compatible matches with it, so ``SC²`` separates inliers from outliers far
   better than ``C`` (the paper's analysis). Only the seeds' rows of ``SC²`` are needed, so the estimator forms
   ``C[S] ⊙ (C[S] C)`` (``S x N`` instead of ``N x N`` of matrix products); :func:`sc2_matrix` gives the whole.
3. **Seeds**: the spectral score of each match (the leading eigenvector of ``C``, power iteration: Leordeanu &
   Hebert's spectral matching, as the paper uses), non-maximum suppression (a match is a seed candidate only if no
   match whose keypoint in scan b lies within ``nms_factor * v`` scores higher), then the ``seed_ratio * N``
   highest (at least 1, at most ``max_seeds``).
4. **Consensus sets** (the first of the paper's two sampling stages): for seed ``s``, the seed and the ``K - 1``
   matches with the largest ``SC²_sj`` among those compatible with it (``K = consensus``, default 30).
5. **Pose per set**: weighted Procrustes, weights = the leading eigenvector of the set's local
   ``SC²`` matrix ``C_S ⊙ (C_S C_S)`` (the paper's second stage keeps the set's top matches by this matrix; here its
   eigenvector weights all of them, which down-weights the chance members smoothly). All sets in one batch.
6. **Selection**: the hypothesis with the most matches (all ``M``, not only the capped ``N``) within ``tau`` of their
   targets; ties to the lower truncated residual ``sum min(r, tau)``, then to the better-ranked seed.
7. **Refinement**: two Procrustes passes on the inliers at ``2 tau`` then ``tau``, as register_pair's; a pass with
   fewer than 3 inliers keeps the previous pose.

**The cap** (``max_matches``, default 1000): ``C`` and its eigenvector use the ``max_matches`` matches of smallest
descriptor distance (mutual FPFH matches of 5000-keypoint scans: a median of 850-1140 a pair on the real sets of
benchmarks/bench_weak_pairs.py, more on strong pairs). ``C`` costs ``N^2`` memory (4 MiB in float32 at ``N = 1000``,
34 MiB at 3000) and the seeds' ``SC²`` rows ``S N^2`` products: on 2 cores a pair takes
44 ms at ``N = 1000``, 174 ms at 2000 and 412 ms at 3000 on generated matches (docs/method.md §20). The
hypotheses are still scored on every match.

Everything is deterministic (no random numbers) and runs single-threaded on the CPU (small matrices: thread barriers
cost more than they save on shared cores).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mdgd_pyg.frontend.matching import Matches
from mdgd_pyg.geometry import weighted_procrustes

__all__ = ["SC2Result", "compatibility_matrix", "sc2_matrix", "sc2_register"]


@dataclass(frozen=True)
class SC2Result:
    """The SC² pose of one pair.

    Attributes:
        T: ``(4, 4)`` float64, maps scan b into scan a (``p_a = T p_b``); the identity when not ok.
        n_inliers: matches (of all ``n_matches``) within ``tau`` of their targets at ``T``.
        n_matches: the pair's mutual matches ``M``.
        ok: False when no pose could be estimated; ``reason`` says why ("" when ok).
        n_seeds: consensus sets (hypotheses) scored.
    """

    T: np.ndarray
    n_inliers: int
    n_matches: int
    ok: bool
    reason: str = ""
    n_seeds: int = 0


def compatibility_matrix(p: torch.Tensor, q: torch.Tensor, d: float) -> torch.Tensor:
    """First-order hard compatibility ``C (N, N)`` float32 of matches ``p (N, 3)`` (scan a) ~ ``q (N, 3)`` (scan b):
    ``C_ij = 1`` where ``| |p_i - p_j| - |q_i - q_j| | < d``, 0 elsewhere and on the diagonal."""
    # centred, then float32: lengths lose < 1e-6 relative, far below any useful d, at half the cost of float64
    p, q = (p - p.mean(0)).float(), (q - q.mean(0)).float()
    C = ((torch.cdist(p, p) - torch.cdist(q, q)).abs() < d).float()
    C.fill_diagonal_(0.0)
    return C


def sc2_matrix(C: torch.Tensor) -> torch.Tensor:
    """Second-order compatibility ``C ⊙ (C C)`` of a 0/1 compatibility matrix ``(..., N, N)`` (exact in float32
    up to ``N = 2^24``)."""
    return C * (C @ C)


def _leading_eigenvector(W: torch.Tensor, iterations: int = 30, tol: float = 1e-5) -> torch.Tensor:
    """Leading eigenvector of non-negative symmetric ``W (..., N, N)`` by power iteration from the all-ones vector
    (no random start: deterministic); ``(..., N)``, unit norm, non-negative; zeros where ``W`` is all zero."""
    u = torch.ones(W.shape[:-1] + (1,), dtype=W.dtype)
    u = u / u.norm(dim=-2, keepdim=True)
    for _ in range(iterations):
        w = W @ u
        n = w.norm(dim=-2, keepdim=True)
        w = torch.where(n > 0, w / n.clamp_min(1e-30), torch.zeros_like(w))
        done = bool((w - u).abs().amax() <= tol)
        u = w
        if done:
            break
    return u.squeeze(-1)


def _failed(m: int, reason: str, n_seeds: int = 0) -> SC2Result:
    return SC2Result(np.eye(4), 0, m, False, reason, n_seeds)


def sc2_register(kp_a: np.ndarray, kp_b: np.ndarray, matches: Matches, voxel_size: float, *,
                 inlier_factor: float = 2.0, compat_factor: float = 2.0, max_matches: int = 1000,
                 seed_ratio: float = 0.1, max_seeds: int = 100, consensus: int = 30,
                 nms_factor: float = 2.0) -> SC2Result:
    """The SC² pose of scan b onto scan a from their mutual matches (see the module docstring).

    Args:
        kp_a: ``(Ka, 3)`` keypoints of a. kp_b: ``(Kb, 3)`` keypoints of b. matches: ``kp_a[idx_a] ~ kp_b[idx_b]``,
            ``M`` of them.
        voxel_size: ``v``; inlier distance ``tau = inlier_factor * v``, compatibility threshold
            ``d = compat_factor * v``, NMS radius ``nms_factor * v``.
        max_matches: ``N``, the matches of smallest descriptor distance that enter ``C`` (all when ``M <= N``).
        seed_ratio, max_seeds: ``ceil(seed_ratio * N)`` seeds, at most ``max_seeds``.
        consensus: ``K``, matches per consensus set (the seed included).

    Returns:
        :class:`SC2Result`; ``ok = False`` (``T = I``) with fewer than 3 matches, when no seed has 2 compatible
        matches, or when the best hypothesis has fewer than 3 inliers. Never NaN.
    """
    m = len(matches)
    if m < 3:
        return _failed(m, f"only {m} mutual matches; need >= 3")
    v = float(voxel_size)
    if not v > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    tau = inlier_factor * v
    src = np.asarray(kp_b, dtype=np.float64)[matches.idx_b]  # q, (M, 3)
    dst = np.asarray(kp_a, dtype=np.float64)[matches.idx_a]  # p, (M, 3)
    sel = np.arange(m)
    if m > max_matches:  # smallest descriptor distances; stable so ties go to the lower match index
        sel = np.sort(np.argsort(np.asarray(matches.dist), kind="stable")[:max_matches])
    n = len(sel)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        q = torch.from_numpy(src[sel])
        p = torch.from_numpy(dst[sel])
        C = compatibility_matrix(p, q, compat_factor * v)  # (N, N)
        score = _leading_eigenvector(C)  # (N,) spectral score
        qc = (q - q.mean(0)).float()
        # non-maximum suppression in scan b: a candidate has no higher-scoring match within the radius
        near = torch.cdist(qc, qc) < nms_factor * v
        higher = score[None, :] > score[:, None]
        cand = torch.nonzero(~(near & higher).any(1)).squeeze(1)
        cand = cand[score[cand] > 0]  # a match compatible with nothing seeds nothing
        if len(cand) == 0:
            return _failed(m, f"no two of {n} matches are length-compatible")
        n_seeds = min(max(int(np.ceil(seed_ratio * n)), 1), max_seeds, len(cand))
        order = np.argsort(-score[cand].numpy(), kind="stable")[:n_seeds]
        seeds = cand[torch.from_numpy(order)]  # (S,)
        Cs = C[seeds]  # (S, N)
        sc2 = Cs * (Cs @ C)  # the seeds' rows of C ⊙ (C C)
        k = min(consensus - 1, n - 1)
        # compatible matches only (SC²_sj = 0 for incompatible j); -1 marks the incompatible, so they rank last
        val, idx = torch.where(Cs > 0, sc2, torch.full_like(sc2, -1.0)).topk(k, dim=1, sorted=True)
        member = torch.cat((seeds[:, None], idx), 1)  # (S, K)
        valid = torch.cat((torch.ones(len(seeds), 1, dtype=torch.bool), val >= 0), 1)  # (S, K)
        enough = valid.sum(1) >= 3
        if not bool(enough.any()):
            return _failed(m, f"no seed among {n} matches has 2 compatible matches", int(len(seeds)))
        member, valid = member[enough], valid[enough]
        Cl = C[member[:, :, None], member[:, None, :]] * (valid[:, :, None] & valid[:, None, :])  # (S, K, K)
        w = _leading_eigenvector(sc2_matrix(Cl)).double() * valid  # (S, K)
        # a set whose local SC² is all zero (no triangle) falls back to plain weights on its valid members
        w = torch.where(w.sum(1, keepdim=True) > 0, w, valid.double())
        T = weighted_procrustes(q[member], p[member], w)  # (S, 4, 4)
        # score every hypothesis on all M matches
        S_all, D_all = torch.from_numpy(src), torch.from_numpy(dst)
        r = (S_all[None] @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3] - D_all[None]).norm(dim=2)  # (S, M)
        count = (r < tau).sum(1).numpy()
        trunc = r.clamp(max=tau).sum(1).numpy()
        best = int(np.lexsort((np.arange(len(count)), trunc, -count))[0])
        if count[best] < 3 or not torch.isfinite(T[best]).all():
            return _failed(m, f"no SC² hypothesis with >= 3 inliers among {m} matches", int(len(T)))
        T_best = T[best].numpy().copy()
        for thr in (2 * tau, tau):  # inside the one-thread block: multi-threaded, these small solves cost 20x more
            inl = _residuals(T_best, src, dst) < thr
            if inl.sum() >= 3:
                T_best = np.asarray(weighted_procrustes(src[inl], dst[inl]), dtype=np.float64)
    finally:
        torch.set_num_threads(threads)
    return SC2Result(T_best, int((_residuals(T_best, src, dst) < tau).sum()), m, True, "", int(len(T)))


def _residuals(T: np.ndarray, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    return np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - dst, axis=1)
