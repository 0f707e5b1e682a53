r"""Joint multiview fine registration: all poses optimised together on a robust point-to-plane objective over every
overlapping pair, coarse to fine (docs/method.md §15).

At each resolution ``s`` of :func:`~mdgd_pyg.fine.clouds.fine_scales` and each iteration:

1. **pairs**: every two placed scans of one group whose world bounding boxes meet (grown by the correspondence
   distance ``d = distance * s``), not only the pose graph's edges;
2. **association**: a fixed, spatially even sample of each scan's points (about ``samples`` per scan at the coarse
   levels, ``samples_fine`` at the finest: one random point per cell of a coarser grid) is mapped by the current
   ``T_ab = P_a^{-1} P_b`` into the other scan and matched to its nearest point within ``d`` (both directions);
   a pair with fewer than ``min_corr`` correspondences is left out;
3. **one Levenberg-Marquardt step** on

   .. math:: E(\{P_k\}) = \sum_{(a,b)} \sum_c \rho\big(n_a^\top (P_a^{-1} P_b q_c - p_c)\big), \qquad
             \rho(r) = \frac{c^2}{2} \frac{r^2}{c^2 + r^2}

   (Geman-McClure, ``c = kernel * s``), linearised in left perturbations ``P_k <- Exp(xi_k) P_k`` about the scene
   centre, by iteratively reweighted Gauss-Newton with Marquardt damping. The gauge: each group's root (the scan
   whose pose the synchroniser fixed) is held. A step that raises ``E`` (same correspondences) is rejected and
   the damping raised; the level ends when the largest step is below ``tol * s``;
4. **Anderson acceleration** of the alternation (associate, step), as in Pavlov et al., "AA-ICP" (2018), and
   Zhang et al., "Fast and Robust Iterative Closest Point" (2021): the next poses are the combination of the last
   ``m`` iterates that best cancels their steps, in the chart ``xi_k`` of each pose about the level's start
   (``P_k = Exp(xi_k) P_k^0``). It is kept only if the mean robust cost per correspondence at its own fresh
   correspondences is no higher than at the previous iterate's; otherwise the plain iterate is taken and the
   history cleared. Associate-and-step converges linearly, slowly where scans slide along each other
   (docs/method.md §15.2).

Safeguards: a scan with no correspondence at a resolution keeps its pose there; a scan whose normal equations
are degenerate along some directions (a plane: in-plane translations and the rotation about its normal; a line)
has those directions held (a stiff prior on the step's components along the weak eigenvectors of its 6x6 block,
rotations measured about the scan's centre and scaled by its points' RMS distance from it); and the stage as a
whole is undone if the finest-level objective at the result is higher than at the global poses.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mdgd_pyg.fine.clouds import ScanPyramid
from mdgd_pyg.fine.result import FinePair, FineResult
from mdgd_pyg.geometry import column_bounds, geodesic_angle, so3_exp, so3_log, voxel_keys

__all__ = ["JointSettings", "joint_refine"]


@dataclass(frozen=True)
class JointSettings:
    """Knobs of :func:`joint_refine` (lengths in voxels of the current level).

    distance: correspondence distance. kernel: the Geman-McClure scale. samples, samples_fine: points per scan
    matched into each overlapping scan at the coarse levels and at the finest (the result's accuracy is set
    there: on a generated object 500 random points per scan left 0.047 deg median pair error, 1000 or 2000 even
    ones 0.027 and 0.026). iterations, iterations_fine: at most, per coarse level and at the finest (on the
    generated handheld room without acceleration, 12 at the finest left the median pair error 1.07 / 1.06 times the
    GT-ICP floor in rotation / translation, 40 reached 1.04 / 0.99 in twice the time; with Anderson acceleration,
    8 reach 1.08 / 1.01 in two thirds of the time of 12 plain ones; the coarse levels stop earlier on their looser
    tolerance). inner_steps: Gauss-Newton steps per association (3 with 12 plain finest iterations: 1.01 / 1.05
    on the handheld room of 2026-12-18, 0.3 s more on the kitchen). min_corr: correspondences for a pair to count.
    min_fraction: also at least this fraction of the sample of the scan matched (0: off). On the turntable, where
    every two views' boxes meet, 0.1 cut the stage from 61 s to 41 s and lowered its errors (0.42 / 0.39 -> 0.39 /
    0.37 of the floor); on the handheld room it raised the translation ratio from 1.09 to 1.12 (weak pairs there
    hold the drift), so it is off by default.
    max_partners: a pair counts only if it is among the ``max_partners`` best-matched pairs (most correspondences)
    of one of its scans (0: every pair). This bounds the stage's pairs by ``N * max_partners``, so its cost grows
    with the scans and not with how many of them share a place (every view of a turntable, many scans of a room).
    tol, tol_coarse: the finest / the coarser levels' convergence threshold on the largest step (rotation times
    scan radius, or translation): a coarse level only has to bring the next one into its basin.
    degenerate: a direction of a scan's normal equations whose eigenvalue is below this fraction of the largest
    is held. report_points: points per scan whose residual the result keeps (for the report's colouring).
    anderson: Anderson acceleration's history (iterates combined; 0: off). On the kitchen fragments it reached
    in 5 finest iterations the cost that plain iterations reach in 11 (docs/method.md §15.2).
    check_samples: points per scan of the independent sample that judges the result at the end (the undo test
    and the per-pair overlaps and residuals of the report; docs/method.md §15.3).
    normal_neighbours: the nearest neighbours whose PCA gives a matched point's normal (at the level's
    resolution). On the generated handheld room (Kinect-like depth noise) 10 left the median pair error 1.09 / 0.98
    of the GT-ICP floor and 20 left 1.01 / 0.91 (at 1.5 spacings as the finest level: 1.06 / 1.10 and 1.00 / 0.93);
    the kitchen, the bunny and the turntable moved by at most 0.03 of the floor (docs/method.md §15.1).
    """

    distance: float = 2.0
    kernel: float = 1.0
    samples: int = 500
    samples_fine: int = 1000
    iterations: int = 6
    iterations_fine: int = 8
    inner_steps: int = 1
    min_corr: int = 30
    min_fraction: float = 0.0
    max_partners: int = 20
    tol: float = 0.02
    tol_coarse: float = 0.1
    degenerate: float = 1e-2
    report_points: int = 1000
    seed: int = 0
    anderson: int = 5
    check_samples: int = 500
    normal_neighbours: int = 20


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """``(K, 6)`` ``(omega, v)`` to ``(K, 4, 4)``: ``[[Exp(omega), v], [0, 1]]`` (a first-order left update)."""
    out = np.tile(np.eye(4), (len(xi), 1, 1))
    out[:, :3, :3] = so3_exp(np.ascontiguousarray(xi[:, :3], dtype=np.float64))
    out[:, :3, 3] = xi[:, 3:]
    return out


def _chart(P: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``(K, 6)`` coordinates ``(omega, v)`` of poses ``P (K, 4, 4)`` about ``ref (K, 4, 4)``: the inverse of
    :func:`_unchart`."""
    w = so3_log(np.ascontiguousarray(P[:, :3, :3] @ ref[:, :3, :3].transpose(0, 2, 1)))
    v = P[:, :3, 3] - np.einsum("kij,kj->ki", so3_exp(np.ascontiguousarray(w)), ref[:, :3, 3])
    return np.concatenate((w, v), 1)


def _unchart(u: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The poses ``Exp(u_k) ref_k`` (:func:`_exp_se3`) of coordinates ``u (K, 6)``."""
    return _exp_se3(u) @ ref


class _Anderson:
    """Anderson acceleration (type II) of a fixed-point iteration ``x <- G(x)`` on pose coordinates: from the last
    ``m + 1`` pairs ``(g_i = G(x_i), f_i = g_i - x_i)``, the next point is ``g_k - dG gamma`` with ``gamma`` the
    least-squares solution of ``dF gamma = f_k`` (``dG``, ``dF``: differences of consecutive ``g``, ``f``)."""

    def __init__(self, m: int):
        self.m, self.g, self.f = m, [], []

    def reset(self) -> None:
        self.g, self.f = [], []

    def step(self, x: np.ndarray, g: np.ndarray) -> np.ndarray | None:
        """Record ``G(x) = g``; the extrapolated point, or ``None`` while the history holds a single pair."""
        self.g = (self.g + [g.ravel()])[-(self.m + 1):]
        self.f = (self.f + [g.ravel() - x.ravel()])[-(self.m + 1):]
        if len(self.g) < 2:
            return None
        dG = np.diff(np.stack(self.g, 1), axis=1)
        dF = np.diff(np.stack(self.f, 1), axis=1)
        gamma = np.linalg.lstsq(dF, self.f[-1], rcond=None)[0]
        return (self.g[-1] - dG @ gamma).reshape(g.shape)


def _rho(r: np.ndarray, c: float) -> np.ndarray:
    r2 = r * r
    return 0.5 * c * c * r2 / (c * c + r2)


def _weight(r: np.ndarray, c: float) -> np.ndarray:
    return (c * c / (c * c + r * r)) ** 2


@dataclass
class _Corr:
    """Correspondences of scan ``b``'s points ``q`` (its frame) to scan ``a``'s points ``p`` / normals ``n``."""

    a: int
    b: int
    p: np.ndarray
    n: np.ndarray
    q: np.ndarray


def _even_sample(points: np.ndarray, n: int, cell: float, offset: float, rng) -> np.ndarray:
    """About ``n`` of ``points (K, 3)``: one random point per occupied cell of a grid of ``cell`` (shifted by
    ``offset`` cells), so the sample covers the scan evenly (less variance than ``n`` uniform draws).

    The cells are filled from ``CANDIDATES * n`` random draws rather than all ``K`` points (a cell holding ``K / n``
    points is then missed with probability about ``exp(-CANDIDATES)``): 5x cheaper on a 90 k-point level."""
    if len(points) <= n:
        return points
    m = len(points) if len(points) <= CANDIDATES * n else CANDIDATES * n
    perm = rng.permutation(len(points)) if m == len(points) else rng.integers(0, len(points), m)
    _, first = np.unique(voxel_keys(np.floor(points[perm] / cell + offset).astype(np.int64)), return_index=True)
    return points[np.unique(perm[first])]


CANDIDATES = 16  # random draws per wanted sample point in _even_sample


class _Level:
    """One resolution: KD-trees of every scan's points and each scan's fixed query sample."""

    def __init__(self, pyramids: Sequence[ScanPyramid], level: int, active: np.ndarray, samples: int, seed: int,
                 neighbours: int, cache: dict | None = None, offset: float = 0.0, pool=None):
        from scipy.spatial import cKDTree

        from mdgd_pyg.metrics import LazyNormals

        self.pts = [p.points[level].astype(np.float64) for p in pyramids]
        cache = {} if cache is None else cache  # scan -> (tree, normals), shared with metrics.crispness
        todo = [int(i) for i in np.flatnonzero(active) if i not in cache]

        def build(i: int):  # releases the GIL: the trees are built on the solver's threads (``pool``)
            return cKDTree(self.pts[i], balanced_tree=False, compact_nodes=False)

        for i, tree in zip(todo, pool.map(build, todo) if pool is not None else map(build, todo), strict=True):
            nrm = pyramids[i].normals[level]
            cache[i] = (tree, LazyNormals(tree, self.pts[i], neighbours) if nrm is None else nrm.astype(np.float64))
        self.trees = {i: cache[i][0] for i in np.flatnonzero(active)}
        self.nrm = {i: cache[i][1] for i in np.flatnonzero(active)}
        rng = np.random.default_rng(seed + level)
        cell = [pyramids[i].scales[level] * np.sqrt(max(len(p), 1) / samples) for i, p in enumerate(self.pts)]
        self.sample = [_even_sample(p, samples, c, offset, rng) for p, c in zip(self.pts, cell, strict=True)]
        bounds = [column_bounds(p) if len(p) else (np.zeros(3), np.zeros(3)) for p in self.pts]
        self.lo = np.array([b[0] for b in bounds])
        self.hi = np.array([b[1] for b in bounds])

    def world_boxes(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        corners = np.stack([np.where(np.array(m)[None, :], self.hi, self.lo) for m in np.ndindex(2, 2, 2)], 1)
        w = np.einsum("nij,nkj->nki", P[:, :3, :3], corners) + P[:, None, :3, 3]
        return w.min(1), w.max(1)

    def pairs(self, P: np.ndarray, group: np.ndarray, active: np.ndarray, d: float) -> list[tuple[int, int]]:
        lo, hi = self.world_boxes(P)
        idx = np.flatnonzero(active)
        lo, hi, grp = lo[idx], hi[idx], np.asarray(group)[idx]
        meet = (lo[:, None] <= hi[None] + d).all(2) & (lo[None] <= hi[:, None] + d).all(2)  # boxes within d
        x, y = np.nonzero(np.triu(meet & (grp[:, None] == grp[None]), 1))
        return [(int(idx[a]), int(idx[b])) for a, b in zip(x, y, strict=True)]

    def associate(self, a: int, b: int, P: np.ndarray, d: float) -> _Corr:
        """Scan ``b``'s sample matched into scan ``a`` within ``d`` at the poses ``P``."""
        T = np.linalg.solve(P[a], P[b])
        q = self.sample[b]
        dist, k = self.trees[a].query(q @ T[:3, :3].T + T[:3, 3], k=1, distance_upper_bound=d)
        hit = np.isfinite(dist)
        return _Corr(a, b, self.pts[a][k[hit]], self.nrm[a][k[hit]], q[hit])


def _strongest(pairs: Sequence[tuple[int, int]], counts: Sequence[int], per_scan: int) -> list[bool]:
    """Which of ``pairs`` are among the ``per_scan`` highest ``counts`` of one of their two scans (ties: the
    earlier pair); all of them when ``per_scan`` is 0."""
    keep = [per_scan <= 0] * len(pairs)
    if per_scan <= 0:
        return keep
    mine: dict[int, list[int]] = {}
    for k, (a, b) in enumerate(pairs):
        mine.setdefault(a, []).append(k)
        mine.setdefault(b, []).append(k)
    for ks in mine.values():
        for k in sorted(ks, key=lambda k: -counts[k])[:per_scan]:
            keep[k] = True
    return keep


@dataclass
class _Hessian:
    """The block-sparse Gauss-Newton matrix: ``diag (n, 6, 6)`` and the pair blocks ``off[(a, b)] (6, 6)``,
    ``a != b`` (the ``(b, a)`` block is its transpose). A pair block exists only for overlapping scans, so memory
    and the solve grow with the pairs, not with ``n^2``."""

    diag: np.ndarray
    off: dict


class _Stack:
    """One association's correspondences as one set of arrays: block ``j`` (columns ``bounds[j]:bounds[j + 1]``)
    holds ``corrs[j]``, scan ``b[j]``'s sample points ``q`` matched to scan ``a[j]``'s points ``p``, normals ``n``,
    each stored as ``(3, M)`` (one contiguous row per coordinate). Residuals and normal equations then cost a few
    array operations over all correspondences and two or three per block, where a loop over the pairs cost a
    dozen per pair (docs/method.md §15.2)."""

    def __init__(self, corrs: Sequence[_Corr]):
        self.a = np.array([cr.a for cr in corrs], dtype=np.int64)
        self.b = np.array([cr.b for cr in corrs], dtype=np.int64)
        self.bounds = np.concatenate(([0], np.cumsum([len(cr.q) for cr in corrs], dtype=np.int64)))
        self.p, self.n, self.q = (
            np.ascontiguousarray(np.concatenate([getattr(cr, f) for cr in corrs]).T) if corrs else np.zeros((3, 0))
            for f in "pnq")

    def __len__(self) -> int:
        return int(self.bounds[-1])

    def in_a(self, P: np.ndarray, normals: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """``(y, m)``, ``(3, M)``: each ``q`` mapped into scan ``a``'s frame (``y = T_ab q``, ``T_ab = P_a^-1 P_b``)
        and, with ``normals``, each normal turned into scan ``b``'s frame (``m = R_ab^T n``)."""
        T = np.linalg.solve(P[self.a], P[self.b])
        y = np.empty_like(self.q)
        m = np.empty_like(self.n) if normals else None
        for j in range(len(self.a)):
            s, e = self.bounds[j], self.bounds[j + 1]
            np.matmul(T[j, :3, :3], self.q[:, s:e], out=y[:, s:e])
            y[:, s:e] += T[j, :3, 3:]
            if normals:
                np.matmul(T[j, :3, :3].T, self.n[:, s:e], out=m[:, s:e])
        return y, m

    def residual(self, P: np.ndarray) -> np.ndarray:
        """``(M,)`` point-to-plane residuals ``n . (T_ab q - p)`` (the same as ``(R_a n) . (P_b q - P_a p)``)."""
        y, _ = self.in_a(P, normals=False)
        y -= self.p
        return _dot3(self.n, y)


def _dot3(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Column-wise dot products of ``(3, M)`` arrays."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _cross3(u: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """Column-wise ``u x v`` of ``(3, M)`` arrays, written to ``out (3, M)``."""
    np.subtract(u[1] * v[2], u[2] * v[1], out=out[0])
    np.subtract(u[2] * v[0], u[0] * v[2], out=out[1])
    np.subtract(u[0] * v[1], u[1] * v[0], out=out[2])


def _to_world(P: np.ndarray) -> np.ndarray:
    """``(N, 6, 6)`` maps ``A_k`` from a left (world) perturbation ``xi = (omega, v)`` of ``P_k``
    (``P_k <- [[Exp(omega), v], [0, 1]] P_k``) to the right (scan-frame) one ``eta`` with the same first-order
    effect (``P_k <- P_k [[Exp(eta_omega), eta_v], [0, 1]]``): ``eta_omega = R^T omega``,
    ``eta_v = R^T (v - t x omega)``."""
    R, t = P[:, :3, :3], P[:, :3, 3]
    Rt = R.transpose(0, 2, 1)
    tx = np.zeros((len(P), 3, 3))
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    tx[:, 1, 0], tx[:, 2, 0], tx[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    A = np.zeros((len(P), 6, 6))
    A[:, :3, :3] = A[:, 3:, 3:] = Rt
    A[:, 3:, :3] = -Rt @ tx
    return A


def _normal_equations(st: _Stack, P: np.ndarray, n: int, c: float):
    """``H`` (:class:`_Hessian` of ``6n x 6n``), ``g (n, 6)`` and the robust cost at ``P`` (left perturbations
    about the world origin) of the stacked correspondences ``st``.

    Each correspondence is linearised in scan ``a``'s frame, in right perturbations ``eta`` of both scans: with
    ``y = T_ab q``, ``m = R_ab^T n`` and ``r = n . (y - p)``, ``dr/d eta_a = (n x y, -n)`` and
    ``dr/d eta_b = (q x m, m)``. One ``13 x 13`` product per block gives its ``J^T W J`` and ``J^T W r``; those
    are mapped to the world perturbations by :func:`_to_world` (``H_ab = A_a^T H^eta_ab A_b``)."""
    y, m = st.in_a(P)
    X = np.empty((13, len(st)))
    np.subtract(y, st.p, out=X[0:3])
    r = X[12]
    r[:] = _dot3(st.n, X[0:3])
    w = _weight(r, c)
    cost = float(_rho(r, c).sum())
    _cross3(st.n, y, X[0:3])
    np.negative(st.n, out=X[3:6])
    _cross3(st.q, m, X[6:9])
    X[9:12] = m
    G = np.empty((len(st.a), 13, 13))
    for j in range(len(st.a)):
        s, e = st.bounds[j], st.bounds[j + 1]
        Xj = X[:, s:e]
        np.matmul(Xj * w[s:e], Xj.T, out=G[j])
    A = _to_world(P)
    Aa, Ab = A[st.a], A[st.b]
    AaT, AbT = Aa.transpose(0, 2, 1), Ab.transpose(0, 2, 1)
    Haa, Hbb, Hab = AaT @ G[:, :6, :6] @ Aa, AbT @ G[:, 6:12, 6:12] @ Ab, AaT @ G[:, :6, 6:12] @ Ab
    Hd = np.zeros((n, 6, 6))
    np.add.at(Hd, st.a, Haa)
    np.add.at(Hd, st.b, Hbb)
    g = np.zeros((n, 6))
    np.add.at(g, st.a, np.einsum("kji,kj->ki", Aa, G[:, :6, 12]))
    np.add.at(g, st.b, np.einsum("kji,kj->ki", Ab, G[:, 6:12, 12]))
    off: dict = {}
    for j, (a, b) in enumerate(zip(st.a.tolist(), st.b.tolist(), strict=True)):
        if (a, b) in off:
            off[(a, b)] += Hab[j]
        elif (b, a) in off:
            off[(b, a)] += Hab[j].T
        else:
            off[(a, b)] = Hab[j].copy()
    return _Hessian(Hd, off), g, cost


def _lever_arm(pyramid: ScanPyramid) -> float:
    """The RMS distance of a scan's coarsest-level points (voxel centroids, so spread as its surfaces are, not as
    its sensor's density) from their mean; its ``radius`` (half the bounding box's diagonal) when that is zero.

    The degenerate test scales rotations by it. Half the diagonal over-states how far a rotation moves most points
    of a scan whose extent is set by a few far ones: on the outdoor LiDAR half (about 80 m across, most surfaces
    within 20 m) it flagged 25 of 30 scans' tilts as unconstrained on a result within 0.5 deg of the GT
    (docs/method.md §15.3)."""
    p = np.asarray(pyramid.points[0], dtype=np.float64)
    if len(p) == 0:
        return float(pyramid.radius)
    rms = float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))
    return rms if rms > 0 else float(pyramid.radius)


def _degenerate_prior(Hkk: np.ndarray, centre: np.ndarray, radius: float, ratio: float):
    """The weak directions of one scan's 6x6 block: ``(prior (6, 6) to add, [(kind, world axis), ...])``.

    The block is re-expressed with rotations about the scan's ``centre`` and scaled by ``radius``, the RMS distance
    of its points from that centre (:func:`_lever_arm`; so a rotation and a translation that move the scan's points
    equally, in RMS, weigh the same), then eigen-decomposed."""
    A = np.eye(6)  # xi_origin = A xi_centre: v_origin = v_centre + centre x omega
    m = centre
    A[3:, :3] = np.array([[0, -m[2], m[1]], [m[2], 0, -m[0]], [-m[1], m[0], 0]])
    S = np.diag([1 / radius] * 3 + [1.0] * 3)
    Ht = S @ A.T @ Hkk @ A @ S
    lam, V = np.linalg.eigh(Ht)
    if lam[-1] <= 0:
        return None, []
    weak = lam < ratio * lam[-1]
    if not weak.any():
        return None, []
    U = np.linalg.solve((A @ S).T, V[:, weak])  # prior rows u with u . xi_origin = v_tilde . xi_tilde
    prior = 1e3 * lam[-1] * U @ U.T
    axes = []
    for v in V[:, weak].T:
        rot, tr = np.linalg.norm(v[:3]), np.linalg.norm(v[3:])
        kind, ax = ("rotation about", v[:3] / rot) if rot >= tr else ("translation along", v[3:] / tr)
        axes.append((kind, ax))
    return prior, axes


DENSE_SOLVE_NODES = 250  # a connected group of free scans up to this size is solved densely (6 x 250 = 1500 rows)


def _solve_system(A, b: np.ndarray) -> np.ndarray:
    """``A x = b`` for a dense array or a sparse matrix ``A``; least squares where ``A`` is singular."""
    if isinstance(A, np.ndarray):
        try:
            return np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(A, b, rcond=None)[0]
    from scipy.sparse.linalg import spsolve

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SuperLU's MatrixRankWarning: handled below
        try:
            x = spsolve(A.tocsc(), b)
        except RuntimeError:  # exactly singular
            x = np.full(len(b), np.nan)
    return x if np.all(np.isfinite(x)) else np.linalg.lstsq(A.toarray(), b, rcond=None)[0]


def _solve(H: _Hessian, g: np.ndarray, free: np.ndarray, lam: float) -> np.ndarray:
    """The damped Gauss-Newton step ``(n, 6)`` of the ``free`` nodes (zero for the others).

    The free scans fall into groups that share no pair block (the rooms of a floor, the separately registered
    groups); each is its own system: dense up to ``DENSE_SOLVE_NODES`` scans, sparse (SuperLU) above. So a floor of
    many rooms costs what its rooms cost, not ``(6 n)^3``."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    idx = np.flatnonzero(free)
    step = np.zeros_like(g)
    if len(idx) == 0:
        return step
    pos = np.full(len(free), -1)
    pos[idx] = np.arange(len(idx))
    keys = [k for k in H.off if pos[k[0]] >= 0 and pos[k[1]] >= 0]
    ea = np.array([pos[a] for a, _ in keys], dtype=np.int64)
    eb = np.array([pos[b] for _, b in keys], dtype=np.int64)
    off = np.array([H.off[k] for k in keys]).reshape(-1, 6, 6)
    # every block once per direction: (row node, column node, 6 x 6) in the free nodes' numbering
    bi = np.concatenate((np.arange(len(idx)), ea, eb))
    bj = np.concatenate((np.arange(len(idx)), eb, ea))
    bv = np.concatenate((H.diag[idx], off, off.transpose(0, 2, 1)))
    ncomp, label = connected_components(sp.coo_matrix((np.ones(len(ea)), (ea, eb)), shape=(len(idx),) * 2),
                                        directed=False)
    order = np.argsort(label[bi], kind="stable")
    starts = np.searchsorted(label[bi][order], np.arange(ncomp + 1))
    for c in range(ncomp):
        nodes = np.flatnonzero(label == c)  # free-node numbering
        local = np.full(len(idx), -1)
        local[nodes] = np.arange(len(nodes))
        sel = order[starts[c]:starts[c + 1]]
        li, lj, vals, k = local[bi[sel]], local[bj[sel]], bv[sel], len(nodes)
        if k <= DENSE_SOLVE_NODES:
            A4 = np.zeros((k, k, 6, 6))
            A4[li, lj] = vals
            A = A4.transpose(0, 2, 1, 3).reshape(6 * k, 6 * k)
            d = np.diag(A).copy()
            A[np.diag_indices(6 * k)] += lam * np.maximum(d, 1e-12 * max(d.max(), 1e-300))
        else:
            r6, c6 = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
            rows = (6 * li[:, None] + r6.ravel()).ravel()
            cols = (6 * lj[:, None] + c6.ravel()).ravel()
            A = sp.csc_matrix((vals.reshape(-1), (rows, cols)), shape=(6 * k, 6 * k))
            d = A.diagonal()
            A = A + sp.diags(lam * np.maximum(d, 1e-12 * max(d.max(), 1e-300)), format="csc")
        step[idx[nodes]] = -_solve_system(A, g[idx[nodes]].reshape(-1)).reshape(-1, 6)
    return step


def _cost(corrs: _Stack | Sequence[_Corr], P: np.ndarray, c: float) -> float:
    st = corrs if isinstance(corrs, _Stack) else _Stack(corrs)
    return float(_rho(st.residual(P), c).sum())


def _median_abs(corrs: Sequence[_Corr], P: np.ndarray) -> float:
    st = _Stack(corrs)
    return float(np.median(np.abs(st.residual(P)))) if len(st) else float("nan")


def _fmt_axis(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:+.2f}" for x in v) + ")"


@dataclass
class _Run:
    """What the steps of one :func:`joint_refine` call share: the scans' pyramids and settings, ``(N,)`` arrays of
    each scan's group, placed / fixed (gauge root) flags and radius, the association threads' pool, and what the
    levels record: ``touched (N,)`` (moved at some level), ``weak`` (scan -> its held directions) and the counts
    of accepted and rejected steps."""

    pyramids: Sequence[ScanPyramid]
    cfg: JointSettings
    group: np.ndarray
    placed: np.ndarray
    fixed: np.ndarray
    radius: np.ndarray
    touched: np.ndarray
    weak: dict
    pool: object = None
    lever: np.ndarray | None = None  # (N,) each scan's _lever_arm, for the degenerate test
    accepted: int = 0
    rejected: int = 0

    @property
    def n(self) -> int:
        return len(self.pyramids)


def _associate_all(lv: _Level, todo: Sequence[tuple[int, int]], P: np.ndarray, d: float, pool) -> list[_Corr]:
    """``2 len(todo)`` correspondence sets at the poses ``P (N, 4, 4)``: for each pair ``(a, b)``, ``b``'s sample
    in ``a``, then ``a``'s in ``b`` (on ``pool``'s threads when given; the same result either way)."""
    jobs = [(x, y) for a, b in todo for x, y in ((a, b), (b, a))]

    def run(xy):
        return lv.associate(xy[0], xy[1], P, d)

    return list(pool.map(run, jobs)) if pool is not None else [run(xy) for xy in jobs]


def _centre_shift(pyramids: Sequence[ScanPyramid], poses: np.ndarray, placed: np.ndarray):
    """``(means, shift)``: each scan's centre ``(3,)`` in its frame (finest level), and the ``(4, 4)`` translation
    that puts the placed scans' world centre at the origin (rotations about a far origin are nearly
    translations)."""
    means = [p.points[-1].mean(0) for p in pyramids]
    centre = np.mean([poses[i, :3, :3] @ means[i] + poses[i, :3, 3] for i in range(len(pyramids))
                      if placed[i]], axis=0)
    shift = np.eye(4)
    shift[:3, 3] = -centre
    return means, shift


def _strongest_pairs(corrs: Sequence[_Corr], max_partners: int) -> list[tuple[int, int]]:
    """The sorted pairs ``(i, j), i < j`` of ``corrs`` whose correspondences (both directions summed) are among
    the ``max_partners`` most of one of their scans (:func:`_strongest`)."""
    count: dict[tuple[int, int], int] = {}
    for cr in corrs:
        key = (min(cr.a, cr.b), max(cr.a, cr.b))
        count[key] = count.get(key, 0) + len(cr.q)
    pairs = sorted(count)
    return [p for p, k in zip(pairs, _strongest(pairs, [count[p] for p in pairs], max_partners), strict=True) if k]


def _correspondences(run: _Run, lv: _Level, P: np.ndarray, d: float, pairs: list | None):
    """``(corrs, pairs)``: the correspondences within ``d`` at the poses ``P (N, 4, 4)`` of the pairs with at least
    ``min_corr`` (and ``min_fraction`` of the sample). ``pairs=None`` (a level's first association): the pairs
    whose boxes meet, then only the strongest (:func:`_strongest_pairs`), which the level keeps."""
    cfg = run.cfg
    todo = lv.pairs(P, run.group, run.placed, d) if pairs is None else pairs
    corrs = [cr for cr in _associate_all(lv, todo, P, d, run.pool)
             if len(cr.q) >= max(cfg.min_corr, cfg.min_fraction * len(lv.sample[cr.b]))]
    if pairs is None and corrs:
        pairs = _strongest_pairs(corrs, cfg.max_partners)
        kept = set(pairs)
        corrs = [cr for cr in corrs if (min(cr.a, cr.b), max(cr.a, cr.b)) in kept]
    return corrs, pairs


def _free_scans(run: _Run, corrs: Sequence[_Corr]) -> np.ndarray:
    """``(N,)`` bool: the placed scans other than the roots that some correspondence of ``corrs`` touches."""
    seen = np.zeros(run.n, dtype=bool)
    for cr in corrs:
        seen[cr.a] = seen[cr.b] = True
    return seen & run.placed & ~run.fixed


def _hold_degenerate(run: _Run, H: _Hessian, P: np.ndarray, free: np.ndarray, centres: Sequence[np.ndarray]) -> None:
    """Add to ``H.diag`` the stiff prior on each free scan's weak directions (:func:`_degenerate_prior`, rotations
    about its centre ``centres[k] (3,)`` placed by ``P (N, 4, 4)``), and record them in ``run.weak``."""
    for k in np.flatnonzero(free):
        centre_k = P[k, :3, :3] @ centres[k] + P[k, :3, 3]
        prior, axes = _degenerate_prior(H.diag[k], centre_k, run.lever[k], run.cfg.degenerate)
        if prior is not None:
            H.diag[k] += prior
            run.weak[k] = axes


def _damped_step(run: _Run, H: _Hessian, g: np.ndarray, cost: float, stack: _Stack, P: np.ndarray,
                 free: np.ndarray, lam: float, c: float):
    """One Levenberg-Marquardt step from ``P (N, 4, 4)``: ``(P_new, lam, step (N, 6))`` for the first damping (from
    ``lam``, times 10 after each of at most 6 tries) whose step lowers the robust ``cost``; ``(P, lam, None)``
    when none does. Counts the accepted and rejected steps in ``run``."""
    for _ in range(6):
        step = _solve(H, g, free, lam)
        P_new = _exp_se3(step.reshape(-1, 6)) @ P
        if _cost(stack, P_new, c) < cost:
            run.accepted += 1
            return P_new, max(lam / 3, 1e-7), step
        run.rejected += 1
        lam *= 10
    return P, lam, None


def _gauss_newton(run: _Run, stack: _Stack, P: np.ndarray, free: np.ndarray, centres: Sequence[np.ndarray],
                  lam: float, c: float, tol: float):
    """Up to ``inner_steps`` damped steps of the ``free`` scans on one association's correspondences ``stack``:
    ``(P (N, 4, 4), lam, done)``; ``done`` when the first step already failed or moved less than ``tol`` (the
    level has converged at fresh correspondences)."""
    for inner in range(run.cfg.inner_steps):
        H, g, cost = _normal_equations(stack, P, run.n, c)
        _hold_degenerate(run, H, P, free, centres)
        P, lam, step = _damped_step(run, H, g, cost, stack, P, free, lam, c)
        if step is None:  # no step lowers the cost at fresh correspondences: the level is done
            return P, lam, inner == 0
        moved = np.maximum(np.linalg.norm(step[:, :3], axis=1) * run.radius, np.linalg.norm(step[:, 3:], axis=1))
        if moved.max() < tol:  # converged at fresh correspondences (else: associate again)
            return P, lam, inner == 0
    return P, lam, False


def _refine_level(run: _Run, P: np.ndarray, level: int, s: float, finest: bool, means: Sequence[np.ndarray],
                  cache: dict) -> np.ndarray:
    """The poses ``(N, 4, 4)`` after one resolution ``s`` from ``P (N, 4, 4)``: rounds of association and
    Gauss-Newton steps, Anderson-accelerated, until converged, stalled or out of iterations."""
    cfg = run.cfg
    centres = means if finest else [p.points[level].mean(0) for p in run.pyramids]  # for the degenerate test
    lv = _Level(run.pyramids, level, run.placed, cfg.samples_fine if finest else cfg.samples, cfg.seed,
                cfg.normal_neighbours, cache if finest else None, pool=run.pool)
    d, c = cfg.distance * s, cfg.kernel * s
    lam = 1e-4
    tol = cfg.tol if finest else cfg.tol_coarse
    pairs = None
    # Anderson acceleration: the level's start poses anchor the chart; ``plain`` is the iterate that the
    # extrapolated ``P`` replaced (taken back if ``P`` fits worse), ``last`` the previous iterate's mean cost.
    ref, accel, plain, last = P.copy(), _Anderson(cfg.anderson), None, np.inf
    for _ in range(cfg.iterations_fine if finest else cfg.iterations):
        corrs, pairs = _correspondences(run, lv, P, d, pairs)
        if not corrs:
            break
        free = _free_scans(run, corrs)
        if not free.any():
            break
        run.touched |= free
        stack = _Stack(corrs)
        if cfg.anderson > 0:
            mean = _cost(stack, P, c) / max(len(stack), 1)
            if plain is not None and mean > last:  # the extrapolation fits worse: back to the plain iterate
                P, plain = plain, None
                accel.reset()
                continue
            last, plain, x = mean, None, _chart(P, ref)
        P, lam, done = _gauss_newton(run, stack, P, free, centres, lam, c, tol * s)
        if done:
            break
        if cfg.anderson > 0:
            ext = accel.step(x, _chart(P, ref))
            if ext is not None:  # only this iteration's free scans move (the roots stay exactly put)
                P, plain = np.where(free[:, None, None], _unchart(ext, ref), P), P
    return P if plain is None else plain  # an extrapolation not yet checked: keep the plain iterate


def _check_corrs(run: _Run, lv: _Level, Q: np.ndarray, d: float) -> dict:
    """The judging sample's correspondences at the poses ``Q (N, 4, 4)``: ``{(a, b): [b in a, a in b]}`` for the
    pairs whose boxes meet, with at least ``2 min_corr`` in all and among the strongest of one of their scans."""
    cfg = run.cfg
    todo = lv.pairs(Q, run.group, run.placed, d)
    got = _associate_all(lv, todo, Q, d, run.pool)
    out = {}
    for k, (a, b) in enumerate(todo):
        both = got[2 * k: 2 * k + 2]
        if sum(len(cr.q) for cr in both) >= 2 * cfg.min_corr:
            out[(a, b)] = both
    keys = list(out)
    keep = _strongest(keys, [sum(len(cr.q) for cr in out[p]) for p in keys], cfg.max_partners)
    return {p: out[p] for p, k in zip(keys, keep, strict=True) if k}


def _undo_if_worse(before: dict, after: dict, P0: np.ndarray, P: np.ndarray, c: float):
    """``(P, after, notes)``: the refined poses ``P (N, 4, 4)`` and their correspondences, or the global ``P0`` and
    theirs (with a note) where the mean robust cost per correspondence is higher at ``P`` than at ``P0``."""
    cost_before = sum(_cost(v, P0, c) for v in before.values())
    cost_after = sum(_cost(v, P, c) for v in after.values())
    # Compare on the same footing: per correspondence, over the pairs found at either poses.
    undone = bool(before) and (cost_after / max(sum(len(cr.q) for v in after.values() for cr in v), 1)
                               > cost_before / max(sum(len(cr.q) for v in before.values() for cr in v), 1))
    if not undone:
        return P, after, []
    return P0.copy(), before, ["fine registration undone: it raised the finest-level point-to-plane cost "
                               f"({cost_before:.4g} -> {cost_after:.4g}); the global poses are kept"]


def _fine_pairs(run: _Run, lv: _Level, before: dict, after: dict, P0: np.ndarray, P: np.ndarray, d: float,
                graph_pairs: set | None) -> list[FinePair]:
    """One :class:`FinePair` per pair of ``after`` (sorted): its overlap, correspondences, and median absolute
    residual at the global ``P0`` and the final ``P`` (``(N, 4, 4)`` each)."""
    pairs = []
    for (a, b), cr in sorted(after.items()):
        m = min(len(lv.sample[a]), len(lv.sample[b]))
        nc = sum(len(x.q) for x in cr)
        bef = before.get((a, b)) or _associate_all(lv, [(a, b)], P0, d, run.pool)
        pairs.append(FinePair(a, b, float(min(1.0, nc / (2 * max(m, 1)))), int(nc), _median_abs(bef, P0),
                              _median_abs(cr, P),
                              bool(graph_pairs and (a, b) in graph_pairs)))
    return pairs


def _moves(poses: np.ndarray, out_poses: np.ndarray, means: Sequence[np.ndarray]):
    """``(moved (N,), moved_deg (N,))``: how far each scan's centre moved and by how many degrees it turned
    between ``poses`` and ``out_poses`` ``(N, 4, 4)``."""
    moved_deg = np.degrees(geodesic_angle(np.asarray(poses, dtype=np.float64)[:, :3, :3], out_poses[:, :3, :3]))
    moved = np.zeros(len(means))
    for k, m in enumerate(means):
        moved[k] = np.linalg.norm((out_poses[k, :3, :3] - poses[k, :3, :3]) @ m + out_poses[k, :3, 3] - poses[k, :3, 3])
    return moved, moved_deg


def _scan_status(run: _Run, pairs: Sequence[FinePair], names: Sequence[str]):
    """``(status, notes)``: one status string per scan (not placed, root, kept or refined; its held degenerate
    directions) and the notes on the kept and degenerate scans."""
    overlapping = np.zeros(run.n, dtype=bool)
    for p in pairs:
        overlapping[p.i] = overlapping[p.j] = True
    status, notes = [], []
    for k in range(run.n):
        if not run.placed[k]:
            status.append("not placed")
        elif run.fixed[k]:
            status.append("root")
        elif not (run.touched[k] and overlapping[k]):
            status.append("kept: no overlap at the fine resolution")
            notes.append(f"{names[k]}: no overlap with another scan at the fine resolution; its global pose is kept")
        else:
            status.append("refined")
        if k in run.weak and run.placed[k] and not run.fixed[k]:
            desc = ", ".join(f"{kind} {_fmt_axis(ax)}" for kind, ax in run.weak[k])
            status[-1] += f"; degenerate: {desc} held"
            notes.append(f"{names[k]}: degenerate geometry (a plane or a line?): {desc} is not constrained by the "
                         "overlaps and was held at the global pose")
    return status, notes


def joint_refine(pyramids: Sequence[ScanPyramid], poses: np.ndarray, scales: Sequence[float], group: np.ndarray,
                 placed: np.ndarray, roots: Sequence[int], names: Sequence[str] | None = None,
                 graph_pairs: set[tuple[int, int]] | None = None,
                 settings: JointSettings | None = None, cache: dict | None = None, threads: int = 1) -> FineResult:
    """Refine the synchronised scan->world ``poses (N, 4, 4)`` of the ``placed`` scans jointly.

    Args:
        pyramids: one :class:`~mdgd_pyg.fine.clouds.ScanPyramid` per scan, at ``scales`` (coarse to fine).
        group: ``(N,)`` connected component of each scan; scans of different groups are never paired.
        placed: ``(N,)`` bool; unplaced scans are left alone.
        roots: the scans held fixed (one per group: the gauge).
        names: scan names for the notes (default ``scan_<k>``).
        graph_pairs: the pose graph's pairs ``(i, j), i < j`` (marks :attr:`FinePair.in_graph`).
        cache: a dict that receives the finest level's KD-trees and normals (for :func:`mdgd_pyg.metrics.crispness`
            on the same clouds).
        threads: associate pairs on this many threads (the KD-tree queries release the GIL; the result does not
            depend on it).

    Returns:
        :class:`~mdgd_pyg.fine.FineResult` (``poses`` are the input ones where the stage was undone).
    """
    cfg = settings or JointSettings()
    cache = {} if cache is None else cache
    n = len(pyramids)
    names = list(names) if names is not None else [f"scan_{k}" for k in range(n)]
    fixed = np.zeros(n, dtype=bool)
    fixed[list(roots)] = True
    run = _Run(pyramids, cfg, np.asarray(group), np.asarray(placed, dtype=bool), fixed,
               np.array([p.radius for p in pyramids]), np.zeros(n, dtype=bool), {},
               lever=np.array([_lever_arm(p) for p in pyramids]))
    if threads > 1:
        from concurrent.futures import ThreadPoolExecutor

        run.pool = ThreadPoolExecutor(threads)
    try:
        # Work about the centre of the placed scans: rotations about a far origin are nearly translations.
        means, shift = _centre_shift(pyramids, poses, run.placed)
        P0 = shift @ np.asarray(poses, dtype=np.float64)
        P = P0.copy()
        for level, s in enumerate(scales):
            P = _refine_level(run, P, level, s, level == len(scales) - 1, means, cache)
        # The finest level's objective at the global and at the refined poses, with fresh correspondences each.
        # An independent sample (another seed, the grid shifted by half a cell) judges the result.
        lv = _Level(pyramids, len(scales) - 1, run.placed, cfg.check_samples, cfg.seed + 1000, cfg.normal_neighbours,
                    cache, offset=0.5, pool=run.pool)
        d, c = cfg.distance * scales[-1], cfg.kernel * scales[-1]
        before, after = _check_corrs(run, lv, P0, d), _check_corrs(run, lv, P, d)
        P, after, notes = _undo_if_worse(before, after, P0, P, c)
        out_poses = np.linalg.solve(shift, P)
        pairs = _fine_pairs(run, lv, before, after, P0, P, d, graph_pairs)
    finally:
        if run.pool is not None:
            run.pool.shutdown()
    moved, moved_deg = _moves(poses, out_poses, means)
    status, scan_notes = _scan_status(run, pairs, names)
    return FineResult(mode="joint", poses=out_poses, moved_deg=moved_deg, moved=moved, status=status, pairs=pairs,
                      scales=tuple(float(s) for s in scales), iterations=run.accepted, rejected=run.rejected,
                      notes=notes + scan_notes)
