r"""Differentiable weighted least-squares translation refinement (MDGD's "position refinement", METHOD.md §6.6).

In the library's scan->world convention an edge ``s -> t`` with relative translation ``t_ts`` (``T_ts`` maps s into
t) says ``P_s = P_t T_ts``, i.e. ``t_s = R_t t_ts + t_t``. With rotations ``R`` held fixed the refined
translations minimise

.. math::
    \sum_{e = (s \to t)} w_e \,\lVert t_s - t_t - R_t \hat t_{ts} \rVert^2 ,

a weighted graph Laplacian problem that decouples over x, y, z. It is solved as a correction
:math:`\delta` of the coarse translations :math:`t^c` (``t = t^c + \delta``, like the reference), with the global
shift fixed per graph by :math:`\sum_{i \in \text{graph}} \delta_i = 0`: the coarse translations keep their centroid
(the reference leaves this null space to a QR driver). Normal equations are accumulated per edge (O(|E|)); each
graph of a batch gets a dense ``N_b x N_b`` solve, padded to the largest graph (cheap for ``N_b`` up to ~1000).
Gradients reach ``trans``, ``weight`` (and ``rot``/``rel_trans`` unless the caller detaches them, as MDGD does).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch_geometric.utils import to_dense_batch

__all__ = ["refine_translations"]


def refine_translations(rot: Tensor, trans: Tensor, edge_index: Tensor, rel_trans: Tensor, weight: Tensor,
                        batch: Tensor | None = None, ridge: float = 1e-6) -> Tensor:
    r"""Weighted least-squares translations given rotations (scan->world).

    Args:
        rot: ``(N, 3, 3)`` scan->world rotations ``R_i``. trans: ``(N, 3)`` coarse translations ``t^c_i``.
        edge_index: ``(2, E)`` ``[s, t]``. rel_trans: ``(E, 3)`` relative translations ``t_ts`` (frame of ``t``).
        weight: ``(E,)`` non-negative edge weights ``w_e``. batch: ``(N,)`` graph of each node (one graph if None).
        ridge: ``λ·max(mean(w), 1)`` is added to the diagonal so that graphs that are not connected (several
            gauges) still solve; it biases a connected graph's solution only by O(λ).

    Returns:
        ``(N, 3)`` refined translations ``t_i``; nodes without edges keep ``t^c_i``.
    """
    n = trans.size(0)
    if batch is None:
        batch = torch.zeros(n, dtype=torch.long, device=trans.device)
    s, t = edge_index
    w = weight.reshape(-1).to(trans.dtype)
    # Residual of each edge at the coarse solution; the correction must cancel it.
    r = trans[s] - trans[t] - (rot[t] @ rel_trans[..., None]).squeeze(-1)  # (E, 3)
    _, mask = to_dense_batch(trans, batch)  # (B, M)
    B, M = mask.shape
    counts = mask.sum(1)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(n, device=trans.device) - start[batch]
    g = batch[t]
    ls, lt = local[s], local[t]
    # L = sum_e w_e (e_s - e_t)(e_s - e_t)^T and rhs = -sum_e w_e (e_s - e_t) r_e^T, per graph.
    L = trans.new_zeros(B, M, M)
    L = L.index_put((g, ls, ls), w, accumulate=True)
    L = L.index_put((g, lt, lt), w, accumulate=True)
    L = L.index_put((g, ls, lt), -w, accumulate=True)
    L = L.index_put((g, lt, ls), -w, accumulate=True)
    rhs = trans.new_zeros(B, M, 3)
    rhs = rhs.index_put((g, ls), -w[:, None] * r, accumulate=True)
    rhs = rhs.index_put((g, lt), w[:, None] * r, accumulate=True)
    # Gauge: + J/n_b on each graph's block makes L positive definite on a connected graph and, since rhs sums to 0,
    # selects the mean-zero correction exactly. Padding rows get 1 on the diagonal (delta = 0 there).
    maskf = mask.to(trans.dtype)
    L = L + maskf[:, :, None] * maskf[:, None, :] / counts.clamp_min(1).to(trans.dtype)[:, None, None]
    # Floored at lambda itself: with every weight near 0 a purely relative ridge vanishes and L turns singular.
    lam = ridge * (w.mean().clamp_min(1.0) if w.numel() else w.new_ones(()))
    eye = torch.eye(M, dtype=trans.dtype, device=trans.device)
    diag = maskf * lam.detach() + (1 - maskf)
    L = L + eye * diag[:, :, None]
    delta = torch.linalg.solve(L, rhs)  # (B, M, 3)
    return trans + delta[mask]
