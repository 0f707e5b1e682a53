r"""The built-in methods of :data:`mdgd_pyg.sync.METHODS`: rotation averaging + weighted LS translation, or a
joint SE(3) solver. Each takes a :class:`SyncProblem` (one connected component) and keyword options.

Options shared by the rotation-only methods (translation step, :func:`~mdgd_pyg.sync.translation.translation_ls`):
``robust_translation`` (int, Cauchy IRLS rounds, default 0 = plain weighted LS) and ``translation_scale`` (Cauchy
scale in metres, 0.1). For the IRLS methods (``rotavg``, ``l1-irls``, ``hara``) the translation weight of a
measurement is its prior times ``min(1, (inlier_deg / e)^4)``, ``e`` its final rotation residual: plain LS among
measurements with ``e <= inlier_deg`` (5 deg), steep down-weighting of rotation outliers (whose translations are
usually wrong too; the IRLS weights themselves, ``~e^-1`` or ``e^-1.5``, leave them too much say). Pass
``inlier_deg=float("inf")`` for plain prior-weighted LS. ``hr-irls`` uses SGHR's final weights as they are.
"""

from __future__ import annotations

import numpy as np

from mdgd_pyg.geometry import geodesic_angle
from mdgd_pyg.sync.api import register_method
from mdgd_pyg.sync.hara import hara_rotations
from mdgd_pyg.sync.hr_irls import hr_irls_rotations
from mdgd_pyg.sync.irls import irls_rotations, l1ra, spanning_tree_rotations
from mdgd_pyg.sync.problem import SyncOutput, SyncProblem
from mdgd_pyg.sync.spectral import DENSE_MAX, eig_se3, spectral_rotations
from mdgd_pyg.sync.translation import translation_ls

__all__: list[str] = []


def _with_translation(prob: SyncProblem, R_abs: np.ndarray, wt: np.ndarray, robust_translation: int = 0,
                      translation_scale: float = 0.1) -> np.ndarray:
    t = translation_ls(prob.n, prob.i, prob.j, R_abs, prob.t, wt, prob.root, robust_translation, translation_scale)
    P = np.tile(np.eye(4), (prob.n, 1, 1))
    P[:, :3, :3] = R_abs
    P[:, :3, 3] = t
    return P


def _residual_angle(prob: SyncProblem, R_abs: np.ndarray) -> np.ndarray:
    return geodesic_angle(R_abs[prob.i].transpose(0, 2, 1) @ R_abs[prob.j], prob.R)


def _irls_trans_weight(prob, R_abs, inlier_deg) -> tuple[np.ndarray, np.ndarray]:
    """``(wt * rel, rel)`` with ``rel = min(1, (inlier_deg / e)^4)`` of the final rotation residual ``e``."""
    e = np.degrees(_residual_angle(prob, R_abs))
    rel = np.minimum(1.0, (inlier_deg / np.maximum(e, 1e-12)) ** 4)
    return prob.wt * rel, rel


@register_method("spectral")
def _spectral(prob: SyncProblem, dense_max: int = DENSE_MAX, **topts) -> SyncOutput:
    """Weighted spectral rotations (``edge_weight``) + weighted LS translations."""
    R_abs = spectral_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, dense_max)
    return SyncOutput(_with_translation(prob, R_abs, prob.wt, **topts))


@register_method("eig-se3")
def _eig_se3(prob: SyncProblem, weighted: bool = False, scale: float = 1.0, dense_max: int = DENSE_MAX) -> SyncOutput:
    """EIG-SE(3). ``weighted``: use ``edge_weight`` (default: binary adjacency, as in the SGHR/MDGD tables).
    ``scale``: translations are divided by it inside the eigenproblem (the method is not scale invariant)."""
    T = prob.T
    T[:, :3, 3] /= scale
    w = prob.w if weighted else np.ones(prob.num_edges)
    P = eig_se3(prob.n, prob.i, prob.j, T, w, dense_max=dense_max)
    P[:, :3, 3] *= scale
    return SyncOutput(P)


@register_method("hr-irls")
def _hr_irls(prob: SyncProblem, iters: int = 50, symmetric: bool = True, dense_max: int = DENSE_MAX,
             **topts) -> SyncOutput:
    """SGHR HR-IRLS (``iters`` = K = 50) + LS translations weighted by the final weights times ``wt / w``."""
    R_abs, w = hr_irls_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, iters, symmetric, dense_max)
    # SGHR uses the same final weights for translation; a separate translation prior scales them.
    wt = w * np.divide(prob.wt, prob.w, out=np.ones_like(prob.w), where=prob.w > 0)
    return SyncOutput(_with_translation(prob, R_abs, wt, **topts), weight=w, info={"iterations": iters})


@register_method("rotavg")
def _rotavg(prob: SyncProblem, cost: str = "l1/2", sigma_deg: float = 5.0, l1ra_iters: int = 10, iters: int = 100,
            tol: float = 1e-3, inlier_deg: float = 5.0, **topts) -> SyncOutput:
    """Chatterjee-Govindu: spanning tree -> L1RA (``l1ra_iters``) -> IRLS (``cost``: l1/2, gm, cauchy, huber, l1;
    ``sigma_deg`` for gm/cauchy/huber; <= ``iters``, stop at mean update < ``tol`` rad) -> LS translation."""
    R0 = spanning_tree_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, prob.root)
    R1 = l1ra(prob.n, prob.i, prob.j, prob.R, prob.w, R0, prob.root, iters=l1ra_iters, tol=tol)
    R_abs, _, it = irls_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, R1, prob.root, cost, sigma_deg, iters, tol)
    wt, rel = _irls_trans_weight(prob, R_abs, inlier_deg)
    return SyncOutput(_with_translation(prob, R_abs, wt, **topts), weight=prob.w * rel, info={"iterations": it})


@register_method("l1-irls")
def _l1_irls(prob: SyncProblem, init: str = "tree", iters: int = 100, tol: float = 1e-3, inlier_deg: float = 5.0,
             **topts) -> SyncOutput:
    """IRLS with the L1 cost from a maximum-weight spanning tree (``init="tree"``) or the spectral solution
    (``init="spectral"``), <= ``iters``, tol ``tol`` rad, then LS translation."""
    if init == "tree":
        R0 = spanning_tree_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, prob.root)
    elif init == "spectral":
        R0 = spectral_rotations(prob.n, prob.i, prob.j, prob.R, prob.w)
    else:
        raise ValueError(f"l1-irls init must be 'tree' or 'spectral', not {init!r}")
    R_abs, _, it = irls_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, R0, prob.root, "l1", 5.0, iters, tol)
    wt, rel = _irls_trans_weight(prob, R_abs, inlier_deg)
    return SyncOutput(_with_translation(prob, R_abs, wt, **topts), weight=prob.w * rel, info={"iterations": it})


@register_method("hara")
def _hara(prob: SyncProblem, inlier_deg: float = 5.0, robust_translation: int = 0, translation_scale: float = 0.1,
          **hara_opts) -> SyncOutput:
    """Lee-Civera HARA (options of :func:`~mdgd_pyg.sync.hara.hara_rotations`) + LS translation on the kept
    measurements."""
    R_abs, keep, info = hara_rotations(prob.n, prob.i, prob.j, prob.R, prob.w, root=prob.root, **hara_opts)
    wt, rel = _irls_trans_weight(prob, R_abs, inlier_deg)
    # Filtered measurements keep a floor weight so the translation problem stays connected.
    wt = np.where(keep, wt, 0.0)
    P = _with_translation(prob, R_abs, wt, robust_translation, translation_scale)
    return SyncOutput(P, weight=np.where(keep, prob.w * rel, 0.0), info=info)


@register_method("gtsam")
def _gtsam(prob: SyncProblem, init: str = "auto", **opts) -> SyncOutput:
    """GTSAM Levenberg-Marquardt on Pose3 between-factors; see :func:`~mdgd_pyg.sync.gtsam_backend.gtsam_refine`.
    ``init``: ``"auto"`` (``graph.init_pose`` if present, else ``spectral``), ``"graph"``, or a method name."""
    from mdgd_pyg.sync.gtsam_backend import gtsam_refine

    if init == "auto":
        init = "graph" if prob.init is not None else "spectral"
    if init == "graph":
        if prob.init is None:
            raise ValueError("gtsam init='graph' needs graph.init_pose")
        P0 = prob.init
    else:
        from mdgd_pyg.sync.api import METHODS

        P0 = METHODS[init](prob).poses
    P, info = gtsam_refine(prob.n, prob.i, prob.j, prob.T, P0, prob.root, w=prob.w, info=prob.info, **opts)
    return SyncOutput(P, info=info)
