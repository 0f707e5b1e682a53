"""Ground-plane search: a descriptor-free pose for two scans that stand on one ground (docs/method.md §24).

FPFH matches between two laser scans taken metres apart often carry almost no right correspondence: the point
density falls off with range, so the same façade is described differently from two places (on a real outdoor
recording, pairs 18 scans apart had 1-6 matches at the true pose out of about 900). RANSAC then has nothing to find,
and the pair is lost although the scans share most of their structure.

A ground-based sensor (a vehicle's or a hand-held LiDAR, a tripod scanner) sees the ground in every scan. Levelling
each scan on its ground plane leaves four unknowns between two scans, of which the height is fixed by the planes:
a yaw and a translation in the plane. The search rasterises what stands on the ground (points higher than
``GROUND_CLEARANCE`` voxels) as a bird's-eye occupancy image, and for each of ``360 / YAW_STEP`` yaws finds the
best translation of one image onto the other by FFT cross-correlation. The best-correlated (yaw, translation) is
refined by point-to-plane ICP in full 6-DoF. Its *uniqueness* is its correlation over the best one at a yaw more
than ``YAW_DISTINCT`` degrees away: a scene with two ways to lie (a symmetric hall, look-alike rooms) has a
uniqueness near 1.

This module only proposes; the caller decides (:func:`~mdgd_pyg.pipeline.stages.ground_search_bridges`): the pose
must pass the free-space test, which needs each scan's origin to be its viewpoint, be unique, and overlap off the
ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdgd_pyg.frontend.descriptors import ScanFeatures
from mdgd_pyg.frontend.matching import Matches

__all__ = ["GroundPlane", "GroundCandidate", "fit_ground", "ground_search"]

#: a ground plane holds at least this share of a scan's down-sampled points
GROUND_MIN_SHARE = 0.1
#: plane RANSAC: hypotheses, inlier distance (voxels), points scored per hypothesis
GROUND_ITERATIONS, GROUND_DIST_VOXELS, GROUND_SAMPLE = 300, 1.0, 4000
#: bird's-eye images: points at least this many voxels above the ground and below this many times the sensor's
#: height (walls, poles and trunks, not canopies, roofs and overhangs, which look different from every place);
#: cells of this many voxels; at most this many cells a side (the image covers the scans' 98th-percentile range)
GROUND_CLEARANCE, GROUND_TOP, BEV_CELL_VOXELS, BEV_MAX_CELLS = 3.0, 2.5, 2.0, 384
#: yaws tried (degrees apart); a rival peak is one more than this many degrees from the best
YAW_STEP, YAW_DISTINCT = 2.0, 10.0
#: ICP after the search: first at this many voxels, then at the pairwise 2 voxels
GROUND_ICP_COARSE = 5.0


@dataclass(frozen=True)
class GroundPlane:
    """A scan's ground: unit ``normal (3,)`` toward the sensor and ``offset`` with ``normal . x + offset = 0`` on
    the ground (scan frame); ``height``: the viewpoint's height above it; ``share``: its share of the points."""

    normal: np.ndarray
    offset: float
    height: float
    share: float

    def levelling(self) -> np.ndarray:
        """``(4, 4)`` rigid map of the scan frame into a levelled one: the ground at ``z = 0``, its normal ``+z``."""
        n = self.normal
        z = np.array([0.0, 0.0, 1.0])
        v, c = np.cross(n, z), float(n @ z)
        if c < -1 + 1e-9:  # upside down: a half turn about x
            R = np.diag([1.0, -1.0, -1.0])
        else:
            K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
            R = np.eye(3) + K + K @ K / (1 + c)
        L = np.eye(4)
        L[:3, :3] = R
        L[2, 3] = self.offset  # z = n . x + offset: the ground at 0
        return L


@dataclass(frozen=True)
class GroundCandidate:
    """The search's pose: ``T (4, 4)`` maps scan b into scan a; ``correlation`` of the bird's-eye images at the
    chosen yaw (``[0, 1]``), ``uniqueness`` over the best rival yaw, ``overlap``: the share of scan b's off-ground
    points within 2 voxels of scan a's points at ``T``; ``n_inliers`` / ``icr`` / ``ipr``: the pair's matches at
    ``T`` as :class:`~mdgd_pyg.frontend.pairwise.PairResult`; ``free_space``: the violation (``None`` without
    viewpoints)."""

    T: np.ndarray
    correlation: float
    uniqueness: float
    overlap: float
    n_inliers: int
    icr: float
    ipr: float
    free_space: float | None


def fit_ground(points: np.ndarray, viewpoint: np.ndarray, voxel_size: float, seed: int = 0) -> GroundPlane | None:
    """The largest plane of ``points (P, 3)`` with the viewpoint above it and the points mostly on its side, or
    ``None`` (fewer than ``GROUND_MIN_SHARE`` of the points on it, or the viewpoint on it)."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 50:
        return None
    rng = np.random.default_rng(seed)
    probe = pts[rng.choice(len(pts), min(GROUND_SAMPLE, len(pts)), replace=False)]
    tri = pts[rng.integers(0, len(pts), size=(GROUND_ITERATIONS, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    n, tri = n[ok] / norm[ok, None], tri[ok]
    if not len(n):
        return None
    d = -np.einsum("ij,ij->i", n, tri[:, 0])
    tol = GROUND_DIST_VOXELS * voxel_size
    counts = (np.abs(probe @ n.T + d) < tol).sum(0)
    best = int(np.argmax(counts))
    on = np.abs(pts @ n[best] + d[best]) < tol
    centre = pts[on].mean(0)  # least-squares refit on the inliers
    normal = np.linalg.svd(pts[on] - centre, full_matrices=False)[2][2]
    offset = -float(normal @ centre)
    on = np.abs(pts @ normal + offset) < tol
    share = float(on.mean())
    height = float(np.asarray(viewpoint, dtype=np.float64) @ normal + offset)
    if height < 0:
        normal, offset, height = -normal, -offset, -height
    above = float((pts[~on] @ normal + offset > 0).mean()) if (~on).any() else 1.0
    if share < GROUND_MIN_SHARE or height <= GROUND_CLEARANCE * voxel_size or above < 0.5:
        return None
    return GroundPlane(normal, offset, height, share)


def _yaw(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _image(xy: np.ndarray, half: float, cell: float, size: int) -> np.ndarray:
    ij = np.floor((xy + half) / cell).astype(np.int64)
    ok = ((ij >= 0) & (ij < size)).all(1)
    img = np.zeros((size, size))
    img[ij[ok, 0], ij[ok, 1]] = 1.0
    return img


def _standing(points: np.ndarray, plane: GroundPlane, voxel_size: float) -> np.ndarray:
    """``(Q, 3)`` levelled points that stand on the ground (more than ``GROUND_CLEARANCE`` voxels above it, below
    ``GROUND_TOP`` times the sensor's height)."""
    L = plane.levelling()
    x = np.asarray(points, dtype=np.float64) @ L[:3, :3].T + L[:3, 3]
    return x[(x[:, 2] > GROUND_CLEARANCE * voxel_size) & (x[:, 2] < GROUND_TOP * plane.height)]


def ground_search(feat_a: ScanFeatures, feat_b: ScanFeatures, plane_a: GroundPlane, plane_b: GroundPlane,
                  matches: Matches, voxel_size: float, seed: int = 0) -> GroundCandidate | None:
    """Search the pose of scan b in scan a over yaw and ground-plane translation (module docstring).

    Args:
        feat_a, feat_b: features with down-sampled ``points`` and ``normals`` (for the ICP) and viewpoints (for the
            free-space test).
        plane_a, plane_b: their grounds (:func:`fit_ground`).
        matches: the pair's mutual matches (only counted at the result, as the pair's inliers).

    Returns:
        The refined candidate, or ``None`` when a scan has nothing standing on its ground.
    """
    from scipy.spatial import cKDTree

    from mdgd_pyg.frontend.pairwise import ICP_MAX_POINTS, _icp, _ipr, _residuals
    from mdgd_pyg.frontend.visibility import free_space_violation

    a, b = _standing(feat_a.points, plane_a, voxel_size), _standing(feat_b.points, plane_b, voxel_size)
    if len(a) < 50 or len(b) < 50:
        return None
    cell = BEV_CELL_VOXELS * voxel_size
    reach = max(np.percentile(np.linalg.norm(x[:, :2], axis=1), 98) for x in (a, b))
    size = int(min(BEV_MAX_CELLS, np.ceil(2 * reach / cell) + 1))
    half = size * cell / 2
    A = _image(a[:, :2], half, cell, size)
    FA = np.fft.rfft2(A, s=(2 * size, 2 * size))
    yaws = np.deg2rad(np.arange(0.0, 360.0, YAW_STEP))
    peaks = []  # (correlation, dx, dy) per yaw
    for theta in yaws:
        B = _image(b[:, :2] @ _yaw(theta)[:2, :2].T, half, cell, size)
        C = np.fft.irfft2(FA * np.conj(np.fft.rfft2(B, s=(2 * size, 2 * size))), s=(2 * size, 2 * size))
        k = int(np.argmax(C))
        u, v = np.unravel_index(k, C.shape)
        u, v = (u if u < size else u - 2 * size), (v if v < size else v - 2 * size)
        peaks.append((float(C.flat[k]) / np.sqrt(A.sum() * B.sum()), u * cell, v * cell))
    corr = np.array([p[0] for p in peaks])
    best = int(np.argmax(corr))
    gap = np.abs((np.degrees(yaws - yaws[best]) + 180.0) % 360.0 - 180.0)
    rival = corr[gap > YAW_DISTINCT].max(initial=0.0)
    X = np.eye(4)
    X[:3, :3] = _yaw(yaws[best])
    X[:2, 3] = peaks[best][1:]
    T = np.linalg.inv(plane_a.levelling()) @ X @ plane_b.levelling()  # scan b -> levelled b -> levelled a -> scan a
    tau = 2.0 * voxel_size
    T = _icp(feat_a, feat_b, T, GROUND_ICP_COARSE * voxel_size, ICP_MAX_POINTS, seed)
    T = _icp(feat_a, feat_b, T, tau, ICP_MAX_POINTS, seed)
    Lb = plane_b.levelling()
    lifted = np.asarray(feat_b.points, dtype=np.float64)
    lifted = lifted[lifted @ Lb[2, :3] + Lb[2, 3] > GROUND_CLEARANCE * voxel_size]
    d, _ = cKDTree(np.asarray(feat_a.points, dtype=np.float64)).query(lifted @ T[:3, :3].T + T[:3, 3], k=1,
                                                                       distance_upper_bound=tau)
    overlap = float(np.isfinite(d).mean()) if len(d) else 0.0
    src = np.asarray(feat_b.keypoints, dtype=np.float64)[matches.idx_b]
    dst = np.asarray(feat_a.keypoints, dtype=np.float64)[matches.idx_a]
    inl = _residuals(T, src, dst) < tau
    n = int(inl.sum())
    ipr = _ipr(dst[inl], src[inl] @ T[:3, :3].T + T[:3, 3], 0.3 * voxel_size, seed)
    seen = feat_a.viewpoint is not None and feat_b.viewpoint is not None
    free = (free_space_violation(feat_a.points, feat_a.viewpoint, feat_b.points, feat_b.viewpoint, T, voxel_size)
            if seen else None)
    return GroundCandidate(T, float(corr[best]), float(corr[best] / rival) if rival > 0 else float("inf"), overlap,
                           n, n / max(len(matches), 1), ipr, free)
