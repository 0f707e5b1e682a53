"""Translation re-vote of a pair whose pose the free-space test rejected (docs/method.md §23).

Along a street, a corridor or a row of shelves the same structure repeats every few metres. RANSAC on FPFH
matches then often finds the right rotation (the ground and the façades fix it) with a translation slid by one
period: the matches of the repeated structure agree with the slid pose as well as with the true one, and
sometimes there are more of them. The free-space test (:mod:`~mdgd_pyg.frontend.visibility`) sees the slid pose
(one scan's façade lands where the other's sensor saw through), but rejecting the pair loses it.

With the rotation ``R`` fixed, one match is a translation hypothesis ``t_k = q_k - R p_k``. The re-vote counts,
for each match, the others whose translation lies within ``tau`` of its own, takes the most supported ones as
peaks (each suppresses its neighbours within ``2 tau``), and refines the best ``max_peaks`` peaks other than the
rejected pose the same way as RANSAC's hypothesis (Procrustes at ``2 tau`` then ``tau``, then the pairwise ICP).
The caller keeps a candidate only when it has enough inliers and passes the free-space test
(:func:`~mdgd_pyg.pipeline.stages.revote_conflicts`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.matching import Matches

__all__ = ["REVOTE_PEAKS", "RevoteCandidate", "translation_peaks", "revote_translation"]

REVOTE_PEAKS = 4  # candidate translations refined per rejected pose


@dataclass(frozen=True)
class RevoteCandidate:
    """One refined re-vote: ``T (4, 4)`` maps scan b into scan a; ``votes``: matches within ``tau`` of the peak;
    ``n_inliers``: matches within ``tau`` at ``T``; ``icr``, ``ipr`` as :class:`~mdgd_pyg.frontend.pairwise.PairResult`;
    ``free_space``: the violation at ``T`` (``None`` when a scan has no viewpoint)."""

    T: np.ndarray
    votes: int
    n_inliers: int
    icr: float
    ipr: float
    free_space: float | None


def translation_peaks(src: np.ndarray, dst: np.ndarray, R: np.ndarray, tau: float,
                      max_peaks: int) -> list[tuple[int, np.ndarray]]:
    """The most supported translations of ``dst ~ R src + t``.

    Args:
        src, dst: ``(M, 3)`` matched points (scan b's, scan a's). R: ``(3, 3)`` the fixed rotation.
        tau: two matches vote for one translation when theirs lie within ``tau``.
        max_peaks: at most this many peaks.

    Returns:
        ``(votes, t (3,))`` by decreasing votes; ``t`` is the mean translation of the peak's voters.
    """
    from scipy.spatial import cKDTree

    t = np.asarray(dst, dtype=np.float64) - np.asarray(src, dtype=np.float64) @ np.asarray(R).T
    if len(t) == 0:
        return []
    tree = cKDTree(t)
    near = tree.query_ball_point(t, tau)
    votes = np.array([len(n) for n in near])
    taken = np.zeros(len(t), dtype=bool)
    peaks = []
    for k in np.argsort(-votes, kind="stable"):
        if taken[k]:
            continue
        peaks.append((int(votes[k]), t[near[k]].mean(0)))
        taken[tree.query_ball_point(t[k], 2 * tau)] = True
        if len(peaks) == max_peaks:
            break
    return peaks


def revote_translation(feat_a: ScanFeatures, feat_b: ScanFeatures, matches: Matches, T: np.ndarray,
                       voxel_size: float, *, inlier_factor: float = 2.0, plane_factor: float = 0.3,
                       max_peaks: int = REVOTE_PEAKS, seed: int = 0, icp: bool = True) -> list[RevoteCandidate]:
    """Refined candidates at the rotation of the rejected pose ``T`` (maps scan b into scan a), other than ``T``.

    Args:
        feat_a, feat_b: the scans' features (keypoints; down-sampled points and normals for the ICP and the
            free-space test; viewpoints for the latter).
        matches: their mutual matches. voxel_size: ``tau = inlier_factor * voxel_size``.
        max_peaks: peaks refined (the rejected pose's own peak, within ``2 tau`` of ``T``'s translation, is skipped).
        icp: refine each candidate with the pairwise point-to-plane ICP (needs down-sampled points).

    Returns:
        The candidates, by decreasing votes.
    """
    from mdgd_pyg.frontend.pairwise import ICP_MAX_POINTS, _icp, _ipr, _residuals
    from mdgd_pyg.frontend.visibility import free_space_violation
    from mdgd_pyg.geometry import weighted_procrustes

    tau = inlier_factor * float(voxel_size)
    src = np.asarray(feat_b.keypoints, dtype=np.float64)[matches.idx_b]
    dst = np.asarray(feat_a.keypoints, dtype=np.float64)[matches.idx_a]
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    clouds = feat_a.points is not None and feat_b.points is not None
    use_icp = icp and clouds
    seen = clouds and feat_a.viewpoint is not None and feat_b.viewpoint is not None
    out = []
    for votes, t in translation_peaks(src, dst, R, tau, max_peaks + 1):
        if np.linalg.norm(t - T[:3, 3]) <= 2 * tau or votes < 3:
            continue
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = R, t
        for r in (2 * tau, tau):
            inl = _residuals(X, src, dst) < r
            if inl.sum() >= 3:
                X = weighted_procrustes(src[inl], dst[inl])
        if use_icp:
            X = _icp(feat_a, feat_b, X, tau, ICP_MAX_POINTS, seed)
        inl = _residuals(X, src, dst) < tau
        n = int(inl.sum())
        ipr = _ipr(dst[inl], src[inl] @ X[:3, :3].T + X[:3, 3], plane_factor * voxel_size, seed)
        free = (free_space_violation(feat_a.points, feat_a.viewpoint, feat_b.points, feat_b.viewpoint, X, voxel_size)
                if seen else None)
        out.append(RevoteCandidate(X, votes, n, n / max(len(matches), 1), ipr, free))
        if len(out) == max_peaks:
            break
    return out
