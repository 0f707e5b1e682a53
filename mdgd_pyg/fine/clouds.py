"""The fine stage's input: each scan's resolution pyramid (voxel-down-sampled points), from the scan's own
points, and the resolutions to use (docs/method.md §15.1).

:func:`fine_scales` picks ``v, v/2, v/4, ...`` from the global stage's voxel ``v`` down to the data's own point
spacing; :func:`pyramid_job` builds one scan's clouds at those resolutions. The job is a module-level function of
arrays, so an executor can run it in another process.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mdgd_pyg.geometry import column_bounds, voxel_keys
from mdgd_pyg.io.sources import ScanSource, load_points

__all__ = ["SPACING_SAMPLE", "fine_scales", "ScanPyramid", "voxel_centroids", "pyramid_job"]

#: points whose nearest-neighbour distance estimates a scan's spacing
#: (:func:`mdgd_pyg.frontend.descriptors.point_spacing`)
SPACING_SAMPLE = 5000


def fine_scales(voxel_size: float, spacing: float, levels: int = 4) -> tuple[float, ...]:
    """``v, v/2, v/4, ...`` (at most ``levels``) down to the last halving not finer than ``spacing`` (the data's own
    point spacing): the finest level lies between one and two spacings. ``spacing >= v`` gives ``(v,)``.

    A further level at the spacing itself (what this did until 2026-12-22 when the last halving was above 1.5
    spacings) cost the generated handheld room 10 s of its 28.7 s stage and the turntable 6 s of 15.6 s, and left
    the handheld room's median pair error where it was (1.01 / 0.91 of the GT-ICP floor, 1.00 / 0.93 without it;
    the turntable 0.41 / 0.38 and 0.71 / 0.66: both below the floor, which GT-ICP measures at two spacings)."""
    out = [float(voxel_size)]
    while len(out) < levels and out[-1] / 2 >= spacing:
        out.append(out[-1] / 2)
    return tuple(out)


@dataclass(frozen=True)
class ScanPyramid:
    """One scan at the fine stage's resolutions: ``points[l]``, ``normals[l]`` ``(K_l, 3)`` float32 in the scan's
    frame (unit normals, signs arbitrary; ``None`` for a large level, estimated where needed), coarse to fine, at
    ``scales``; ``radius``: half the diagonal of its bounding box."""

    points: tuple[np.ndarray, ...]
    normals: tuple[np.ndarray, ...]
    radius: float
    scales: tuple[float, ...] = ()


def voxel_centroids(points: np.ndarray, voxel: float) -> np.ndarray:
    """The centroid of the points in each occupied cell of a grid of ``voxel`` (origin at the points' minimum):
    ``(M, 3)`` float64 from ``points (K, 3)``, in cell-key order. Open3D's ``voxel_down_sample`` (grid shifted by half
    a cell, hash-map order) is about twice as slow on a 260 k-point fragment (a hash map instead of one sort)."""
    keys = voxel_keys(np.floor((points - column_bounds(points)[0]) / voxel).astype(np.int64))
    _, inv, count = np.unique(keys, return_inverse=True, return_counts=True)
    out = np.empty((len(count), 3))
    for c in range(3):
        out[:, c] = np.bincount(inv, points[:, c], len(count))
    return out / count[:, None]


def pyramid_job(points: ScanSource, scales: tuple[float, ...], max_points: int, threads: int = 1,
                all_normals: int | tuple[int, ...] = 40000, neighbours: int = 20) -> ScanPyramid:
    """Voxel-down-sample ``points (K, 3)`` (or the file of a :class:`~mdgd_pyg.io.sources.ScanFile`, read by the
    job) at each of ``scales``: the finest level from the points (:func:`voxel_centroids`), each coarser one from
    the next finer level (a centroid of centroids, cheaper). :func:`voxel_centroids` releases the GIL in its sort
    (Open3D's ``voxel_down_sample`` held it: the handheld room's 40 pyramids took 3.4 s with it on two threads).
    A level keeps at most ``max_points`` points: beyond it, an evenly spaced ``max_points`` of its points in
    cell-key order (lines of cells: a spread-out subset; a second, coarser voxel pass gave the same accuracy and
    cost 0.09 s more per room fragment).

    Normals (PCA of the ``neighbours`` nearest points, Open3D) of every point of the levels with at most
    ``all_normals`` points (one number, or one per level, coarse to fine): there a good share of the points
    receives a correspondence, and Open3D's estimate took 0.13 s of CPU for 37 k bunny points against 0.42 s for a
    NumPy PCA of the same neighbours. Larger levels get ``None``: their normals are estimated where
    correspondences land (:class:`mdgd_pyg.metrics.LazyNormals`, the same PCA). The stage passes 40 times the
    level's sample size (docs/method.md §15.1)."""
    import open3d as o3d

    from mdgd_pyg.frontend.jobs import limit_threads

    pts = load_points(points)
    out, nrm = [], []
    limits = (all_normals,) * len(scales) if isinstance(all_normals, int) else tuple(all_normals)
    with limit_threads(threads):
        level = pts
        for s, limit in zip(reversed(scales), reversed(limits), strict=True):  # fine to coarse
            level = voxel_centroids(level, s)
            k = len(level)
            if k > max_points:
                level = level[(np.arange(max_points) * (k / max_points)).astype(np.int64)]
            out.append(level.astype(np.float32))
            if len(level) <= limit:
                down = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(level))
                down.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
                nrm.append(np.asarray(down.normals, dtype=np.float32))
            else:
                nrm.append(None)
    lo, hi = column_bounds(pts)
    return ScanPyramid(tuple(out[::-1]), tuple(nrm[::-1]), float(np.linalg.norm(hi - lo) / 2),
                       tuple(float(s) for s in scales))
