r"""Per-edge confidence inputs ``[overlap, ICR, IPR]`` for the learned synchroniser when a graph has none.

A g2o / TORO file carries a 6x6 information matrix per edge but not the three front-end statistics the network
reads (docs/method.md §6.2). Two fallbacks, chosen with method ``mdgd``'s ``confidence=`` option (or ``mdgd sync
--confidence``):

* ``"info"``: one scalar per edge, the log geometric mean of SE-Sync's isotropic precisions,
  ``s = (log kappa + log tau) / 2`` (:func:`information_score`; the weights every information-weighted method of the
  library uses), turned into a **soft rank** ``q`` in ``(0, 1)`` within the component (:func:`soft_rank`: the share of
  edges with less information, where two edges whose information differs by less than a factor ``2`` count partly
  as ties), then mapped through the **marginal quantiles of the network's own training inputs**
  (:func:`reference_quantiles`, from the shipped ``measurement_model.json``):
  ``[F_overlap^-1(q), F_ICR^-1(q), F_IPR^-1(1 - q)]``. In that training data all three follow one latent, the pair's
  overlap (more overlap: higher overlap estimate, higher ICR, lower IPR), and the inlier count a front end usually
  writes into the information matrix grows with it too, so a single ordinal score filling the three slots
  co-monotonically keeps the joint structure the network was trained on. The scale of the information does not
  matter (units, a common factor), only the order and the size of the ratios.
* ``"constant"``: every edge gets ``q = 0.5``, the medians of the training inputs. Also what ``"info"`` gives when
  all edges carry the same information (most SLAM benchmark files).

The benchmark behind this choice: ``benchmarks/results/sync.md`` (section of 2026-12-23 and later).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from mdgd_pyg.data.pose_graph import EDGE_CONF_NAMES
from mdgd_pyg.errors import GraphError

__all__ = ["CONFIDENCE_MODES", "information_score", "soft_rank", "reference_quantiles", "conf_from_rank",
           "edge_conf_from_info", "constant_edge_conf", "TIE_RATIO"]

CONFIDENCE_MODES = ("given", "info", "constant", "auto")
TIE_RATIO = 2.0  # information ratios well below this count as (partial) ties in soft_rank
# measurement_model.json column of each EDGE_CONF_NAMES slot
_COLUMNS = {"overlap": "overlap_est", "icr": "icr", "ipr": "ipr"}


def information_score(info: np.ndarray) -> np.ndarray:
    r"""``s = (log kappa + log tau) / 2`` per edge ``(E,)`` from information matrices ``(E, 6, 6)`` (g2o order
    x y z rx ry rz), with SE-Sync's ``tau = 3 / tr(I_tt^-1)`` and ``kappa = 3 / (2 tr(I_rr^-1))``.

    Raises:
        GraphError: an edge whose translation or rotation block is not positive definite.
    """
    from mdgd_pyg.sync.problem import se_sync_weights

    info = np.asarray(info, dtype=np.float64).reshape(-1, 6, 6)
    if not len(info):
        return np.zeros(0)
    with np.errstate(all="ignore"):
        try:
            kappa, tau = se_sync_weights(info)
        except np.linalg.LinAlgError:
            kappa = tau = np.full(len(info), np.nan)
        ok = np.isfinite(kappa) & np.isfinite(tau) & (kappa > 0) & (tau > 0)
        if not ok.all():
            for e in range(len(info)):  # name the first bad edge
                eig_t, eig_r = np.linalg.eigvalsh(info[e, :3, :3]), np.linalg.eigvalsh(info[e, 3:, 3:])
                if not (np.isfinite(info[e]).all() and eig_t.min() > 0 and eig_r.min() > 0):
                    raise GraphError(f"edge {e}: its information matrix has a translation or rotation block that "
                                     "is not positive definite; confidence='info' needs both (use 'constant')")
            bad = int(np.flatnonzero(~ok)[0])
            raise GraphError(f"edge {bad}: non-finite SE-Sync weights from its information matrix")
        return 0.5 * (np.log(kappa) + np.log(tau))


def soft_rank(s: np.ndarray, tie_ratio: float = TIE_RATIO) -> np.ndarray:
    r"""Soft mid-rank of ``s`` (log-information) in ``(0, 1)``: ``q_e = mean_f k(s_e - s_f)`` with the ramp
    ``k(d) = clip(1/2 + d / (2 delta), 0, 1)``, ``delta = log(tie_ratio)``.

    An edge with at least ``tie_ratio`` times the information of another counts as fully above it, equal ones as
    half (the usual mid-rank), in between linearly: information that hardly varies gives ``q ~ 0.5`` everywhere
    instead of spreading rounding noise over the whole range, and a minority of edges with far less information
    than the rest still sinks to the bottom. Non-decreasing in ``s`` (strictly where other edges lie within
    ``delta``); ``O(E log E)`` by prefix sums.
    """
    s = np.asarray(s, dtype=np.float64).reshape(-1)
    E = s.size
    if E == 0:
        return np.zeros(0)
    delta = math.log(tie_ratio)
    if delta <= 0:
        raise ValueError(f"tie_ratio must be > 1, got {tie_ratio}")
    x = np.sort(s)
    csum = np.concatenate(([0.0], np.cumsum(x)))
    lo = np.searchsorted(x, s - delta, side="left")  # f < lo: s_f < s_e - delta, weight 1
    hi = np.searchsorted(x, s + delta, side="right")  # f >= hi: s_f > s_e + delta, weight 0
    n_mid = hi - lo
    sum_mid = csum[hi] - csum[lo]
    # sum over the window of 1/2 + (s_e - s_f) / (2 delta)
    mid = 0.5 * n_mid + (n_mid * s - sum_mid) / (2.0 * delta)
    return (lo + mid) / E


def _weighted_quantile_table(values: np.ndarray, weights: np.ndarray, probs: np.ndarray) -> np.ndarray:
    o = np.argsort(values, kind="stable")
    v, w = values[o], weights[o]
    c = (np.cumsum(w) - 0.5 * w) / w.sum()
    return np.interp(probs, c, v)


@functools.lru_cache(maxsize=1)
def reference_quantiles(n: int = 201) -> tuple[np.ndarray, np.ndarray]:
    """``(probs (n,), quantiles (n, 3))``: marginal quantiles of the ``EDGE_CONF_NAMES`` columns over the pairs of the
    shipped ``measurement_model.json`` (the front-end outcomes the shipped network was trained on), each stored row
    weighted by its overlap bin's pair count over its row count (so the pool follows all pairs of the training
    scenes, not the capped rows per bin)."""
    from mdgd_pyg.weights import measurement_model

    model = measurement_model()
    cols = [model["columns"].index(_COLUMNS[name]) for name in EDGE_CONF_NAMES]
    vals, wts = [], []
    for b in model["bins"]:
        rows = np.asarray(b.get("rows") or [], dtype=np.float64)
        if len(rows):
            vals.append(rows[:, cols])
            wts.append(np.full(len(rows), float(b["n"]) / len(rows)))
    if not vals:
        from mdgd_pyg.errors import FormatError

        raise FormatError("measurement_model.json has no rows; the confidence fallback needs them")
    v, w = np.concatenate(vals), np.concatenate(wts)
    probs = np.linspace(0.0, 1.0, n)
    table = np.stack([_weighted_quantile_table(v[:, k], w, probs) for k in range(v.shape[1])], 1)
    return probs, table


def conf_from_rank(q: np.ndarray) -> np.ndarray:
    """``(E, 3)`` ``[overlap, ICR, IPR]`` of ranks ``q (E,)`` in ``[0, 1]``: the training quantiles at ``q`` for
    overlap and ICR and at ``1 - q`` for IPR (a high IPR marks a doubtful pair)."""
    probs, table = reference_quantiles()
    q = np.clip(np.asarray(q, dtype=np.float64).reshape(-1), 0.0, 1.0)
    out = np.empty((q.size, len(EDGE_CONF_NAMES)))
    for k, name in enumerate(EDGE_CONF_NAMES):
        out[:, k] = np.interp(1.0 - q if name == "ipr" else q, probs, table[:, k])
    return out


def edge_conf_from_info(info: np.ndarray, tie_ratio: float = TIE_RATIO) -> np.ndarray:
    """The ``"info"`` fallback: ``(E, 3)`` confidences from information matrices ``(E, 6, 6)`` (module docstring)."""
    return conf_from_rank(soft_rank(information_score(info), tie_ratio))


def constant_edge_conf(num_edges: int) -> np.ndarray:
    """The ``"constant"`` fallback: the training medians for every edge, ``(E, 3)``."""
    return conf_from_rank(np.full(int(num_edges), 0.5))
