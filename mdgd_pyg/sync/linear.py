r"""Weighted least squares on graph differences: the linear core of translation sync and of rotation IRLS.

Solves ``min_x sum_e c_e |x_{j_e} - x_{i_e} - b_e|^2`` with ``x_root = 0`` for ``K`` right-hand sides at once
(``x (n, K)``, ``b (E, K)``). The normal matrix is the weighted graph Laplacian, sparse, symmetric and positive
definite once the root row/column is removed from a connected graph, so one sparse LU solves all ``K`` columns.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["solve_difference_ls", "weighted_laplacian"]


def weighted_laplacian(n: int, i: np.ndarray, j: np.ndarray, c: np.ndarray) -> sp.csc_matrix:
    """``L = B^T diag(c) B`` for the incidence ``B`` (+1 at ``j``, -1 at ``i``): ``(n, n)`` sparse."""
    rows = np.concatenate((i, j, i, j))
    cols = np.concatenate((i, j, j, i))
    vals = np.concatenate((c, c, -c, -c))
    return sp.csc_matrix((vals, (rows, cols)), shape=(n, n))


def solve_difference_ls(
    n: int, i: np.ndarray, j: np.ndarray, c: np.ndarray, b: np.ndarray, root: int = 0
) -> np.ndarray:
    """Minimise ``sum_e c_e |x_j - x_i - b_e|^2`` with ``x_root = 0``.

    Args:
        n: number of nodes. i, j: ``(E,)`` edge end points. c: ``(E,)`` weights > 0 (the graph they span must be
            connected). b: ``(E,)`` or ``(E, K)`` targets for ``x_j - x_i``. root: the node pinned to 0.

    Returns:
        ``(n,)`` or ``(n, K)`` float64.
    """
    b = np.asarray(b, dtype=np.float64)
    squeeze = b.ndim == 1
    b2 = b[:, None] if squeeze else b
    x = np.zeros((n, b2.shape[1]))
    if n > 1:
        L = weighted_laplacian(n, i, j, c)
        rhs = np.zeros((n, b2.shape[1]))
        cb = c[:, None] * b2
        np.add.at(rhs, j, cb)
        np.add.at(rhs, i, -cb)
        keep = np.arange(n) != root
        Lr = L[keep][:, keep]
        if n <= 400:
            # Small problems: a dense Cholesky-friendly solve is faster than building a sparse factorisation.
            x[keep] = np.linalg.solve(Lr.toarray(), rhs[keep])
        else:
            x[keep] = spla.splu(Lr.tocsc()).solve(rhs[keep])
    return x[:, 0] if squeeze else x
