r"""Evaluation metrics for multiview registration: 3DMatch registration recall, relative and absolute pose
errors.

All functions take scan->world poses ``P_i`` ``(N, 4, 4)`` (NumPy or torch; computed in float64 NumPy) and
follow the library convention ``T_ij = P_i^{-1} P_j`` (maps scan *j* into scan *i*, the ``gt.log`` reading).

* :func:`registration_recall` -- the standard 3DMatch / 3DLoMatch protocol (Choi et al. 2015; Zeng et al.
  2017), as in the MDGD/SGHR evaluators: the pairs of the scene's ``gt.log`` with ``|i - j| > 1``; success
  when the information-matrix RMSE proxy ``e^T Sigma e / Sigma[0, 0] <= tau^2``. :func:`scene_mean_recall`
  averages per-scene recalls (the published number; not a pooled ratio).
* :func:`relative_errors` + :func:`ecdf_summary` -- ScanNet-style rotation / translation errors of relative
  poses.
* :func:`absolute_errors` -- per-node errors after removing the global SE(3) gauge (:func:`align_gauge`).
* :func:`crispness` -- point-to-plane agreement of overlapping scans in the merged cloud (median / 90th
  percentile), the number a user judges a merged cloud by.
* :func:`rotation_errors_aligned` -- rotation-averaging errors after the field's robust alignment to GT
  (Chatterjee-Govindu's componentwise-median alignment or a geodesic L1 mean; docs/method.md §11.12).

Unreached nodes (non-finite poses, e.g. a fragment in no pair) make every pair they touch a failure and are
left out of gauge alignments.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from mdgd_pyg.errors import FormatError
from mdgd_pyg.geometry import (
    column_bounds,
    geodesic_angle,
    matrix_to_quaternion,
    project_to_so3,
    relative_pose,
    se3_inverse,
    so3_exp,
    so3_log,
)
from mdgd_pyg.io.logs import PairLog

__all__ = [
    "topk_recall",
    "RecallResult",
    "registration_recall",
    "scene_mean_recall",
    "relative_errors",
    "ecdf_summary",
    "align_gauge",
    "absolute_errors",
    "rotation_errors_aligned",
    "Crispness",
    "crispness",
    "local_normals",
    "LazyNormals",
]


def _np_poses(poses, name: str) -> np.ndarray:
    """``(N, 4, 4)`` float64 NumPy copy of a pose stack given as NumPy or torch."""
    if isinstance(poses, torch.Tensor):
        poses = poses.detach().cpu().numpy()
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected poses of shape (N, 4, 4), got {arr.shape}")
    return arr


def _rot_trans_errors(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle between the rotations (degrees) and distance between the translations: ``(P,), (P,)``."""
    re = np.degrees(geodesic_angle(T_gt[:, :3, :3], T_pred[:, :3, :3]))
    te = np.linalg.norm(T_pred[:, :3, 3] - T_gt[:, :3, 3], axis=-1)
    return re, te


# ---------------------------------------------------------------------------------------------------------
# Registration recall
# ---------------------------------------------------------------------------------------------------------
@dataclass
class RecallResult:
    """Registration recall of one scene on one pair list.

    Attributes:
        recall: ``n_success / n_pairs`` (NaN when no pair is evaluated).
        n_pairs: number of evaluated pairs (the denominator: non-consecutive ``gt.log`` pairs).
        n_success: number of successful pairs.
        pairs: ``(P, 2)`` the evaluated ``(i, j)``, in log order.
        success: ``(P,)`` bool, ``rmse2 <= threshold^2``.
        rmse2: ``(P,)`` the squared-RMSE proxy ``e^T Sigma e / Sigma[0, 0]``; inf for unreached nodes, NaN
            (a failure, as in the reference evaluators) for an all-zero information matrix.
        re_deg, te: ``(P,)`` rotation (degrees) / translation (m) error of ``T_pred_ij`` against ``T_gt_ij``.
        re_mean, te_mean: means over all evaluated pairs with finite poses (the MDGD "RE/TE").
        rre_mean, rte_mean: means over successful pairs only (the MDGD "RRE/RTE"; NaN when none succeeds).
    """

    recall: float
    n_pairs: int
    n_success: int
    pairs: np.ndarray
    success: np.ndarray
    rmse2: np.ndarray
    re_deg: np.ndarray
    te: np.ndarray
    re_mean: float
    te_mean: float
    rre_mean: float
    rte_mean: float


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else math.nan


def registration_recall(
    pred_poses,
    gt_log: PairLog,
    gt_info: PairLog,
    threshold: float = 0.2,
    min_gap: int = 2,
    skip_first: bool = False,
) -> RecallResult:
    r"""Registration recall of predicted absolute poses on a 3DMatch-format pair list.

    For each record ``(i, j)`` of ``gt_log`` with ``|i - j| >= min_gap`` (default 2: the standard
    non-consecutive rule), the prediction ``T_ij = P_i^{-1} P_j`` is compared with ``T_gt = gt_log[(i, j)]``:
    ``dT = T_gt^{-1} T_ij``, ``e = [dt_x, dt_y, dt_z, q_x, q_y, q_z]`` with ``dt`` the translation of ``dT``
    and ``q`` the unit quaternion of its rotation with ``q_w >= 0``, and

    .. math:: p = e^\top \Sigma e / \Sigma_{00}

    with ``Sigma = gt_info[(i, j)]`` (6x6, translation block first, as in ``gt.info``). ``p`` approximates the
    squared RMSE of the GT correspondences under ``dT``; the pair succeeds if ``p <= threshold^2``.

    Args:
        pred_poses: ``(N, 4, 4)`` scan->world poses; non-finite poses fail every pair they are in.
        gt_log: the scene's ``gt.log`` (:func:`mdgd_pyg.io.read_gt_log`).
        gt_info: the matching ``gt.info``; every evaluated pair must be in it.
        threshold: RMSE threshold ``tau`` in metres (0.2 for 3DMatch/3DLoMatch, 0.5 for ETH).
        min_gap: smallest ``|i - j|`` evaluated; 2 is the standard protocol, 1 evaluates every pair.
        skip_first: reproduce the reference evaluators' quirk (the GT mask uses index 0 as "absent", so the
            first log record is dropped from numerator and denominator). Off by default (strict protocol).
            It matters only for 3DLoMatch, whose first record is non-consecutive in 7 of the 8 scenes.

    Returns:
        :class:`RecallResult`.

    Raises:
        FormatError: a pair refers to a node outside ``pred_poses``, or ``gt_info`` lacks an evaluated pair.
    """
    P = _np_poses(pred_poses, "pred_poses")
    records = list(gt_log.matrices.items())
    if skip_first:
        records = records[1:]
    records = [(k, T) for k, T in records if abs(k[0] - k[1]) >= min_gap]
    n = len(records)
    pairs = np.array([k for k, _ in records], dtype=np.int64).reshape(n, 2)
    if n and pairs.max() >= len(P):
        bad = tuple(pairs[pairs.max(1) >= len(P)][0])
        raise FormatError(
            f"pair {bad} of the gt.log refers to a node >= {len(P)} = number of predicted poses"
        )
    missing = [k for k, _ in records if k not in gt_info.matrices]
    if missing:
        raise FormatError(
            f"gt.info has no information matrix for pair {missing[0]} ({len(missing)} missing): "
            "pass the gt.info that belongs to this gt.log"
        )
    T_gt = np.stack([T for _, T in records]) if n else np.zeros((0, 4, 4))
    info = np.stack([gt_info.matrices[k] for k, _ in records]) if n else np.zeros((0, 6, 6))

    T_pred = relative_pose(P[pairs[:, 0]], P[pairs[:, 1]])
    finite = np.isfinite(T_pred).all(axis=(1, 2))
    T_pred = np.where(finite[:, None, None], T_pred, np.eye(4))  # placeholder, masked out below
    dT = se3_inverse(T_gt) @ T_pred
    q = matrix_to_quaternion(dT[:, :3, :3])  # (x, y, z, w), w >= 0
    e = np.concatenate((dT[:, :3, 3], q[:, :3]), axis=1)  # (P, 6): [t, q_xyz], the gt.info order
    with np.errstate(invalid="ignore", divide="ignore"):
        # An all-zero gt.info block (3DLoMatch home_md (23, 25)) gives NaN: a failure, as in the reference.
        rmse2 = np.einsum("pi,pij,pj->p", e, info, e) / info[:, 0, 0]
    rmse2 = np.where(finite, rmse2, np.inf)
    success = rmse2 <= threshold**2

    re, te = _rot_trans_errors(T_pred, T_gt)
    re, te = np.where(finite, re, np.nan), np.where(finite, te, np.nan)
    n_success = int(success.sum())
    return RecallResult(
        recall=n_success / n if n else math.nan,
        n_pairs=n,
        n_success=n_success,
        pairs=pairs,
        success=success,
        rmse2=rmse2,
        re_deg=re,
        te=te,
        re_mean=_nanmean(re),
        te_mean=_nanmean(te),
        rre_mean=_nanmean(re[success]),
        rte_mean=_nanmean(te[success]),
    )


def scene_mean_recall(results: Mapping[str, RecallResult]) -> float:
    """Mean over scenes of the per-scene recall (the published 3DMatch RR); pair-less scenes are skipped."""
    vals = [r.recall for r in results.values() if r.n_pairs > 0]
    if not vals:
        raise ValueError("scene_mean_recall: no scene with an evaluated pair")
    return float(np.mean(vals))


# ---------------------------------------------------------------------------------------------------------
# Relative pose errors and their eCDF
# ---------------------------------------------------------------------------------------------------------
def relative_errors(pred_poses, gt_poses, pairs: Sequence[tuple[int, int]] | np.ndarray | None = None):
    """Errors of the relative poses ``T_ij = P_i^{-1} P_j`` of a prediction against the GT.

    Args:
        pred_poses, gt_poses: ``(N, 4, 4)`` scan->world poses.
        pairs: ``(P, 2)`` node pairs; every ``i < j`` when ``None``.

    Returns:
        ``re_deg (P,)``: angle of ``R_gt_ij^T R_pred_ij`` in degrees; ``te (P,)``: ``|t_pred_ij - t_gt_ij|``
        in the units of the poses. Pairs touching a non-finite pose give NaN.
    """
    Pp, Pg = _np_poses(pred_poses, "pred_poses"), _np_poses(gt_poses, "gt_poses")
    if Pp.shape != Pg.shape:
        raise ValueError(f"pred_poses {Pp.shape} and gt_poses {Pg.shape} differ in shape")
    if pairs is None:
        ii, jj = np.triu_indices(len(Pp), k=1)
    else:
        pr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        ii, jj = pr[:, 0], pr[:, 1]
    T_pred = relative_pose(Pp[ii], Pp[jj])
    T_gt = relative_pose(Pg[ii], Pg[jj])
    with np.errstate(invalid="ignore"):
        re, te = _rot_trans_errors(T_pred, T_gt)
    bad = ~(np.isfinite(T_pred).all(axis=(1, 2)) & np.isfinite(T_gt).all(axis=(1, 2)))
    re[bad], te[bad] = np.nan, np.nan
    return re, te


def ecdf_summary(
    re_deg,
    te,
    rot_thresholds: Sequence[float] = (3, 5, 10, 30, 45),
    trans_thresholds: Sequence[float] = (0.05, 0.1, 0.25, 0.5, 0.75),
    strict: bool = False,
) -> dict[str, float]:
    """Mean, median and empirical CDF of rotation / translation errors (ScanNet protocol, one scene).

    ``frac <= threshold`` by default (the MDGD evaluator); ``strict=True`` uses ``<`` (the SGHR evaluator).
    NaN errors (unreached nodes) count as failures in the fractions and are left out of the mean and median.

    Returns:
        ``{"re_mean", "re_median", "te_mean", "te_median", "re@<thr>" ..., "te@<thr>" ...}``, e.g.
        ``"re@3"`` is the fraction of pairs with ``re_deg <= 3`` and ``"te@0.05"`` that with ``te <= 0.05``.
    """
    re = np.asarray(re_deg, dtype=np.float64).ravel()
    te = np.asarray(te, dtype=np.float64).ravel()
    if re.shape != te.shape:
        raise ValueError(f"re_deg {re.shape} and te {te.shape} must have the same length")
    cmp = np.less if strict else np.less_equal
    out: dict[str, float] = {}
    for name, x, thr in (("re", re, rot_thresholds), ("te", te, trans_thresholds)):
        ok = x[np.isfinite(x)]
        out[f"{name}_mean"] = float(ok.mean()) if ok.size else math.nan
        out[f"{name}_median"] = float(np.median(ok)) if ok.size else math.nan
        with np.errstate(invalid="ignore"):
            for t in thr:
                out[f"{name}@{t:g}"] = float(cmp(x, t).mean()) if x.size else math.nan
    return out


# ---------------------------------------------------------------------------------------------------------
# Absolute errors after gauge alignment
# ---------------------------------------------------------------------------------------------------------
def _gauge_lsq(Pp: np.ndarray, Pg: np.ndarray, trans_weight: float) -> np.ndarray:
    """World transform ``G`` minimising ``sum |R_G R_i - R_gt_i|_F^2 + w sum |R_G t_i + t_G - t_gt_i|^2``.

    Both terms are linear in ``R_G`` after centring the translations, so the minimiser is the SO(3)
    projection of ``sum R_gt_i R_i^T + w sum (t_gt_i - mean)(t_i - mean)^T``; ``t_G`` then matches the
    centroids.
    """
    Rp, Rg = Pp[:, :3, :3], Pg[:, :3, :3]
    tp, tg = Pp[:, :3, 3], Pg[:, :3, 3]
    cp, cg = tp.mean(0), tg.mean(0)
    M = np.einsum("nij,nkj->ik", Rg, Rp) + trans_weight * (tg - cg).T @ (tp - cp)
    G = np.eye(4)
    G[:3, :3] = project_to_so3(M)
    G[:3, 3] = cg - G[:3, :3] @ cp
    return G


def align_gauge(
    pred_poses, gt_poses, align: str = "lsq", anchor: int = 0, trans_weight: float = 1.0
) -> np.ndarray:
    """The world transform ``G (4, 4)`` that best maps a prediction onto the GT (``G P_i ~ P_gt_i``).

    * ``"anchor"``: ``G = P_gt_a P_a^{-1}``, so node ``anchor`` is exact (the pose-graph solvers' gauge);
    * ``"lsq"``: the least-squares gauge of all nodes, minimising the chordal rotation distance
      ``sum |R_G R_i - R_gt_i|_F^2`` plus ``trans_weight`` times the camera-centre distance
      ``sum |R_G t_i + t_G - t_gt_i|^2`` (closed form, one SVD; ``trans_weight`` in 1/units^2);
    * ``"none"``: ``G = I`` (the poses share the GT world frame already).

    Nodes with a non-finite predicted or GT pose are left out.
    """
    Pp, Pg = _np_poses(pred_poses, "pred_poses"), _np_poses(gt_poses, "gt_poses")
    if Pp.shape != Pg.shape:
        raise ValueError(f"pred_poses {Pp.shape} and gt_poses {Pg.shape} differ in shape")
    ok = np.isfinite(Pp).all(axis=(1, 2)) & np.isfinite(Pg).all(axis=(1, 2))
    if not ok.any():
        raise ValueError("align_gauge: no node has a finite predicted and GT pose")
    if align == "anchor":
        if not 0 <= anchor < len(Pp) or not ok[anchor]:
            raise ValueError(f"align_gauge: anchor node {anchor} has no finite pose (of {len(Pp)} nodes)")
        return Pg[anchor] @ se3_inverse(Pp[anchor])
    if align == "lsq":
        return _gauge_lsq(Pp[ok], Pg[ok], trans_weight)
    if align == "none":
        return np.eye(4)
    raise ValueError(f"align_gauge: align must be 'anchor', 'lsq' or 'none', got {align!r}")


def absolute_errors(pred_poses, gt_poses, align: str = "anchor", anchor: int = 0, trans_weight: float = 1.0):
    """Per-node rotation / translation errors of scan->world poses after removing the global SE(3) gauge.

    A prediction is only defined up to a world transform ``G`` (``P_i -> G P_i``); the errors are those of
    ``G P_i`` against ``P_gt_i``, with ``G`` from :func:`align_gauge` (``align`` = ``"anchor"``, ``"lsq"`` or
    ``"none"``). Nodes with a non-finite predicted or GT pose get NaN errors.

    Args:
        pred_poses, gt_poses: ``(N, 4, 4)``.

    Returns:
        ``rot_err_deg (N,)``, the angle of ``R_gt_i^T R_G R_i``, and ``trans_err (N,)``,
        ``|R_G t_i + t_G - t_gt_i|``.
    """
    G = align_gauge(pred_poses, gt_poses, align, anchor, trans_weight)
    Pp, Pg = _np_poses(pred_poses, "pred_poses"), _np_poses(gt_poses, "gt_poses")
    ok = np.isfinite(Pp).all(axis=(1, 2)) & np.isfinite(Pg).all(axis=(1, 2))
    rot = np.full(len(Pp), np.nan)
    trans = np.full(len(Pp), np.nan)
    rot[ok], trans[ok] = _rot_trans_errors(G @ Pp[ok], Pg[ok])
    return rot, trans


def topk_recall(score: np.ndarray, gt: np.ndarray, k: int) -> float:
    """Overlap top-k recall (docs/method.md §9.1): mean over scans of ``|topk(score row) ∩ topk(gt row)| / k_eff`` with
    ``k_eff = int(min(k, N/2))``, self excluded, ties to the lower index."""
    n = score.shape[0]
    ke = max(1, int(min(k, n / 2)))
    s, g = np.array(score, dtype=np.float64), np.array(gt, dtype=np.float64)
    np.fill_diagonal(s, -np.inf)
    np.fill_diagonal(g, -np.inf)
    a = np.argsort(-s, axis=1, kind="stable")[:, :ke]
    b = np.argsort(-g, axis=1, kind="stable")[:, :ke]
    return float(np.mean([len(set(a[u]) & set(b[u])) / ke for u in range(n)]))


# ---------------------------------------------------------------------------------------------------------
# Rotation-averaging errors after a robust alignment (docs/method.md §11.12)
# ---------------------------------------------------------------------------------------------------------
def _angles_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.degrees(np.asarray(geodesic_angle(A, B)))


def _align_cg_median(Qp: np.ndarray, Qg: np.ndarray, anchors: int, seed: int, rounds: int = 19) -> np.ndarray:
    """Chatterjee-Govindu's ``CompareRotationGraph`` (median mode) on scan->world rotations: gauge both sets at an
    anchor camera, then up to ``rounds`` times rotate the prediction by the componentwise median of the per-camera
    discrepancies ``log(Q_pred_k Q_gt_k^T)`` (stop below 1e-5 rad); ``anchors`` anchors (seeded), keep the one with
    the smallest median error."""
    rng = np.random.default_rng(seed)
    best = None
    for a in rng.integers(0, len(Qp), size=anchors):
        P = Qp[a].T[None] @ Qp
        G = Qg[a].T[None] @ Qg
        for _ in range(rounds):
            w = np.median(np.asarray(so3_log(P @ G.transpose(0, 2, 1))), axis=0)
            P = np.asarray(so3_exp(-w)) @ P
            if np.linalg.norm(w) <= 1e-5:
                break
        e = _angles_deg(P, G)
        if best is None or np.median(e) < np.median(best):
            best = e
    return best


def _align_l1(Qp: np.ndarray, Qg: np.ndarray, iters: int = 200) -> np.ndarray:
    """The rotation ``S`` minimising ``sum_k angle(S Q_pred_k, Q_gt_k)`` (geodesic L1 / Weiszfeld on
    ``D_k = Q_gt_k Q_pred_k^T``), started at the best of the chordal mean and the 10 median-closest ``D_k``."""
    D = Qg @ Qp.transpose(0, 2, 1)
    cands = [np.asarray(project_to_so3(D.sum(0)))]
    cands += list(D[np.random.default_rng(0).choice(len(D), size=min(10, len(D)), replace=False)])
    S = min(cands, key=lambda C: float(np.asarray(geodesic_angle(np.broadcast_to(C, D.shape), D)).sum()))
    for _ in range(iters):
        v = np.asarray(so3_log(D @ S.T))  # left tangent at S
        r = np.linalg.norm(v, axis=1)
        w = 1.0 / np.maximum(r, 1e-9)
        step = (w[:, None] * v).sum(0) / w.sum()
        S = np.asarray(so3_exp(step)) @ S
        if np.linalg.norm(step) < 1e-12:
            break
    return _angles_deg(S[None] @ Qp, Qg)


def rotation_errors_aligned(pred_rot, gt_rot, align: str = "cg-median", anchors: int = 4, seed: int = 0):
    """Per-camera rotation errors (degrees) of scan->world rotations after a robust global alignment to the GT.

    ``align``: ``"cg-median"`` (Chatterjee-Govindu's ``CompareRotationGraph``, the evaluation of their TPAMI 2018
    tables, of NeuRoRA and of LITS's 1DSfM script: componentwise median of the axis-angle discrepancies from
    ``anchors`` anchor cameras) or ``"l1"`` (the rotation minimising the sum of geodesic errors, Weiszfeld). Cameras
    with a non-finite prediction or GT get NaN and are left out of the alignment.

    Args:
        pred_rot, gt_rot: ``(N, 3, 3)`` (or ``(N, 4, 4)`` poses; their rotation blocks are used).
    """
    Qp = np.asarray(pred_rot.detach().cpu().numpy() if isinstance(pred_rot, torch.Tensor) else pred_rot, np.float64)
    Qg = np.asarray(gt_rot.detach().cpu().numpy() if isinstance(gt_rot, torch.Tensor) else gt_rot, np.float64)
    Qp, Qg = Qp[:, :3, :3], Qg[:, :3, :3]
    ok = np.isfinite(Qp).all(axis=(1, 2)) & np.isfinite(Qg).all(axis=(1, 2))
    out = np.full(len(Qp), np.nan)
    if not ok.any():
        return out
    if align == "cg-median":
        out[ok] = _align_cg_median(Qp[ok], Qg[ok], anchors, seed)
    elif align == "l1":
        out[ok] = _align_l1(Qp[ok], Qg[ok])
    else:
        raise ValueError(f"rotation_errors_aligned: align must be 'cg-median' or 'l1', got {align!r}")
    return out


@dataclass(frozen=True)
class Crispness:
    """How well overlapping scans agree in a merged cloud (:func:`crispness`).

    Attributes:
        median, p90: median and 90th percentile of the point-to-plane distances (scan units) of the points that
            have a point of another scan within ``max_distance``; ``nan`` when no point has one.
        n_points: how many points those are. coverage: their fraction of all points.
        max_distance: the neighbour radius used.
        per_point: one ``(K_i,)`` array per scan: the distance of the nearest point of another scan from each
            point's tangent plane (``nan``: no other scan within ``max_distance``, or not measured), e.g. to colour
            a merged cloud by residual.
        queried: one index array per scan: the points that were measured (all, unless ``max_queries``).
    """

    median: float
    p90: float
    n_points: int
    coverage: float
    max_distance: float
    per_point: list = None
    queried: list = None

    def as_dict(self) -> dict[str, float]:
        return {"median": self.median, "p90": self.p90, "n_points": self.n_points, "coverage": self.coverage,
                "max_distance": self.max_distance}


def local_normals(tree, points: np.ndarray, idx: np.ndarray, k: int = 10) -> np.ndarray:
    """Unit normals ``(len(idx), 3)`` of ``points[idx]`` by PCA of their ``k`` nearest neighbours in ``points``
    (``tree``: a ``scipy.spatial.cKDTree`` of ``points``); signs arbitrary. For when only some points need one."""
    idx = np.asarray(idx, dtype=np.int64)
    if idx.size == 0:
        return np.zeros((0, 3))
    _, nb = tree.query(points[idx], k=min(k, len(points)))
    q = points[nb.reshape(len(idx), -1)]
    q = q - q.mean(1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", q, q))
    return vec[:, :, 0]


class LazyNormals:
    """Normals of one cloud's points ``(K, 3)`` (``tree``: its ``cKDTree``), each estimated by
    :func:`local_normals` from ``k`` neighbours the first time it is asked for: ``normals[idx]``."""

    def __init__(self, tree, points: np.ndarray, k: int = 10):
        self.tree, self.points, self.k = tree, points, k
        self.values = np.zeros((len(points), 3))
        self.done = np.zeros(len(points), dtype=bool)

    def __getitem__(self, idx: np.ndarray) -> np.ndarray:
        todo = np.unique(idx[~self.done[idx]])
        if todo.size:
            self.values[todo] = local_normals(self.tree, self.points, todo, self.k)
            self.done[todo] = True
        return self.values[idx]


def _tree_and_normals(cache: dict, j: int, points: np.ndarray, normals: np.ndarray | None):
    if j not in cache:
        from scipy.spatial import cKDTree

        tree = cKDTree(points)
        cache[j] = (tree, LazyNormals(tree, points) if normals is None else np.asarray(normals, dtype=np.float64))
    return cache[j]


def _world_boxes(points: Sequence[np.ndarray], poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for p, P in zip(points, poses, strict=True):
        w = np.asarray(p, dtype=np.float64) @ P[:3, :3].T + P[:3, 3]
        b = column_bounds(w) if len(w) else (np.full(3, np.inf), np.full(3, -np.inf))
        lo.append(b[0])
        hi.append(b[1])
    return np.array(lo), np.array(hi)


def crispness(points: Sequence[np.ndarray], normals: Sequence[np.ndarray] | None, poses, max_distance: float,
              use: Sequence[bool] | np.ndarray | None = None, max_queries: int | None = None,
              seed: int = 0, cache: dict | None = None) -> Crispness:
    """Point-to-plane agreement of overlapping scans placed by ``poses`` (a wall seen by two scans should be one
    surface): for every point ``x`` of scan ``i``, the distance ``|n_x . (x - y)|`` of the nearest point ``y`` of
    any other scan within ``max_distance`` from ``x``'s tangent plane (``n_x`` scan ``i``'s normal at ``x``: only the
    measured points need a normal).

    Args:
        points, normals: ``N`` arrays ``(K_i, 3)`` in each scan's own frame (evaluate at the data's own spacing:
            the distances cannot resolve less than about the spacing's noise). ``normals=None``: estimated at the
            measured points (:func:`local_normals`).
        cache: a dict to keep each scan's KD-tree and normals in (scan frame) between calls on the same points,
            e.g. the same clouds at several sets of poses.
        poses: ``(N, 4, 4)`` scan->world.
        max_distance: neighbour radius in scan units: pick it larger than the misalignment you want to see (a
            wall doubled 1 cm apart is invisible at a 5 mm radius), e.g. the registration voxel.
        use: ``(N,)`` bool, the scans to include (default all), e.g. the placed ones of one group.
        max_queries: measure at most this many points per scan (a seeded uniform sample; the others get ``nan`` in
            ``per_point``); every point still serves as a neighbour.

    Returns:
        :class:`Crispness`. Cost: one KD-tree per scan (in its own frame, so ``cache`` can keep it) and one query
        per ordered pair of scans whose world bounding boxes (grown by ``max_distance``) intersect.
    """
    P = _np_poses(poses, "poses")
    n = len(points)
    use = np.ones(n, dtype=bool) if use is None else np.asarray(use, dtype=bool)
    pts = [np.asarray(p, dtype=np.float64) for p in points]
    lo, hi = _world_boxes(pts, P)
    rng = np.random.default_rng(seed)
    query = [np.arange(len(p)) if max_queries is None or len(p) <= max_queries
             else np.sort(rng.choice(len(p), max_queries, replace=False)) for p in pts]
    best = [np.full(len(q), np.inf) for q in query]
    plane = [np.full(len(q), np.nan) for q in query]
    cache = {} if cache is None else cache
    for i in np.flatnonzero(use):
        if len(pts[i]) == 0:
            continue
        xi = pts[i][query[i]]
        ni = _tree_and_normals(cache, i, pts[i], None if normals is None else normals[i])[1][query[i]]
        for j in np.flatnonzero(use):
            if i == j or len(pts[j]) == 0:
                continue
            if np.any(lo[i] > hi[j] + max_distance) or np.any(lo[j] > hi[i] + max_distance):
                continue
            tree = _tree_and_normals(cache, j, pts[j], None if normals is None else normals[j])[0]
            T = np.linalg.solve(P[j], P[i])  # scan i into scan j: distances are the same in j's frame
            x = xi @ T[:3, :3].T + T[:3, 3]
            d, k = tree.query(x, k=1, distance_upper_bound=max_distance)
            hit = np.isfinite(d) & (d < best[i])
            if hit.any():
                best[i][hit] = d[hit]
                plane[i][hit] = np.abs(np.einsum("ij,ij->i", x[hit] - pts[j][k[hit]], ni[hit] @ T[:3, :3].T))
    per_point = []
    for i in range(n):
        full = np.full(len(pts[i]), np.nan)
        if use[i]:
            full[query[i]] = plane[i]
        per_point.append(full)
    vals = np.concatenate([p[np.isfinite(p)] for p in per_point]) if n else np.zeros(0)
    total = sum(len(query[i]) for i in np.flatnonzero(use))
    if vals.size == 0:
        return Crispness(float("nan"), float("nan"), 0, 0.0, float(max_distance), per_point, query)
    return Crispness(float(np.median(vals)), float(np.percentile(vals, 90)), int(vals.size),
                     float(vals.size / max(total, 1)), float(max_distance), per_point, query)
