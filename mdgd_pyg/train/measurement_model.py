r"""An empirical measurement model of the front end, fitted on the synthetic cache (``measurement_model.json``).

For the semi-real benchmark (real GT poses and overlaps, simulated registrations) the learned synchroniser needs
confidence inputs that behave like the real front end's. This module bins the cached pairs by GT overlap and keeps,
per bin, **rows of the joint outcome** of real registrations::

    overlap_est, icr, ipr, rot_err_deg, trans_err_vox, trans_err_rel, n_inliers, n_matches, ok, outlier

(``overlap_est``: the overlap score used for the graph, e.g. the trained OverlapNet; errors of the estimated
``T_ij`` against the GT; ``trans_err_vox`` in voxels of the scene, ``trans_err_rel`` in scene extents; ``ok``: the
registration returned a pose; ``outlier``: ``rot_err_deg > rot_deg`` or ``trans_err_vox > trans_voxels`` or not
``ok``). Resampling whole rows (:func:`sample_measurements`) keeps the correlations between the confidence inputs
and the error, which independent marginals would lose.

JSON format (``"format": "mdgd_pyg.measurement_model/1"``)::

    {"format", "created", "source": {...}, "columns": [...], "outlier_rule": {"rot_deg", "trans_voxels"},
     "bin_edges": [e_0, ..., e_B],                     # GT overlap bins [e_b, e_b+1), last bin closed
     "bins": [{"lo", "hi", "n", "p_outlier", "p_failed",
               "quantiles": {"q10"|"q50"|"q90": {column: value}},   # for reading
               "rows": [[...one value per column...], ...]}]}      # up to max_rows random pairs of the bin
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mdgd_pyg.errors import FormatError
from mdgd_pyg.geometry import geodesic_angle, make_se3, relative_pose, so3_exp

__all__ = ["COLUMNS", "DEFAULT_BIN_EDGES", "pair_outcomes", "fit_measurement_model", "save_measurement_model",
           "load_measurement_model", "sample_measurements", "perturb_poses"]

FORMAT = "mdgd_pyg.measurement_model/1"
COLUMNS = ("overlap_est", "icr", "ipr", "rot_err_deg", "trans_err_vox", "trans_err_rel", "n_inliers", "n_matches",
           "ok", "outlier")
DEFAULT_BIN_EDGES = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def pair_outcomes(cache, score, rot_deg: float = 15.0, trans_voxels: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(P, len(COLUMNS))`` for every pair ``i < j`` of a scene cache and their GT overlaps ``(P,)``."""
    i, j = np.triu_indices(cache.n, k=1)
    gt = torch.as_tensor(cache.gt_pose, dtype=torch.float64)
    T_gt = relative_pose(gt[i], gt[j])
    T = torch.as_tensor(cache.rel_pose[i, j], dtype=torch.float64)
    re = torch.rad2deg(geodesic_angle(T[:, :3, :3], T_gt[:, :3, :3])).numpy()
    te = (T[:, :3, 3] - T_gt[:, :3, 3]).norm(dim=1).numpy()
    ok = cache.ok[i, j]
    te_vox = te / cache.voxel_size
    outlier = (re > rot_deg) | (te_vox > trans_voxels) | ~ok
    rows = np.stack((np.asarray(score)[i, j], cache.icr[i, j], cache.ipr[i, j], re, te_vox, te / cache.extent,
                     cache.n_inliers[i, j], cache.n_matches[i, j], ok, outlier), 1).astype(np.float64)
    return rows, cache.gt_overlap[i, j]


def fit_measurement_model(caches: Sequence, scores: Sequence, bin_edges: Sequence[float] = DEFAULT_BIN_EDGES,
                          max_rows: int = 300, rot_deg: float = 15.0, trans_voxels: float = 10.0, seed: int = 0,
                          source: dict | None = None) -> dict:
    """Fit the binned model from scene caches and their overlap scores (``(N, N)`` each); returns the JSON dict."""
    rows, ov = zip(*(pair_outcomes(c, s, rot_deg, trans_voxels) for c, s in zip(caches, scores, strict=True)),
                   strict=True)
    rows, ov = np.concatenate(rows), np.concatenate(ov)
    edges = np.asarray(bin_edges, dtype=np.float64)
    b = np.clip(np.searchsorted(edges, ov, side="right") - 1, 0, len(edges) - 2)
    rng = np.random.default_rng(seed)
    bins = []
    for k in range(len(edges) - 1):
        r = rows[b == k]
        entry = {"lo": float(edges[k]), "hi": float(edges[k + 1]), "n": int(len(r))}
        if len(r):
            entry["p_outlier"] = float(r[:, COLUMNS.index("outlier")].mean())
            entry["p_failed"] = float(1.0 - r[:, COLUMNS.index("ok")].mean())
            entry["quantiles"] = {f"q{int(q * 100)}": dict(zip(COLUMNS, np.quantile(r, q, axis=0).round(6).tolist(),
                                                                   strict=True))
                                  for q in (0.1, 0.5, 0.9)}
            pick = rng.choice(len(r), min(max_rows, len(r)), replace=False)
            entry["rows"] = np.round(r[np.sort(pick)], 6).tolist()
        else:
            entry.update(p_outlier=None, p_failed=None, quantiles={}, rows=[])
        bins.append(entry)
    return {
        "format": FORMAT, "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source": {"n_scenes": len(caches), "n_pairs": int(len(rows)), "scenes": [c.name for c in caches],
                   **(source or {})},
        "columns": list(COLUMNS), "outlier_rule": {"rot_deg": rot_deg, "trans_voxels": trans_voxels},
        "bin_edges": edges.tolist(), "bins": bins,
    }  # fmt: skip


def save_measurement_model(model: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(model, separators=(",", ":")))
    return path


def load_measurement_model(path: str | Path | None = None) -> dict:
    """Read a model (default: the shipped ``mdgd_pyg/weights/measurement_model.json``)."""
    if path is None:
        path = Path(__file__).resolve().parents[1] / "weights" / "measurement_model.json"
    path = Path(path)
    try:
        model = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise FormatError(f"{path}: cannot read the measurement model ({err}); run 'mdgd train overlap'") from err
    if model.get("format") != FORMAT:
        raise FormatError(f"{path}: format {model.get('format')!r}, expected {FORMAT!r}")
    return model


def sample_measurements(model: dict, gt_overlap, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Draw one row per pair from its GT-overlap bin (empty bins borrow the nearest non-empty one).

    Returns a dict ``column -> (P,)`` array (:data:`COLUMNS`).
    """
    o = np.asarray(gt_overlap, dtype=np.float64).ravel()
    edges = np.asarray(model["bin_edges"])
    tables = [np.asarray(b["rows"], dtype=np.float64) for b in model["bins"]]
    full = [k for k, t in enumerate(tables) if len(t)]
    if not full:
        raise FormatError("measurement model has no rows in any bin")
    b = np.clip(np.searchsorted(edges, o, side="right") - 1, 0, len(edges) - 2)
    out = np.zeros((len(o), len(model["columns"])))
    for k in np.unique(b):
        src = tables[min(full, key=lambda f: abs(f - k))]
        sel = np.flatnonzero(b == k)
        out[sel] = src[rng.integers(len(src), size=len(sel))]
    return {c: out[:, n] for n, c in enumerate(model["columns"])}


def perturb_poses(T_gt, rot_err_deg, trans_err, rng: np.random.Generator) -> torch.Tensor:
    """``T_gt (P, 4, 4) @ [exp(angle * axis), dt]`` with random axes and directions and the given error sizes:
    the result has rotation error ``rot_err_deg`` and translation error ``trans_err`` (units of ``T_gt``)."""
    T_gt = torch.as_tensor(np.asarray(T_gt), dtype=torch.float64)
    P = T_gt.shape[0]
    axis = rng.standard_normal((P, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    d = rng.standard_normal((P, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    omega = torch.from_numpy(axis * np.radians(np.asarray(rot_err_deg, dtype=np.float64))[:, None])
    dt = torch.from_numpy(d * np.asarray(trans_err, dtype=np.float64)[:, None])
    return T_gt @ make_se3(so3_exp(omega), dt)  # translation error |R_gt dt| = |dt|
