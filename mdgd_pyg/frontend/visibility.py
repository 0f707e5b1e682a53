"""Free-space consistency of a registered pair: does one scan, placed by the pair's pose, put surfaces where the
other scan's sensor saw through empty space (docs/method.md §17)?

A scan taken from a known viewpoint says more than where its surfaces are: the space between the sensor and the
first surface along each ray is empty. Two scans of one place agree on that at their true relative pose; two
look-alike places (rooms of one floor plan, repeated shelving) aligned by a few matching corners do not: the
furniture of one lands in the other's free space. RANSAC inliers, ICR and IPR cannot tell these apart, since
the aligned corners are real matches.

The test, for scan ``b`` mapped into scan ``a`` by ``T_ab``: bin the directions from ``a``'s viewpoint on a grid of
the unit sphere (cells of ``2 v / r_med`` radians, ``r_med`` the median range of ``a``'s points), keep the nearest
range per occupied cell, and count ``b``'s points that fall in an occupied cell more than ``margin * v`` in front
of it. The violation is that count over the points of ``b`` in occupied cells (at most :data:`QUERY_POINTS` of
``b``'s points are tested); :func:`free_space_violation` takes the larger of the two directions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FREE_SPACE_MIN_POINTS", "QUERY_POINTS", "depth_cells", "free_space_violation"]

FREE_SPACE_MIN_POINTS = 50  # fewer points of the other scan in occupied cells: too little to judge (violation 0)
QUERY_POINTS = 4000  # the other scan's points tested, at most (an even stride through them)
_OFFSET = 1 << 20  # cell coordinates are below 1 / cell = r_med / (2 v) in magnitude: a few hundred


def _cell_keys(u: np.ndarray, cell: float) -> np.ndarray:
    q = np.floor(u / cell).astype(np.int64) + _OFFSET
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def _rays(points: np.ndarray, viewpoint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``points (K, 3)`` as offsets from ``viewpoint`` and their ranges, those at the viewpoint itself dropped."""
    x = np.asarray(points, dtype=np.float64) - np.asarray(viewpoint, dtype=np.float64)
    r = np.linalg.norm(x, axis=1)
    return x[r > 1e-9], r[r > 1e-9]


def depth_cells(points: np.ndarray, viewpoint: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The nearest range per direction cell of ``points (K, 3)`` seen from ``viewpoint (3,)``: sorted cell keys
    ``(C,)``, their ranges ``(C,)`` and the cell size (radians)."""
    x, r = _rays(points, viewpoint)
    if len(r) == 0:
        return np.zeros(0, np.int64), np.zeros(0), 1.0
    cell = 2.0 * voxel_size / max(float(np.median(r)), voxel_size)
    k = _cell_keys(x / r[:, None], cell)
    order = np.argsort(k)
    k = k[order]
    first = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    return k[first], np.minimum.reduceat(r[order], first), cell


def _one_way(a: np.ndarray, vp_a: np.ndarray, b: np.ndarray, T_ab: np.ndarray, voxel_size: float,
             margin: float) -> float:
    keys, rmin, cell = depth_cells(a, vp_a, voxel_size)
    if len(keys) == 0:
        return 0.0
    b = np.asarray(b, dtype=np.float64)
    b = b[::-(-len(b) // QUERY_POINTS)]  # every k-th point: at most QUERY_POINTS, the fraction within +-0.01
    x, r = _rays(b @ T_ab[:3, :3].T + T_ab[:3, 3], vp_a)
    k = _cell_keys(x / r[:, None], cell)
    pos = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
    hit = keys[pos] == k
    if hit.sum() < FREE_SPACE_MIN_POINTS:
        return 0.0
    return float(np.mean(r[hit] < rmin[pos[hit]] - margin * voxel_size))


def free_space_violation(points_a: np.ndarray, viewpoint_a: np.ndarray, points_b: np.ndarray,
                         viewpoint_b: np.ndarray, T_ab: np.ndarray, voxel_size: float, margin: float = 3.0) -> float:
    """The larger fraction, over both directions, of one scan's points that the pair's pose ``T_ab`` (maps scan b
    into scan a) puts in the other scan's observed free space (module docstring).

    Args:
        points_a, points_b: ``(K, 3)`` down-sampled points of the scans in their own frames.
        viewpoint_a, viewpoint_b: ``(3,)`` each scan's sensor position in its frame.
        voxel_size: the down-sampling voxel; the direction cells and the margin scale with it.
        margin: a point counts only when it lies more than ``margin * voxel_size`` in front of the surface.

    Returns:
        The violation in ``[0, 1]``: about 0.01-0.03 for correct pairs of depth-camera fragments, 0.08 and more for
        look-alike rooms joined at a corner (docs/method.md §17). 0 when fewer than
        :data:`FREE_SPACE_MIN_POINTS` points land in the other's occupied cells.
    """
    T = np.asarray(T_ab, dtype=np.float64)
    return max(_one_way(points_a, viewpoint_a, points_b, T, voxel_size, margin),
               _one_way(points_b, viewpoint_b, points_a, np.linalg.inv(T), voxel_size, margin))
