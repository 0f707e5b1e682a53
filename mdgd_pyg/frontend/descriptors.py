r"""Per-scan features: a voxel size from the data, FPFH descriptors on random keypoints, user descriptors (.npz).

The default voxel size (:func:`default_voxel_size`) needs no flags for rooms in metres and for objects of a few
centimetres. It is the geometric mean of two scale cues,

.. math:: v = \sqrt{\tfrac{\mathrm{diag}}{100} \cdot 5\,\tilde d_{nn}},

``diag`` = diagonal of the 1-99 % percentile box (robust to stray points), ``d_nn`` = median nearest-neighbour
spacing (over a seeded sample of up to 20 000 points, neighbours searched in the whole scan), never below
``2 d_nn`` (a grid finer than the sampling removes nothing). On the 3DMatch kitchen fragments (4.5 m, 6 mm
spacing) it gives 3.2-3.4 cm; on the Stanford bunny scans (0.25 m, 0.5 mm) 2.3-2.5 mm, inside the ranges where
FPFH matching works (docs/method.md §14.1). For a scan set, use one voxel size for all scans (e.g. the median).

:func:`compute_features`: voxel down-sampling, normals (hybrid radius ``2v``, 30 neighbours, or the caller's
``normals`` down-sampled with the points; oriented toward ``viewpoint`` when given, which raises the inlier ratio
on the kitchen), FPFH (radius ``5v``, 100 neighbours), L2-normalised, on a seeded random subset of at most
``max_keypoints`` down-sampled points. Points with an all-zero FPFH (isolated points) are never keypoints: they
would all match each other at distance 0.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import FormatError, ScanReadError

__all__ = ["ScanFeatures", "point_spacing", "default_voxel_size", "voxel_and_spacing", "compute_features",
           "load_features_npz"]


@dataclass
class ScanFeatures:
    """Keypoints and descriptors of one scan.

    Attributes:
        keypoints: ``(K, 3)`` float32 keypoint positions in the scan's frame.
        descriptors: ``(K, D)`` float32, row ``i`` describes ``keypoints[i]`` (FPFH: ``D = 33``, unit L2 norm).
        voxel_size: the voxel size the features were computed at (also sets the pairwise thresholds).
        points: ``(P, 3)`` float32 down-sampled cloud (for ICP / plane steps), or ``None`` for user features.
        normals: ``(P, 3)`` float32 unit normals of ``points``, or ``None``.
        viewpoint: ``(3,)`` the sensor position the normals were oriented toward (scan frame), or ``None``.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    voxel_size: float
    points: np.ndarray | None = None
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keypoints)


def _as_points(points, what: str = "points") -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ScanReadError(f"{what}: expected an (N, 3) array, got shape {pts.shape}")
    from mdgd_pyg.arrays import finite_rows

    pts = pts[finite_rows(pts)]
    if len(pts) < 10:
        raise ScanReadError(f"{what}: only {len(pts)} finite points; a scan needs at least 10")
    return pts


def _as_points_and_normals(points, normals, what: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Points as :func:`_as_points` does, and the normals of the kept rows (``None``, with a warning, if unusable)."""
    raw = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != 3:
        raise ScanReadError(f"{what}: expected an (N, 3) array, got shape {raw.shape}")
    if nrm.shape != raw.shape:
        raise ScanReadError(f"{what}: normals have shape {nrm.shape}, expected one per point, {raw.shape}")
    finite = np.isfinite(raw).all(1)
    pts = _as_points(raw[finite], what)
    nrm = nrm[finite]
    length = np.linalg.norm(nrm, axis=1)
    bad = int((~np.isfinite(length) | (length == 0)).sum())
    if bad:
        warnings.warn(f"{what}: {bad} of {len(nrm)} given normals are NaN/inf or zero; estimating all normals "
                      "instead", stacklevel=3)
        return pts, None
    return pts, nrm / length[:, None]


def _down_sample_with_normals(pts: np.ndarray, nrm: np.ndarray, v: float):
    """Voxel down-sampling (the same points as without normals) with one unit normal per voxel.

    Open3D averages points, normals and covariances per voxel; the covariances carry ``n n^T`` so that the voxel's
    normal is the principal axis of its normals (``n`` and ``-n`` count alike), signed like their plain mean.
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    pcd.covariances = o3d.utility.Matrix3dVector(nrm[:, :, None] * nrm[:, None, :])
    down = pcd.voxel_down_sample(v)
    _, vec = np.linalg.eigh(np.asarray(down.covariances))
    axis = vec[:, :, -1]  # eigenvector of the largest eigenvalue
    sign = np.where(np.einsum("ij,ij->i", axis, np.asarray(down.normals)) < 0, -1.0, 1.0)
    out = o3d.geometry.PointCloud(down.points)
    out.normals = o3d.utility.Vector3dVector(axis * sign[:, None])
    return out


def _with_neighbour(points: np.ndarray, radius: float) -> np.ndarray:
    """Indices of ``points (P, 3)`` with another point within ``radius`` (sorted)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=2, distance_upper_bound=radius)
    return np.flatnonzero(np.isfinite(d[:, 1]))


def point_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0, workers: int = 1) -> float:
    """The median nearest-neighbour distance of ``points (K, 3)``: of ``sample`` seeded points to their nearest
    neighbour in the whole cloud (exact; the KD-tree is built unbalanced with leaves of 64 points, about twice as
    fast to build; the query runs on ``workers`` threads, the same value)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    q = pts[rng.choice(len(pts), min(len(pts), sample), replace=False)]
    d, _ = cKDTree(pts, leafsize=64, balanced_tree=False, compact_nodes=False).query(q, k=2, workers=workers)
    return float(np.median(d[:, 1]))


def default_voxel_size(points: np.ndarray, seed: int = 0) -> float:
    """Voxel size for a scan ``(N, 3)``: ``max(sqrt(diag/100 * 5 d_nn), 2 d_nn)`` (see the module docstring).

    Faster than a plain ``cKDTree`` query with the same value: the tree is built unbalanced with leaves of 64
    points (about twice as fast to build; a KD-tree's nearest neighbours are exact whatever its shape) and finite
    input (the pipeline's) is not copied. A smaller spacing sample (5 000 points) was 2-3x faster still but moved
    the voxel by up to 1 % (generated rooms), and on the look-alike room of ``tests/test_pipeline.py`` a 0.46 %
    smaller voxel flipped 5 of 10 scans: the sample stays at ``SPACING_SAMPLE`` = 20 000.
    """
    return voxel_and_spacing(points, seed)[0]


def voxel_and_spacing(points: np.ndarray, seed: int = 0, workers: int = 1) -> tuple[float, float]:
    """:func:`default_voxel_size` of ``points (N, 3)`` and the point spacing ``d_nn`` it came from
    (:func:`point_spacing` of ``SPACING_SAMPLE`` points, queried on ``workers`` threads)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10 or not np.isfinite(pts).all():
        pts = _as_points(pts)  # raises on bad shapes / too few points, drops non-finite rows
    lo, hi = np.array([np.percentile(pts[:, c], [1, 99]) for c in range(3)]).T  # as axis=0, 25 % faster
    diag = float(np.linalg.norm(hi - lo))
    d_nn = point_spacing(pts, SPACING_SAMPLE, seed, workers)
    if diag <= 0 or d_nn <= 0:
        raise ScanReadError("points: all points coincide; no voxel size can be derived, pass voxel_size")
    return float(max(np.sqrt(diag / 100.0 * 5.0 * d_nn), 2.0 * d_nn)), d_nn


SPACING_SAMPLE = 20000  # points whose nearest-neighbour spacing gives d_nn in default_voxel_size


def compute_features(
    points: np.ndarray,
    voxel_size: float | None = None,
    max_keypoints: int = 5000,
    seed: int = 0,
    viewpoint: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    name: str | None = None,
) -> ScanFeatures:
    """FPFH features of one scan.

    Args:
        points: ``(N, 3)`` scan points (any float dtype; non-finite rows are dropped).
        voxel_size: down-sampling voxel; :func:`default_voxel_size` when ``None``.
        max_keypoints: keep at most this many down-sampled points as keypoints (seeded random subset).
        seed: keypoint sampling seed.
        viewpoint: ``(3,)`` sensor position in the scan's frame; normals are flipped to face it when given
            (e.g. ``(0, 0, 0)`` for 3DMatch fragments, which sit in front of the camera origin).
        normals: ``(N, 3)`` normals of ``points`` (row ``i`` belongs to ``points[i]``; oriented or not, any length
            > 0), used instead of estimated ones. They are down-sampled with the points: per voxel, the principal
            axis of the voxel's normals (sign-invariant, so unoriented input normals do not cancel), signed like
            their mean, unit length; then oriented toward ``viewpoint`` when given, as estimated normals are. Rows
            whose point is non-finite are dropped from both. If any remaining normal is non-finite or of zero
            length, all are ignored and estimated instead, with a warning naming the scan. ``None`` (default):
            estimate (behaviour unchanged).
        name: the scan's name for error and warning messages (default ``"points"``).

    Raises:
        ScanReadError: not ``(N, 3)``, fewer than 10 finite points, ``normals`` not the shape of ``points``, or
            no point with neighbours at the voxel size.

    Returns:
        :class:`ScanFeatures` with ``K = min(max_keypoints, #non-zero FPFH)`` keypoints, ``(K, 33)`` descriptors.
    """
    import open3d as o3d

    what = "points" if name is None else str(name)
    if normals is None:
        pts, nrm = _as_points(points, what), None
    else:
        pts, nrm = _as_points_and_normals(points, normals, what)
    v = float(voxel_size) if voxel_size is not None else default_voxel_size(pts, seed)
    if not v > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if nrm is None:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(v)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
    else:
        pcd = _down_sample_with_normals(pts, nrm, v)
    if viewpoint is not None:
        pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64).reshape(3))
    down = np.asarray(pcd.points, dtype=np.float32)
    # FPFH is zero exactly where a point has no neighbour within the feature radius: the keypoints are drawn
    # among the others, and FPFH is computed at them only (the same values as for the whole cloud; on 10-18 k-point
    # room fragments with 2500 keypoints FPFH took 40 % and the whole function 28 % less time, docs/method.md §18).
    valid = _with_neighbour(np.asarray(pcd.points), 5 * v)
    if len(valid) == 0:
        raise ScanReadError(f"scan with {len(pts)} points has no point with neighbours at voxel {v:g}; "
                            "pass a larger voxel_size")
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(valid, min(max_keypoints, len(valid)), replace=False))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * v, max_nn=100), keep.tolist()
    )
    desc = np.asarray(fpfh.data, dtype=np.float32).T  # (K, 33)
    norm = np.linalg.norm(desc, axis=1)
    nonzero = norm > 0  # a safeguard: by the rule above every one is
    keep, desc, norm = keep[nonzero], desc[nonzero], norm[nonzero]
    return ScanFeatures(
        keypoints=down[keep],
        descriptors=desc / norm[:, None],
        voxel_size=v,
        points=down,
        normals=np.asarray(pcd.normals, dtype=np.float32),
        viewpoint=None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64).reshape(3),
    )


def load_features_npz(path: str | Path, voxel_size: float | None = None) -> ScanFeatures:
    """User keypoints and descriptors from ``.npz`` with keys ``keypoints`` ``(K, 3)`` and ``descriptors`` ``(K, D)``.

    An optional key ``voxel_size`` (scalar) is used when the argument is ``None``; otherwise
    :func:`default_voxel_size` of the keypoints. Descriptors are used as given (not re-normalised).
    """
    path = Path(path)
    try:
        data = np.load(path)
    except (OSError, ValueError) as err:
        raise FormatError(f"{path}: cannot read as .npz ({err})") from err
    with data:
        for key in ("keypoints", "descriptors"):
            if key not in data.files:
                raise FormatError(f"{path}: missing key '{key}' (has {sorted(data.files)}); save with "
                                  "np.savez(path, keypoints=(K,3) array, descriptors=(K,D) array)")
        kp = np.asarray(data["keypoints"], dtype=np.float32)
        desc = np.asarray(data["descriptors"], dtype=np.float32)
        if voxel_size is None and "voxel_size" in data.files:
            voxel_size = float(data["voxel_size"])
    if kp.ndim != 2 or kp.shape[1] != 3:
        raise FormatError(f"{path}: 'keypoints' has shape {kp.shape}, expected (K, 3)")
    if desc.ndim != 2 or desc.shape[0] != kp.shape[0]:
        raise FormatError(f"{path}: 'descriptors' has shape {desc.shape}, expected ({kp.shape[0]}, D)")
    if not (np.isfinite(kp).all() and np.isfinite(desc).all()):
        raise FormatError(f"{path}: keypoints or descriptors contain NaN/inf")
    v = float(voxel_size) if voxel_size is not None else default_voxel_size(kp)
    return ScanFeatures(keypoints=kp, descriptors=desc, voxel_size=v)
