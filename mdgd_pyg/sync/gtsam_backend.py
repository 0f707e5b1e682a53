r"""Pose-graph optimisation with GTSAM (optional dependency: ``pip install mdgd-pyg[baselines]``).

Each measurement ``T_ij = P_i^{-1} P_j`` becomes ``BetweenFactorPose3(i, j, T_ij)`` (GTSAM's error
``Log(T_ij^{-1} P_i^{-1} P_j)``, tangent order rotation then translation). The noise model is the measurement's
information matrix when given (g2o order x y z rx ry rz, permuted to GTSAM's), else diagonal sigmas
``sigma_rot_deg`` / ``sigma_trans`` scaled by ``1/sqrt(w / mean w)``. A prior pins the root. Losses:
``"none"`` (Gaussian), ``"cauchy"``/``"huber"``/``"gm"`` (``noiseModel.Robust`` with M-estimator scale
``loss_scale`` in whitened units), ``"gnc"`` (graduated non-convexity with truncated least squares,
``GncLMOptimizer``). Levenberg-Marquardt with at most ``max_iter`` iterations.
"""

from __future__ import annotations

import math

import numpy as np

from mdgd_pyg.errors import MdgdError

__all__ = ["gtsam_refine", "LOSSES"]

LOSSES = ("none", "cauchy", "huber", "gm", "gnc")
_PERM = [3, 4, 5, 0, 1, 2]  # g2o (t, r) order -> GTSAM Pose3 tangent (r, t)


def _import_gtsam():
    try:
        import gtsam
    except ImportError as err:
        raise MdgdError("method 'gtsam' needs GTSAM: pip install mdgd-pyg[baselines]") from err
    return gtsam


def gtsam_refine(
    n: int, i: np.ndarray, j: np.ndarray, T: np.ndarray, P0: np.ndarray, root: int = 0, w: np.ndarray | None = None,
    info: np.ndarray | None = None, loss: str = "cauchy", loss_scale: float = 1.0, sigma_rot_deg: float = 2.0,
    sigma_trans: float = 0.05, max_iter: int = 100, rel_tol: float = 1e-8, gnc_threshold: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Refine scan->world poses ``P0 (n, 4, 4)`` on the measurements ``T (E, 4, 4)`` = ``T_ij``.

    Returns ``(poses (n, 4, 4), {"iterations", "error_init", "error"})`` (GTSAM's ``0.5 sum |whitened e|^2``
    including the robust loss).
    """
    gtsam = _import_gtsam()
    if loss not in LOSSES:
        raise ValueError(f"unknown gtsam loss {loss!r}; choose one of {LOSSES}")
    E = i.shape[0]
    w = np.ones(E) if w is None else np.asarray(w, dtype=np.float64)
    wn = w / w.mean() if E and w.mean() > 0 else np.ones(E)
    base_sig = np.array([math.radians(sigma_rot_deg)] * 3 + [sigma_trans] * 3)
    M = gtsam.noiseModel.mEstimator
    graph = gtsam.NonlinearFactorGraph()
    for e in range(E):
        if info is not None:
            noise = gtsam.noiseModel.Gaussian.Information(info[e][np.ix_(_PERM, _PERM)])
        else:
            noise = gtsam.noiseModel.Diagonal.Sigmas(base_sig / math.sqrt(max(wn[e], 1e-12)))
        if loss in ("cauchy", "huber", "gm"):
            est = {"cauchy": M.Cauchy, "huber": M.Huber, "gm": M.GemanMcClure}[loss].Create(loss_scale)
            noise = gtsam.noiseModel.Robust.Create(est, noise)
        graph.add(gtsam.BetweenFactorPose3(int(i[e]), int(j[e]), gtsam.Pose3(T[e]), noise))
    graph.add(gtsam.PriorFactorPose3(int(root), gtsam.Pose3(P0[root]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    values = gtsam.Values()
    for k in range(n):
        values.insert(k, gtsam.Pose3(P0[k]))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(int(max_iter))
    lm.setRelativeErrorTol(rel_tol)
    err0 = graph.error(values)
    if loss == "gnc":
        params = gtsam.GncLMParams(lm)
        params.setLossType(gtsam.GncLossType.TLS)
        params.setKnownInliers([E])  # the root prior
        opt = gtsam.GncLMOptimizer(graph, values, params)
        if gnc_threshold is not None:
            opt.setInlierCostThresholds(float(gnc_threshold))
        result = opt.optimize()
        iters = -1
    else:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        result = opt.optimize()
        iters = int(opt.iterations())
    P = np.stack([result.atPose3(k).matrix() for k in range(n)])
    return P, {"iterations": iters, "error_init": float(err0), "error": float(graph.error(result))}
