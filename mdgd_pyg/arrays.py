"""NumPy-only helpers on point arrays, importable without torch (the readers and the features use them while
``mdgd register`` imports torch in the background, docs/architecture.md). :mod:`mdgd_pyg.geometry` re-exports
them."""

from __future__ import annotations

import numpy as np

__all__ = ["voxel_keys", "column_bounds", "finite_rows"]


def voxel_keys(q: np.ndarray) -> np.ndarray:
    """One int64 per row of integer voxel coordinates ``q (M, 3)`` (NumPy), ordered like the rows
    lexicographically (so ``np.unique`` on the keys picks the same points, in the same order, as
    ``np.unique(q, axis=0)``, which sorts rows and is about ten times slower). Grids too large to pack into 62 bits
    fall back to the rows' rank."""
    lo, hi = column_bounds(q)
    q = q - lo
    span = hi - lo + 1
    if float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:  # cannot pack: rows as they are
        return np.unique(q, axis=0, return_inverse=True)[1].ravel()
    return (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]


def column_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column minimum and maximum ``((D,), (D,))`` of ``points (N, D)``, ``N >= 1`` (NumPy), one reduction per
    column: ``points.min(0)`` over rows of 3 is about 20x slower in NumPy 2.4 (9.7 against 0.4 ms on a 258 k-point
    scan). The same values."""
    p = np.asarray(points)
    cols = range(p.shape[1])
    return (np.array([p[:, c].min() for c in cols], dtype=p.dtype),
            np.array([p[:, c].max() for c in cols], dtype=p.dtype))


def finite_rows(points: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the rows of ``points (N, D)`` whose coordinates are all finite (as
    ``np.isfinite(points).all(1)``, which is as slow as :func:`column_bounds` says, without it)."""
    p = np.asarray(points)
    ok = np.isfinite(p[:, 0]) if p.shape[1] else np.ones(len(p), dtype=bool)
    for c in range(1, p.shape[1]):
        ok &= np.isfinite(p[:, c])
    return ok
