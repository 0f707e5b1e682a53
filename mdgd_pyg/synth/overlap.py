r"""Ground-truth overlap of scan pairs, SGHR's definition.

For scans ``A`` and ``B``, voxel-downsampled at ``v`` (each in its own frame, as the registration front end
sees them) and moved to the world by their ground-truth poses,

    ``o_AB = (#{p in A : min_q in B |p - q| <= r} + #{q in B : min_p in A |q - p| <= r}) / (|A| + |B|)``

with ``r = 3 v`` by default: SGHR uses 8 cm at 3DMatch's 2.5 cm voxel (about 3 v), and at 3 v this definition
reproduces 3DMatch's ``gt_overlap.log`` on the redkitchen fragments (Spearman rho 0.98). Nearest neighbours
come from SciPy's ``cKDTree``. Pairs whose bounding boxes (grown by ``r``) are disjoint are 0 without a search,
and two occupancy grids per scan settle most points before any search, exactly (see :class:`_GridFilter`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["voxel_downsample", "overlap_matrix"]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Centroids of the occupied voxels of a ``(K, 3)`` point set: ``(M, 3)`` float64 (Open3D's rule)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pc.voxel_down_sample(float(voxel_size)).points)


def overlap_matrix(
    scans: Sequence[np.ndarray],
    poses: np.ndarray,
    voxel_size: float,
    radius: float | None = None,
) -> np.ndarray:
    """Ground-truth overlap of every pair of scans (module docstring).

    Args:
        scans: ``N`` point sets ``(K_i, 3)``, each in its own frame.
        poses: ``(N, 4, 4)`` scan -> world poses.
        voxel_size: ``v``, the voxel size the scans are downsampled at first (``0``: no downsampling).
        radius: the neighbour radius ``r``; ``3 * voxel_size`` by default.

    Returns:
        ``(N, N)`` float64, symmetric, in ``[0, 1]``, zero diagonal.
    """
    poses = np.asarray(poses, dtype=np.float64)
    r = 3.0 * voxel_size if radius is None else float(radius)
    if r <= 0:
        raise ValueError("overlap_matrix needs radius > 0 (or voxel_size > 0)")
    if len(scans) != len(poses):
        raise ValueError(f"overlap_matrix got {len(scans)} scans but {len(poses)} poses")
    world = []
    for X, P in zip(scans, poses, strict=True):
        X = voxel_downsample(X, voxel_size) if voxel_size > 0 else np.asarray(X, dtype=np.float64)
        world.append(X.reshape(-1, 3) @ P[:3, :3].T + P[:3, 3])
    N = len(world)
    sizes = np.array([len(w) for w in world])
    O = np.zeros((N, N))
    if np.count_nonzero(sizes) < 2:
        return O
    lo = np.stack([w.min(0) if len(w) else np.full(3, np.inf) for w in world]) - r
    hi = np.stack([w.max(0) if len(w) else np.full(3, -np.inf) for w in world]) + r
    grid = _GridFilter(world, r)
    trees: dict[int, cKDTree] = {}

    def hits(i: int, j: int) -> int:
        """How many points of scan i have a neighbour of scan j within r."""
        yes, maybe = grid(i, j)
        n = int(np.count_nonzero(yes))
        if maybe.any():
            if j not in trees:
                trees[j] = cKDTree(world[j])
            d, _ = trees[j].query(world[i][maybe], k=1, distance_upper_bound=r)
            n += int(np.count_nonzero(d <= r))
        return n

    for i in range(N):
        for j in range(i + 1, N):
            if sizes[i] == 0 or sizes[j] == 0 or np.any(lo[i] > hi[j]) or np.any(lo[j] > hi[i]):
                continue
            O[i, j] = O[j, i] = (hits(i, j) + hits(j, i)) / (sizes[i] + sizes[j])
    return O


class _GridFilter:
    """Settles most points without a search, from two occupancy grids per scan.

    A point sharing a cell of side r / sqrt(3) with a point of the other scan is within r of it ("yes"); a
    point none of whose 27 neighbouring cells of side r holds a point of the other scan is farther than r from
    all of them. Only the rest ("maybe") need the k-d tree. Grids of more than ``max_cells`` cells (a huge
    extent at a small radius) are not built: then every point is "maybe".
    """

    def __init__(self, world: list[np.ndarray], r: float, max_cells: int = 1 << 24) -> None:
        from scipy.ndimage import binary_dilation

        self.sizes = [len(w) for w in world]
        allp = np.concatenate([w for w in world if len(w)])
        origin = allp.min(0) - 2 * r
        extent = allp.max(0) + 2 * r - origin
        self.enabled = False
        grids = []
        for cell in (r / np.sqrt(3.0), r):
            shape = tuple(int(x) for x in np.ceil(extent / cell) + 1)
            if np.prod(shape, dtype=np.float64) > max_cells:
                return
            grids.append((cell, shape))
        self.enabled = True
        (fine, fine_shape), (coarse, coarse_shape) = grids
        self.fine_idx, self.coarse_idx, self.fine_occ, self.near_occ = [], [], [], []
        for w in world:
            fi = np.ravel_multi_index(np.floor((w - origin) / fine).astype(np.int64).T, fine_shape)
            ci = np.ravel_multi_index(np.floor((w - origin) / coarse).astype(np.int64).T, coarse_shape)
            occ = np.zeros(int(np.prod(fine_shape)), dtype=bool)
            occ[fi] = True
            near = np.zeros(coarse_shape, dtype=bool)
            near.reshape(-1)[ci] = True
            near = binary_dilation(near, structure=np.ones((3, 3, 3), dtype=bool))
            self.fine_idx.append(fi)
            self.coarse_idx.append(ci)
            self.fine_occ.append(occ)
            self.near_occ.append(near.reshape(-1))

    def __call__(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Boolean masks over scan i's points: (certainly within r of scan j, needs a search)."""
        if not self.enabled:
            return np.zeros(self.sizes[i], dtype=bool), np.ones(self.sizes[i], dtype=bool)
        yes = self.fine_occ[j][self.fine_idx[i]]
        return yes, ~yes & self.near_occ[j][self.coarse_idx[i]]
