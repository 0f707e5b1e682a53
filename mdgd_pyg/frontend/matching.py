r"""Mutual nearest-neighbour matching of descriptors, match statistics, pose-free geometric consistency.

**Mutual NN** (:func:`mutual_nn`, docs/method.md §2.1): ``C = {(a, b) : b = NN_B(a), a = NN_A(b)}`` in Euclidean
descriptor distance, ties to the lowest index. One GEMM per chunk of rows of ``A`` serves both directions: with
augmented rows ``a' = [a, -|a|^2/2, 1]`` and ``b' = [b, 1, -|b|^2/2]``, ``a'.b' = -|a - b|^2 / 2``, so the row
argmax is ``NN_B(a)``, and ``a`` is mutual iff its row maximum equals the running column maximum of its partner
(values only, no argmax over columns). No ``Ka x Kb`` matrix beyond one ``chunk x Kb`` block (cache-resident)
exists; on 2 threads this is faster than a single full ``A B^T`` GEMM. The returned distances are recomputed
directly as ``|a - b|`` for the matched pairs (no cancellation). Like every float32 GEMM method it can differ from
exact float64 MNN on near-duplicate descriptors (< 1 % of the matches on FPFH).

**Match statistics** (:func:`match_statistics`, docs/method.md §2.2 with two changes from §14.3, §14.7):
``[|C| / min(|F_a|, |F_b|), Y(t_1), ..., Y(t_4), mean, median, std]`` of the matched distances, ``Y(t)`` the
empirical CDF (strict ``<``). The paper's thresholds (0.30-0.45, chosen for YOHO) put nearly every FPFH distance
below the first one; the thresholds here are quantiles of the descriptor's own pooled matched distances
(:func:`ecdf_thresholds`, default quantiles 0.10/0.25/0.50/0.75, computed once per dataset from all pairs, no
labels). ``|C|`` is normalised by ``min`` rather than the lower-index scan's count, which makes the statistic
symmetric and fairer when keypoint counts differ.

**Geometric consistency** (:func:`geometric_consistency`): two correct matches ``i, j`` preserve lengths,
``| |a_i - a_j| - |b_i - b_j| | < tol * voxel``. On the (at most ``max_matches``, smallest descriptor distance)
matches it returns the greedy clique of this compatibility graph, taken in the order of the leading eigenvector
of the soft compatibility matrix ``W_ij = max(0, 1 - (delta_ij / (tol v))^2)``, and that matrix's leading
eigenvalue (power iteration). Neither needs a pose. The clique tracks the number of correct matches
(docs/method.md §14.4), which ``|C|`` does not on object scans.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

__all__ = [
    "Matches",
    "mutual_nn",
    "DEFAULT_QUANTILES",
    "MATCH_STAT_NAMES",
    "ecdf_thresholds",
    "match_statistics",
    "count_overlap_score",
    "Consistency",
    "geometric_consistency",
]

DEFAULT_QUANTILES: tuple[float, ...] = (0.10, 0.25, 0.50, 0.75)
MATCH_STAT_NAMES: tuple[str, ...] = (
    "match_ratio",  # |C| / min(|F_a|, |F_b|)
    "ecdf_q10",
    "ecdf_q25",
    "ecdf_q50",
    "ecdf_q75",
    "mean_dist",
    "median_dist",
    "std_dist",
)


@dataclass
class Matches:
    """Mutual nearest neighbours: ``desc_a[idx_a[k]]`` and ``desc_b[idx_b[k]]`` match at distance ``dist[k]``.

    ``idx_a``, ``idx_b``: ``(M,)`` int64, ``idx_a`` increasing. ``dist``: ``(M,)`` float32 Euclidean distances.
    """

    idx_a: np.ndarray
    idx_b: np.ndarray
    dist: np.ndarray

    def __len__(self) -> int:
        return len(self.idx_a)


def _as_tensor(x) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x))
    return t.detach().to(device="cpu", dtype=torch.float32)


def mutual_nn(desc_a, desc_b, chunk: int = 128) -> Matches:
    """Mutual nearest neighbours between ``desc_a (Ka, D)`` and ``desc_b (Kb, D)`` (NumPy or torch).

    ``chunk`` rows of ``desc_a`` are scored against all of ``desc_b`` at a time (128 rows x 5000 floats = 2.5 MB
    stays in cache for the two reductions; see ``benchmarks/bench_frontend.py``).
    """
    a, b = _as_tensor(desc_a), _as_tensor(desc_b)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"descriptors must be (Ka, D) and (Kb, D), got {tuple(a.shape)} and {tuple(b.shape)}")
    ka, kb = len(a), len(b)
    if ka == 0 or kb == 0:
        e = np.zeros(0, dtype=np.int64)
        return Matches(e, e.copy(), np.zeros(0, dtype=np.float32))
    na = (a * a).sum(1, keepdim=True)
    nb = (b * b).sum(1, keepdim=True)
    A = torch.cat((a, -0.5 * na, torch.ones_like(na)), 1)
    Bt = torch.cat((b, torch.ones_like(nb), -0.5 * nb), 1).T.contiguous()
    nn_ab = torch.empty(ka, dtype=torch.int64)
    row_best = torch.empty(ka)
    col_best = torch.full((kb,), -float("inf"))
    for s in range(0, ka, chunk):
        S = A[s : s + chunk] @ Bt  # (chunk, Kb) = -|a - b|^2 / 2
        # NumPy's argmax is 4x faster than torch's max(1) here and picks the same (first) index on ties
        nn_ab[s : s + chunk] = torch.from_numpy(S.numpy().argmax(1))
        row_best[s : s + chunk] = S.amax(1)
        torch.maximum(col_best, S.amax(0), out=col_best)  # values only: no index bookkeeping per chunk
    # a is mutual iff its best score is also its partner's column maximum (the same stored float, so exact).
    cand = torch.nonzero(row_best >= col_best[nn_ab]).squeeze(1)
    jb = nn_ab[cand]
    first = torch.full((kb,), ka, dtype=torch.int64).scatter_reduce_(0, jb, cand, reduce="amin")
    # Column ties: the lowest candidate index wins (docs/method.md §2.1 takes the lowest index overall; they differ only
    # when a lower row ties for the column maximum but prefers another column, i.e. on exact float ties).
    ia = cand[first[jb] == cand]
    ib = nn_ab[ia]
    dist = (a[ia] - b[ib]).norm(dim=1)
    return Matches(ia.numpy(), ib.numpy(), dist.numpy())


def ecdf_thresholds(distances: np.ndarray | Sequence[np.ndarray],
                    quantiles: Sequence[float] = DEFAULT_QUANTILES) -> np.ndarray:
    """eCDF thresholds: the ``quantiles`` of matched distances pooled over pairs (one array or a list of them)."""
    if not isinstance(distances, np.ndarray):
        distances = np.concatenate([np.asarray(d, dtype=np.float64).ravel() for d in distances] or [np.zeros(0)])
    d = np.asarray(distances, dtype=np.float64).ravel()
    if d.size == 0:
        raise ValueError("ecdf_thresholds: no matched distances to take quantiles of (every pair has 0 matches)")
    return np.quantile(d, np.asarray(quantiles, dtype=np.float64)).astype(np.float32)


def match_statistics(matches: Matches, n_a: int, n_b: int, thresholds: Sequence[float]) -> np.ndarray:
    """The 8 statistics named by :data:`MATCH_STAT_NAMES`, ``(8,)`` float32; all zero when there is no match.

    Args:
        matches: mutual matches of the pair. n_a, n_b: descriptor counts of the two scans.
        thresholds: 4 eCDF thresholds, e.g. from :func:`ecdf_thresholds`.
    """
    thr = np.asarray(thresholds, dtype=np.float64).ravel()
    if thr.size != len(MATCH_STAT_NAMES) - 4:
        raise ValueError(f"match_statistics needs {len(MATCH_STAT_NAMES) - 4} eCDF thresholds, got {thr.size}")
    out = np.zeros(len(MATCH_STAT_NAMES), dtype=np.float32)
    d = np.asarray(matches.dist, dtype=np.float64)
    if d.size == 0 or min(n_a, n_b) <= 0:
        return out  # the reference divides by zero here (docs/method.md §2.7); zero features = "no evidence of overlap"
    out[0] = d.size / min(n_a, n_b)
    out[1 : 1 + thr.size] = (d[None, :] < thr[:, None]).mean(1)
    out[-3:] = (d.mean(), np.median(d), d.std())  # population std (ddof = 0), as the reference
    return out


def count_overlap_score(n_matches: np.ndarray, consistency: np.ndarray, n_keypoints: np.ndarray) -> np.ndarray:
    r"""Training-free overlap score (the stand-in until the learned OverlapNet is used): ``(N, N)``.

    ``o_uv = sqrt(c_uv * g_uv)``, the geometric mean of the normalised match count
    ``c_uv = |C_uv| / min(|F_u|, |F_v|)`` and the normalised geometric-consistency statistic
    ``g_uv = q_uv / max(q)``, with ``c`` also rescaled by its maximum so both lie in ``[0, 1]``.
    ``|C|/min|F|`` ranks kitchen pairs well but has a chance-match floor on object scans; the consistency
    statistic tracks correct matches on both (docs/method.md §14.2, §14.4), so their product keeps both signals.
    The score is a ranking, not a calibrated overlap. Diagonal = 0.

    Args:
        n_matches: ``(N, N)`` mutual matches per pair (symmetric). consistency: ``(N, N)`` statistic, larger =
            more geometrically consistent matches. n_keypoints: ``(N,)`` keypoints per scan.
    """
    n = np.asarray(n_keypoints, dtype=np.float64)
    c = np.asarray(n_matches, dtype=np.float64) / np.maximum(np.minimum.outer(n, n), 1)
    g = np.asarray(consistency, dtype=np.float64)
    c = c / max(c.max(), 1e-12)
    g = g / max(g.max(), 1e-12)
    o = np.sqrt(np.clip(c, 0, None) * np.clip(g, 0, None))
    np.fill_diagonal(o, 0.0)
    return o


@dataclass
class Consistency:
    """Pose-free consistency of a match set (see the module docstring).

    Attributes:
        clique_size: size of the greedy clique of length-compatible matches.
        spectral: leading eigenvalue of the soft compatibility matrix (about ``clique_size - 1`` for a clean clique).
        clique: ``(clique_size,)`` int64 indices into the pair's :class:`Matches` (usable as a pose hypothesis).
    """

    clique_size: int
    spectral: float
    clique: np.ndarray


def geometric_consistency(kp_a, kp_b, matches: Matches, voxel_size: float, tol: float = 2.0,
                          max_matches: int = 1000, iterations: int = 30) -> Consistency:
    """Greedy clique and spectral score of length-compatible matches.

    Args:
        kp_a: ``(Ka, 3)`` keypoints of scan a. kp_b: ``(Kb, 3)`` of scan b. matches: their mutual matches.
        voxel_size: sets the length tolerance ``tol * voxel_size``.
        max_matches: only the matches with the smallest descriptor distances are used (cost ``O(max_matches^2)``).
        iterations: at most this many power iterations (stops when the eigenvalue changes < 1e-4 relative).
    """
    m = len(matches)
    if m == 0:
        return Consistency(0, 0.0, np.zeros(0, dtype=np.int64))
    sel = np.arange(m)
    if m > max_matches:
        sel = np.sort(np.argpartition(matches.dist, max_matches - 1)[:max_matches])
    pa = _as_tensor(np.asarray(kp_a)[matches.idx_a[sel]])
    pb = _as_tensor(np.asarray(kp_b)[matches.idx_b[sel]])
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)  # 1000 x 1000 work: on 2 shared cores thread barriers cost more than they save
    try:
        delta = (torch.cdist(pa, pa) - torch.cdist(pb, pb)).abs_()
        eps = tol * float(voxel_size)
        W = (1.0 - (delta / eps).square_()).clamp_(min=0.0)  # > 0 exactly where |delta| < eps
        W.fill_diagonal_(0.0)
        u = torch.full((len(sel), 1), 1.0 / np.sqrt(len(sel)))
        lam = 0.0
        for _ in range(iterations):
            w = torch.mm(W, u)  # mm, not mv: torch's mv path is several times slower here
            new = float(w.norm())
            if new <= 0:
                lam = 0.0
                break
            u = w / new
            done = abs(new - lam) <= 1e-4 * new
            lam = new
            if done:
                break
    finally:
        torch.set_num_threads(n_threads)
    u = u.squeeze(1).numpy()
    W = W.numpy()
    if lam <= 0:  # no two matches agree: every match is its own clique
        return Consistency(1, 0.0, sel[:1].astype(np.int64))
    order = np.argsort(-u, kind="stable")
    C = W > 0
    alive = np.ones(len(sel), dtype=bool)
    clique = []
    for i in order:
        if alive[i]:
            clique.append(i)
            alive &= C[i]
    return Consistency(len(clique), float(lam), sel[np.asarray(clique, dtype=np.int64)])
